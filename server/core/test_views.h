// Views shared by the node-pool tests (node_pool_test.cc) and gvx-render-check's streaming under
// pressure: they need views that each use a part of the tree only.
#pragma once

#include <cstdint>

#include "server/core/camera.h"
#include "server/core/renderer.h"
#include "server/core/transfer_function.h"

namespace gvx {

// A close view of one corner of the volume (side -1 or +1), size x size pixels, ct-bone preset:
// each needs level 0 near the eye and a part of the tree only.
inline ViewParams CornerView(const VolumeInfo& info, double side, RenderMode mode, uint32_t size) {
  ViewParams v;
  NamedView("anterior", info, &v.camera);
  v.width = v.height = size;
  v.quality = 4;
  v.mode = mode;
  v.want_value = mode != RenderMode::kDvr;
  GetPreset("ct-bone", info, &v.tf);
  double c[3], rad;
  VolumeBounds(info, c, &rad);
  for (int i = 0; i < 3; ++i) v.camera.center[i] = c[i] + side * rad * 0.3;
  v.camera.eye[0] = v.camera.center[0];
  v.camera.eye[1] = v.camera.center[1] - rad * 0.7;
  v.camera.eye[2] = v.camera.center[2];
  return v;
}

}  // namespace gvx
