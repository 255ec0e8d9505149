// A procedural CT-like torso phantom of any size, generated row by row (never whole): air with
// scanner noise inside a circular field of view and constant padding outside it; skin,
// subcutaneous fat, an abdominal-wall muscle ring and marbled visceral fat; organs (liver,
// spleen, kidneys with enhancing cortex, a heart with a contrast-filled chamber, lungs with
// parenchyma texture); a spine (vertebral bodies with cortical shells, trabecular cores and
// discs, spinous processes) and ribs with cortical shells; contrast-filled vessels at several
// calibres (the aorta and two branching networks made from intersecting noise sheets); tissue
// texture at four scales and per-voxel scanner noise. Structure exists at every scale, so
// every mip level matters, and the padding yields constant bricks.
//
// Speed: each row computes the x-spans of the analytic shapes, evaluates noise octaves only
// inside the body, and takes scanner noise from a precomputed Gaussian table at a hashed
// offset, so air and padding cost almost nothing (about 5-10 ns a voxel on one core).
// The output is a pure function of (dims, dtype, fov, seed): deterministic for any thread count.
//
// Coordinates are LPS: +x patient left, +y posterior, +z superior. Values are Hounsfield units,
// stored as HU + 1024 for uint16, HU for int16 and float32, and (HU + 1024) / 8 for uint8.
// Thread-safety: ReadSlices and RowHU may be called concurrently on distinct buffers.
#pragma once

#include <cstdint>
#include <vector>

#include "brickstore/core/slab_source.h"

namespace gvx {

struct PhantomOptions {
  uint32_t dims[3] = {256, 256, 256};
  DType dtype = DType::kUInt16;
  double fov_mm = 500.0;   // field of view across x; spacing = fov / dims[0], isotropic
  uint32_t seed = 1234;
};

class PhantomSource : public SlabSource {
 public:
  explicit PhantomSource(const PhantomOptions& opt);
  const VolumeInfo& info() const override { return info_; }
  Status ReadSlices(uint32_t z0, uint32_t count, void* dst) override;
  bool ReadAheadSafe() const override { return true; }

  // Hounsfield units of one row (fixed y, z) into hu[0..dims[0]).
  void RowHU(uint32_t y, uint32_t z, float* hu) const;

 private:
  // One octave of tileable value noise. The x positions of a row map to lattice cells and
  // smoothstep weights that are the same for every row, so they are tabulated once.
  struct Noise {
    uint32_t n;               // lattice cells per side (tiles)
    double freq;              // cells across the field of view
    std::vector<float> grid;  // n^3 values in [-1, 1]
    std::vector<int32_t> xi;  // per x: lattice cell (not wrapped)
    std::vector<float> xt;    // per x: smoothstep weight in [0, 1)
  };
  // Fills out[x0..x1) with one noise octave along the row at (v, w) in [0, 1].
  void NoiseRow(const Noise& g, double v, double w, uint32_t x0, uint32_t x1, float* out) const;

  PhantomOptions opt_;
  VolumeInfo info_;
  Noise tex_[4];
  Noise vessel_a_, vessel_b_, vessel_c_, vessel_d_;
  std::vector<float> gauss_;  // unit-variance noise table, 2^kGaussBits entries
  std::vector<float> u_;      // per x: normalised coordinate in [-1, 1]
};

}  // namespace gvx
