// A procedural CT-like torso phantom of any size, generated slice by slice (never whole): air
// around a body, fat and skin, organs (liver, kidneys, lungs with air), a spine and ribs with
// cortical shells and trabecular cores, contrast-filled vessels at several calibres (aorta and
// a branching network from intersecting noise sheets), tissue texture at four scales, and
// scanner noise. Structure exists at every scale, so every mip level matters.
//
// Coordinates are LPS: +x patient left, +y posterior, +z superior. Values are Hounsfield units,
// stored as HU + 1024 for uint16, HU for int16 and float32, and (HU + 1024) / 8 for uint8.
// Thread-safety: ReadSlices may be called concurrently on distinct buffers.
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

  // Hounsfield units of one row (fixed y, z) into hu[0..dims[0]).
  void RowHU(uint32_t y, uint32_t z, float* hu) const;

 private:
  struct Noise {
    uint32_t n;               // lattice cells per side (tiles)
    double freq;              // cells across the field of view
    std::vector<float> grid;  // (n)^3 values in [-1, 1]
  };
  float Lattice(const Noise& g, int x, int y, int z) const;
  // Fills out[0..dx) with one noise octave along a row.
  void NoiseRow(const Noise& g, double v, double w, float* out) const;

  PhantomOptions opt_;
  VolumeInfo info_;
  Noise tex_[4];
  Noise vessel_a_, vessel_b_, vessel_c_, vessel_d_;
};

}  // namespace gvx
