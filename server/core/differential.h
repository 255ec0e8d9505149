// A randomized differential check of the converged renderers against the double-precision
// reference (reference.h), over what the fixed scenes do not cover: oblique, flipped and
// anisotropic patient matrices (spacing 0.5, 1 and 2.5 mm), sizes that are not multiples of the
// brick, bricks of 8, 16 and 32, every dtype, random cameras (perspective and orthographic,
// inside and outside the volume, near and far, any up vector), every mode and preset, clip box,
// clip plane and near/far planes.
//
// Each seed makes one volume and two sets of views:
//   - level-0 views, at a quality that forces level 0, against the reference over the full
//     volume;
//   - coarse views: orthographic, at a quality that asks for level 1 or 2 everywhere, against
//     the reference over that level's bricks (the mean, or the max or min pyramid the mode
//     reads) taken as a volume of its own, with voxels 2^level times as large.
// Each set has views with the eye within about 4 radii (of the volume's bounding sphere) and a
// few with it far away (far_views, far_coarse_views: 3 of a seed's 19 views), drawn as the
// others are but from generators of their own (the near views stay those of the seed), then
// seen from 6 radii to 1e9 mm along their line of sight, log-uniformly (BuildParams moves an eye
// past 8 radii up to the volume): a perspective eye with a field of view that frames 0.3 to
// 2.2 radii at the centre (a telephoto), near and far planes about the volume; half the far
// coarse views are perspective, their footprint at the volume that of the level.
// Every device given renders every view; the devices are also compared with each other.
// Thresholds are gvx-render-check's: DVR, MIP/MinIP, slice and slab PSNR >= 40 dB; MIP/MinIP on
// voxel-aligned orthographic views max error <= 1/255; iso by the share of pixels off by more
// than 2/255 (a grazing ray whose largest sample is within rounding of the iso value flips
// whole); devices against each other RMS <= 1/255 (iso: by the pixels off); MIP/MinIP and slice
// values within 1/255 of the span of the reference's (CUDA: 2/255, for the texture unit's own
// 8-bit filter weights).
// The seeds decide everything, so a run is deterministic. Used by differential_test (CPU, in
// ctest) and by gvx-render-check --differential (every device present, the GPU machine).
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "brickstore/core/slab_source.h"
#include "brickstore/core/status.h"
#include "server/core/brick_source.h"
#include "server/core/renderer.h"

namespace gvx {

struct ImageDiff {
  double psnr = 99, max = 0, rms = 0;
  size_t off = 0;      // pixels with a channel off by more than 2/255
  size_t covered = 0;  // pixels of `ref` with alpha > 0
};
ImageDiff CompareImages(const Image& a, const Image& ref);

// `slabs` pre-filtered into a store with bricks of `brick` (and aprons of `apron` voxels) under
// $TMPDIR (or /tmp), named by `tag` and the process id, and opened; the file is removed at once
// (the reader keeps its descriptor), also when the pre-filter fails.
Status TemporaryStore(SlabSource& slabs, uint32_t brick, const std::string& tag,
                      std::unique_ptr<StoreBrickSource>* out, uint32_t apron = 1);

struct DifferentialOptions {
  std::vector<std::string> devices{"cpu"};  // the first is the one the others are compared with
  int views = 12;                           // level-0 views per seed, the eye near
  int coarse_views = 4;                     // views at level 1 or 2 per seed, the eye near
  int far_views = 2;                        // level-0 views per seed, the eye far away
  int far_coarse_views = 1;                 // views at level 1 or 2 per seed, the eye far away
};

// The figures of one set of views (those with the eye near, or far away).
struct DifferentialFigures {
  int views = 0, coarse_views = 0;  // views rendered (by each device)
  int failed = 0;                   // views that failed some check
  double worst_parity_rms = 0;      // devices against the first, all modes but iso
  double worst_coarse_psnr = 99;    // the lowest PSNR of a coarse view (any device)
  // Per device (DifferentialOptions::devices' order): the largest value error of a view
  // against the reference as a share of the volume's span (MIP, MinIP, slab and slice views),
  // and the lowest PSNR of a level-0 DVR view against the reference.
  std::vector<double> worst_value_share, lowest_dvr_psnr;
};

struct DifferentialTally {
  DifferentialFigures near, far;
  // Far views whose eye BuildParams moved up to the volume (the rest lay within 8 radii), by
  // projection, and the farthest eye's distance from the view's centre.
  int far_moved_perspective = 0, far_moved_orthographic = 0;
  double farthest_eye_mm = 0;
  std::vector<std::string> failures;
  int failed() const { return near.failed + far.failed; }
};

// Runs one seed; an error only where the volume or a renderer could not be made.
Status RunDifferentialSeed(uint32_t seed, const DifferentialOptions& opt, DifferentialTally* tally);

}  // namespace gvx
