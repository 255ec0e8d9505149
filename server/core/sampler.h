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

template <typename T>
inline float Norm(T v);
template <>
inline float Norm<uint8_t>(uint8_t v) { return v * (1.0f / 255.0f); }
template <>
inline float Norm<int16_t>(int16_t v) {
  const float f = v * (1.0f / 32767.0f);
  return f < -1.0f ? -1.0f : f;
}
template <>
inline float Norm<uint16_t>(uint16_t v) { return v * (1.0f / 65535.0f); }
template <>
inline float Norm<float>(float v) { return v; }

inline uint32_t ClampIndex(int v, uint32_t n) {
  return v < 0 ? 0u : (uint32_t(v) >= n ? n - 1 : uint32_t(v));
}

// The texture unit quantises the fractional position to 8 bits (1/256 steps).
inline float Frac8(float f) { return float(int(f * 256.0f + 0.5f)) * (1.0f / 256.0f); }

template <typename T>
inline float Trilinear(const BrickPoolView& p, float x, float y, float z) {
  const T* data = static_cast<const T*>(p.host);
  const float fx = x - 0.5f, fy = y - 0.5f, fz = z - 0.5f;
  const float flx = floorf(fx), fly = floorf(fy), flz = floorf(fz);
  const int ix = int(flx), iy = int(fly), iz = int(flz);
  const float ax = Frac8(fx - flx), ay = Frac8(fy - fly), az = Frac8(fz - flz);
  const uint32_t x0 = ClampIndex(ix, p.atlas[0]), x1 = ClampIndex(ix + 1, p.atlas[0]);
  const uint32_t y0 = ClampIndex(iy, p.atlas[1]), y1 = ClampIndex(iy + 1, p.atlas[1]);
  const uint32_t z0 = ClampIndex(iz, p.atlas[2]), z1 = ClampIndex(iz + 1, p.atlas[2]);
  const size_t sx = p.atlas[0], sxy = size_t(p.atlas[0]) * p.atlas[1];
  const T* r00 = data + z0 * sxy + y0 * sx;
  const T* r10 = data + z0 * sxy + y1 * sx;
  const T* r01 = data + z1 * sxy + y0 * sx;
  const T* r11 = data + z1 * sxy + y1 * sx;
  const float c000 = Norm<T>(r00[x0]), c100 = Norm<T>(r00[x1]);
  const float c010 = Norm<T>(r10[x0]), c110 = Norm<T>(r10[x1]);
  const float c001 = Norm<T>(r01[x0]), c101 = Norm<T>(r01[x1]);
  const float c011 = Norm<T>(r11[x0]), c111 = Norm<T>(r11[x1]);
  const float c00 = c000 + ax * (c100 - c000), c10 = c010 + ax * (c110 - c010);
  const float c01 = c001 + ax * (c101 - c001), c11 = c011 + ax * (c111 - c011);
  const float c0 = c00 + ay * (c10 - c00), c1 = c01 + ay * (c11 - c01);
  return c0 + az * (c1 - c0);
}

}  // namespace detail
#endif

GVX_HOSTDEV GVX_INLINE float SampleAtlas(const BrickPoolView& p, float x, float y, float z) {
#if defined(__CUDA_ARCH__)
  return tex3D<float>(cudaTextureObject_t(p.texture), x, y, z);
#else
  switch (p.format) {
    case PoolFormat::kU8: return detail::Trilinear<uint8_t>(p, x, y, z);
    case PoolFormat::kI16: return detail::Trilinear<int16_t>(p, x, y, z);
    case PoolFormat::kU16: return detail::Trilinear<uint16_t>(p, x, y, z);
    case PoolFormat::kF32: return detail::Trilinear<float>(p, x, y, z);
  }
  return 0.0f;
#endif
}

// Atlas origin (voxels) of slot s.
GVX_HOSTDEV GVX_INLINE Vec3 SlotOrigin(const BrickPoolView& p, uint32_t s) {
  const uint32_t sx = s % p.slots[0], sy = (s / p.slots[0]) % p.slots[1],
                 sz = s / (p.slots[0] * p.slots[1]);
  return V3(float(sx * p.side), float(sy * p.side), float(sz * p.side));
}

}  // namespace gvx
