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
  double At(int64_t x, int64_t y, int64_t z) const;
  // Trilinear at level-0 continuous coordinates (voxel centres at +0.5), clamped.
  double Sample(double x, double y, double z) const;
};

// Level 0 of a source, assembled from its bricks.
Status LoadDense(BrickSource* source, DenseVolume* out);

// Renders `view` into RGBA8 (+ depth when view.want_depth). `renderer` supplies the camera
// set-up (BuildParams) only.
void RenderReference(const Renderer& renderer, const DenseVolume& vol, const ViewParams& view,
                     Image* out);

}  // namespace gvx
