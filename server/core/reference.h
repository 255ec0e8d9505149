// The reference renderer: double precision, brute force over the full-resolution volume (no
// octree, no bricks, no texture unit), with the same camera, sample positions, transfer
// function (evaluated from its control points, not the table) and lighting model as the ray
// marcher. It is slow and exists to check the real renderers.
#pragma once

#include <vector>

#include "brickstore/core/status.h"
#include "server/core/brick_source.h"
#include "server/core/renderer.h"

namespace gvx {

struct DenseVolume {
  uint32_t dims[3] = {0, 0, 0};
  std::vector<double> v;  // stored units, x fastest
  // A coarse level taken as a volume (MIP/MinIP and their slabs): where its last voxel along an
  // axis is partial, a point in it is taken at the voxel's centre along that axis, as the
  // marcher's IntoPartialVoxels does.
  bool snap_last[3] = {false, false, false};
  double At(int64_t x, int64_t y, int64_t z) const;
  // Trilinear at level-0 continuous coordinates (voxel centres at +0.5), clamped.
  double Sample(double x, double y, double z) const;
};

// One level of a source (level 0 by default), assembled from its bricks of `variant` (the max
// and min pyramids exist above level 0 where the source has them).
Status LoadDense(BrickSource* source, DenseVolume* out, uint32_t level = 0,
                 BrickVariant variant = BrickVariant::kMean);

// Renders `view` into RGBA8 (+ depth when view.want_depth). `renderer` supplies the camera
// set-up (BuildParams) only.
void RenderReference(const Renderer& renderer, const DenseVolume& vol, const ViewParams& view,
                     Image* out);

}  // namespace gvx
