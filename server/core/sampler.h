// Trilinear sampling of the brick atlas, one call for both devices. On CUDA it is the hardware
// texture unit (normalised integer or float texels, clamp addressing, linear filtering); on
// the CPU it is a software equivalent that reproduces the texture unit's arithmetic, including
// its 8-bit fixed-point interpolation weights, so that the two back ends agree closely.
// Coordinates are atlas voxel coordinates with texel centres at +0.5 (CUDA's unnormalised
// convention).
#pragma once

#include <cstdint>

#include "server/core/render_types.h"

namespace gvx {

#if !defined(__CUDA_ARCH__)
namespace detail {

inline float TexelNorm(const BrickPoolView& p, uint32_t x, uint32_t y, uint32_t z) {
  const uint64_t i = (uint64_t(z) * p.atlas[1] + y) * p.atlas[0] + x;
  switch (p.format) {
    case PoolFormat::kU8: return static_cast<const uint8_t*>(p.host)[i] * (1.0f / 255.0f);
    case PoolFormat::kI16: {
      float v = static_cast<const int16_t*>(p.host)[i] * (1.0f / 32767.0f);
      return v < -1.0f ? -1.0f : v;
    }
    case PoolFormat::kU16: return static_cast<const uint16_t*>(p.host)[i] * (1.0f / 65535.0f);
    case PoolFormat::kF32: return static_cast<const float*>(p.host)[i];
  }
  return 0.0f;
}

inline uint32_t ClampIndex(int v, uint32_t n) {
  return v < 0 ? 0u : (uint32_t(v) >= n ? n - 1 : uint32_t(v));
}

// The texture unit quantises the fractional position to 8 bits (1/256 steps).
inline float Frac8(float f) { return float(int(f * 256.0f + 0.5f)) * (1.0f / 256.0f); }

}  // namespace detail
#endif

GVX_HOSTDEV GVX_INLINE float SampleAtlas(const BrickPoolView& p, float x, float y, float z) {
#if defined(__CUDA_ARCH__)
  return tex3D<float>(cudaTextureObject_t(p.texture), x, y, z);
#else
  const float fx = x - 0.5f, fy = y - 0.5f, fz = z - 0.5f;
  const float flx = floorf(fx), fly = floorf(fy), flz = floorf(fz);
  const int ix = int(flx), iy = int(fly), iz = int(flz);
  const float ax = detail::Frac8(fx - flx), ay = detail::Frac8(fy - fly), az = detail::Frac8(fz - flz);
  const uint32_t x0 = detail::ClampIndex(ix, p.atlas[0]), x1 = detail::ClampIndex(ix + 1, p.atlas[0]);
  const uint32_t y0 = detail::ClampIndex(iy, p.atlas[1]), y1 = detail::ClampIndex(iy + 1, p.atlas[1]);
  const uint32_t z0 = detail::ClampIndex(iz, p.atlas[2]), z1 = detail::ClampIndex(iz + 1, p.atlas[2]);
  const float c000 = detail::TexelNorm(p, x0, y0, z0), c100 = detail::TexelNorm(p, x1, y0, z0);
  const float c010 = detail::TexelNorm(p, x0, y1, z0), c110 = detail::TexelNorm(p, x1, y1, z0);
  const float c001 = detail::TexelNorm(p, x0, y0, z1), c101 = detail::TexelNorm(p, x1, y0, z1);
  const float c011 = detail::TexelNorm(p, x0, y1, z1), c111 = detail::TexelNorm(p, x1, y1, z1);
  const float c00 = c000 + ax * (c100 - c000), c10 = c010 + ax * (c110 - c010);
  const float c01 = c001 + ax * (c101 - c001), c11 = c011 + ax * (c111 - c011);
  const float c0 = c00 + ay * (c10 - c00), c1 = c01 + ay * (c11 - c01);
  return c0 + az * (c1 - c0);
#endif
}

// Atlas origin (voxels) of slot s.
GVX_HOSTDEV GVX_INLINE Vec3 SlotOrigin(const BrickPoolView& p, uint32_t s) {
  const uint32_t sx = s % p.slots[0], sy = (s / p.slots[0]) % p.slots[1],
                 sz = s / (p.slots[0] * p.slots[1]);
  return V3(float(sx * p.side), float(sy * p.side), float(sz * p.side));
}

}  // namespace gvx
