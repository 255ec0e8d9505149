// Trilinear sampling of the brick pool, one call for both devices. On CUDA it is the hardware
// texture unit over the 3D atlas (normalised integer or float texels, clamp addressing, linear
// filtering). On the CPU the pool stores each slot's S^3 texels contiguously (a brick is one
// 4 KiB-aligned run of memory, so a ray's samples stay in few pages) and a software filter
// uses the texture unit's 8-bit fixed-point interpolation weights, so that the two back ends
// agree closely. The unit goes on to round each texel's weight, a product of the three, to
// 1/256 and its result to the format's grid (gvx-render-check's TextureUnitModelU16, bit-exact
// on an H100); the CPU blends in float. Coordinates are "texture coordinates":
// atlas voxels on CUDA, slot-local voxels on the CPU (SlotTexOrigin gives the slot's origin in
// them), texel centres at +0.5 (CUDA's unnormalised convention).
#pragma once

#include <cstdint>

#include "server/core/render_types.h"
#include "server/core/vec.h"

namespace gvx {

// Float arithmetic that is never contracted into a fused multiply-add (nvcc contracts a * b + c
// by default; the CPU build targets x86-64-v2, which has no FMA): the software filter below
// gives the same bits on both devices.
GVX_HOSTDEV GVX_INLINE float MulRn(float a, float b) {
#if defined(__CUDA_ARCH__)
  return __fmul_rn(a, b);
#else
  return a * b;
#endif
}
GVX_HOSTDEV GVX_INLINE float AddRn(float a, float b) {
#if defined(__CUDA_ARCH__)
  return __fadd_rn(a, b);
#else
  return a + b;
#endif
}
GVX_HOSTDEV GVX_INLINE float SubRn(float a, float b) {
#if defined(__CUDA_ARCH__)
  return __fsub_rn(a, b);
#else
  return a - b;
#endif
}
GVX_HOSTDEV GVX_INLINE float LerpRn(float a, float b, float w) { return AddRn(a, MulRn(w, SubRn(b, a))); }

// Cell and 8-bit weight of texture coordinate x along an axis of n texels: the filter blends
// texels i and i + 1 with weight w, i = floor(x - 0.5). The coordinate is clamped to
// [0.5, n - 0.5] first, which gives clamp-to-edge addressing with i + 1 always inside, and then
// quantised to 1/256 in one rounding (a fraction that rounds up to 1 moves to the next cell
// with weight 0: the same value).
struct Tap {
  uint32_t i;
  float w;
};
GVX_HOSTDEV GVX_INLINE Tap CellOf(float x, uint32_t n) {
  const float hi = float(n) - 0.5f;
  x = x < 0.5f ? 0.5f : (x > hi ? hi : x);
  const int q = int(AddRn(MulRn(SubRn(x, 0.5f), 256.0f), 0.5f));  // >= 0
  int i = q >> 8;
  float w = MulRn(float(q & 255), 1.0f / 256.0f);
  if (uint32_t(i) >= n - 1) {  // at the upper edge: the last texel, whole
    i = int(n) - 2;
    w = 1.0f;
  }
  return Tap{uint32_t(i), w};
}

// The CUDA atlas holds integer texels shifted left by TexelShift bits: the most a volume's
// largest |value| can be shifted and still fit the format (a 12-bit CT in uint16: 4 bits). The
// texture unit returns the filtered value on the format's own grid (between uint16 texels 1000
// and 1001 it gives 1000 or 1001, nothing between; gvx-render-check's probe), which on a smooth
// volume of small range leaves the gradients of half a texel a few steps; the shift gives such
// a volume that many more bits between two texels. A power of two keeps the stored texel
// exact: ShiftTexel is undone by a multiplication with 2^-shift (BrickPoolView::texel_scale),
// in the filter and the point reads of the software filter alike. The CPU pool holds texels as
// stored (its software filter blends in float).
inline uint32_t TexelShift(PoolFormat format, double value_max_abs) {
  double top = 0;
  switch (format) {
    case PoolFormat::kU8: top = 255; break;
    case PoolFormat::kU16: top = 65535; break;
    case PoolFormat::kI16: top = 32767; break;
    case PoolFormat::kF32: return 0;
  }
  uint32_t s = 0;
  if (value_max_abs >= 1)
    while (s < 15 && value_max_abs * double(2u << s) <= top) ++s;
  return s;
}
// Texel v shifted by s bits, saturated to the format's range (a value beyond the volume's
// recorded range stays the largest the format holds, never wraps).
template <typename T>
GVX_HOSTDEV GVX_INLINE T ShiftTexel(T v, uint32_t s) {
  if (s == 0) return v;
  const int64_t hi = sizeof(T) == 1 ? 255 : (T(-1) < T(0) ? 32767 : 65535);
  const int64_t lo = T(-1) < T(0) ? -hi : 0;
  const int64_t t = int64_t(v) * (int64_t(1) << s);
  return T(t < lo ? lo : (t > hi ? hi : t));
}
template <>
GVX_HOSTDEV GVX_INLINE float ShiftTexel<float>(float v, uint32_t) { return v; }

namespace detail {
GVX_HOSTDEV GVX_INLINE uint32_t ClampIndex(int v, uint32_t n) {
  return v < 0 ? 0u : (uint32_t(v) >= n ? n - 1 : uint32_t(v));
}

// The texture unit quantises the fractional position to 8 bits (1/256 steps).
GVX_HOSTDEV GVX_INLINE float Frac8(float f) { return float(int(f * 256.0f + 0.5f)) * (1.0f / 256.0f); }

// The three differences tap(+0.5) - tap(-0.5) along x, y and z of the software filter
// (Trilinear, below) at (x, y, z). Along the differenced axis both taps share the fraction b of (f - 0.5) and use the
// cells j and j + 1 (j = floor(f - 0.5)); along the other axes they use the centre's cell
// i = floor(f) (i = j or j + 1) and weight. All of it lies in the 3x3x3 texels from j per axis,
// fetched once. Equal to six Trilinear calls in exact arithmetic.
// `texel(ix, iy, iz)` gives the normalised texel at slot-local indices, S the slot's side; one
// source for both devices (the CPU reads its slot array; CUDA, when built with
// GVX_CUDA_GRADIENT=1, the point-sampled atlas: CentralDifferencesAtlas).
template <typename Texel>
GVX_HOSTDEV GVX_INLINE Vec3 CentralDifferencesOf(const Texel& texel, uint32_t S, float x, float y, float z) {
  // Per axis: the clamped texels j, j + 1, j + 2 of the differenced taps (j = floor(f - 0.5)),
  // the centre's cell i = floor(f), which is j or j + 1 (o = i - j), and the two 8-bit weights.
  struct Axis {
    uint32_t j[3];
    bool o;
    float a, b;
  };
  auto axis = [S](float c) {
    const float f = c - 0.5f;
    const float fl = floorf(f);
    const int i = int(fl);
    const float h = f - 0.5f;
    const float hl = floorf(h);
    const int m = int(hl);
    return Axis{{ClampIndex(m, S), ClampIndex(m + 1, S), ClampIndex(m + 2, S)}, i != m, Frac8(f - fl),
                Frac8(h - hl)};
  };
  const Axis X = axis(x), Y = axis(y), Z = axis(z);
  // The 27 texels, each fetched once; t[z][y][x] with constant indices only, so that CUDA keeps
  // them in registers. The centre's cells i, i + 1 of an axis are then entries o, o + 1, picked
  // by selects (an index computed at run time would put the array in local memory).
  float t[3][3][3];
  GVX_UNROLL for (int c = 0; c < 3; ++c)
    GVX_UNROLL for (int b = 0; b < 3; ++b)
      GVX_UNROLL for (int a = 0; a < 3; ++a) t[c][b][a] = texel(X.j[a], Y.j[b], Z.j[c]);
  auto sel = [](bool o, float v0, float v1) { return o ? v1 : v0; };
  auto lerp = [](float u, float v, float w) { return u + w * (v - u); };
  // Along one axis: tap(+) - tap(-) over cells j..j+2 with weight bb.
  auto diff = [](float v0, float v1, float v2, float bb) {
    return (v1 + bb * (v2 - v1)) - (v0 + bb * (v1 - v0));
  };
  // d[u][v]: the difference along the axis at the centre's cell u of the first other axis and v
  // of the second, blended over those two axes with the centre weights.
  float d[2][2], r[3];
  GVX_UNROLL for (int u = 0; u < 2; ++u)
    GVX_UNROLL for (int v = 0; v < 2; ++v) {
      GVX_UNROLL for (int k = 0; k < 3; ++k)
        r[k] = sel(Z.o, sel(Y.o, t[v][u][k], t[v][u + 1][k]), sel(Y.o, t[v + 1][u][k], t[v + 1][u + 1][k]));
      d[u][v] = diff(r[0], r[1], r[2], X.b);
    }
  const float gx = lerp(lerp(d[0][0], d[1][0], Y.a), lerp(d[0][1], d[1][1], Y.a), Z.a);
  GVX_UNROLL for (int u = 0; u < 2; ++u)
    GVX_UNROLL for (int v = 0; v < 2; ++v) {
      GVX_UNROLL for (int k = 0; k < 3; ++k)
        r[k] = sel(Z.o, sel(X.o, t[v][k][u], t[v][k][u + 1]), sel(X.o, t[v + 1][k][u], t[v + 1][k][u + 1]));
      d[u][v] = diff(r[0], r[1], r[2], Y.b);
    }
  const float gy = lerp(lerp(d[0][0], d[1][0], X.a), lerp(d[0][1], d[1][1], X.a), Z.a);
  GVX_UNROLL for (int u = 0; u < 2; ++u)
    GVX_UNROLL for (int v = 0; v < 2; ++v) {
      GVX_UNROLL for (int k = 0; k < 3; ++k)
        r[k] = sel(Y.o, sel(X.o, t[k][v][u], t[k][v][u + 1]), sel(X.o, t[k][v + 1][u], t[k][v + 1][u + 1]));
      d[u][v] = diff(r[0], r[1], r[2], Z.b);
    }
  const float gz = lerp(lerp(d[0][0], d[1][0], X.a), lerp(d[0][1], d[1][1], X.a), Y.a);
  return V3(gx, gy, gz);
}

}  // namespace detail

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

template <typename T>
inline const T* SlotTexels(const BrickPoolView& p, uint32_t slot) {
  return static_cast<const T*>(p.host) + size_t(slot) * p.side * p.side * p.side;
}

// Trilinear in slot `slot` at slot-local (x, y, z), clamped to the slot.
template <typename T>
inline float Trilinear(const BrickPoolView& p, uint32_t slot, float x, float y, float z) {
  const T* data = SlotTexels<T>(p, slot);
  const uint32_t S = p.side;
  const Tap tx = CellOf(x, S), ty = CellOf(y, S), tz = CellOf(z, S);
  const float ax = tx.w, ay = ty.w, az = tz.w;
  const uint32_t x0 = tx.i, x1 = tx.i + 1, y0 = ty.i, y1 = ty.i + 1, z0 = tz.i, z1 = tz.i + 1;
  const size_t sxy = size_t(S) * S;
  const T* r00 = data + z0 * sxy + y0 * S;
  const T* r10 = data + z0 * sxy + y1 * S;
  const T* r01 = data + z1 * sxy + y0 * S;
  const T* r11 = data + z1 * sxy + y1 * S;
  const float c000 = Norm<T>(r00[x0]), c100 = Norm<T>(r00[x1]);
  const float c010 = Norm<T>(r10[x0]), c110 = Norm<T>(r10[x1]);
  const float c001 = Norm<T>(r01[x0]), c101 = Norm<T>(r01[x1]);
  const float c011 = Norm<T>(r11[x0]), c111 = Norm<T>(r11[x1]);
  const float c00 = c000 + ax * (c100 - c000), c10 = c010 + ax * (c110 - c010);
  const float c01 = c001 + ax * (c101 - c001), c11 = c011 + ax * (c111 - c011);
  const float c0 = c00 + ay * (c10 - c00), c1 = c01 + ay * (c11 - c01);
  return c0 + az * (c1 - c0);
}

// The CPU's texels for CentralDifferencesOf: slot `slot`'s, normalised.
template <typename T>
inline Vec3 CentralDifferences(const BrickPoolView& p, uint32_t slot, float x, float y, float z) {
  const T* data = SlotTexels<T>(p, slot);
  const uint32_t S = p.side;
  return CentralDifferencesOf(
      [&](uint32_t ix, uint32_t iy, uint32_t iz) { return Norm<T>(data[(size_t(iz) * S + iy) * S + ix]); }, S, x,
      y, z);
}

}  // namespace detail

inline Vec3 CentralDifferences(const BrickPoolView& p, uint32_t slot, float x, float y, float z) {
  switch (p.format) {
    case PoolFormat::kU8: return detail::CentralDifferences<uint8_t>(p, slot, x, y, z);
    case PoolFormat::kI16: return detail::CentralDifferences<int16_t>(p, slot, x, y, z);
    case PoolFormat::kU16: return detail::CentralDifferences<uint16_t>(p, slot, x, y, z);
    case PoolFormat::kF32: return detail::CentralDifferences<float>(p, slot, x, y, z);
  }
  return V3(0, 0, 0);
}
#endif

// Filtered value (normalised units) of slot `slot` at texture coordinates (x, y, z).
GVX_HOSTDEV GVX_INLINE float SampleAtlas(const BrickPoolView& p, uint32_t slot, float x, float y,
                                         float z) {
#if defined(__CUDA_ARCH__)
  (void)slot;
  return tex3D<float>(cudaTextureObject_t(p.texture), x, y, z) * p.texel_scale;
#else
  switch (p.format) {
    case PoolFormat::kU8: return detail::Trilinear<uint8_t>(p, slot, x, y, z);
    case PoolFormat::kI16: return detail::Trilinear<int16_t>(p, slot, x, y, z);
    case PoolFormat::kU16: return detail::Trilinear<uint16_t>(p, slot, x, y, z);
    case PoolFormat::kF32: return detail::Trilinear<float>(p, slot, x, y, z);
  }
  return 0.0f;
#endif
}

#if defined(__CUDA_ARCH__)
namespace detail {
template <typename T>
__device__ GVX_INLINE float PointNorm(const BrickPoolView& p, float x, float y, float z);
template <>
__device__ GVX_INLINE float PointNorm<uint8_t>(const BrickPoolView& p, float x, float y, float z) {
  return MulRn(float(tex3D<unsigned char>(cudaTextureObject_t(p.texture_point), x, y, z)) * p.texel_scale, 1.0f / 255.0f);
}
template <>
__device__ GVX_INLINE float PointNorm<int16_t>(const BrickPoolView& p, float x, float y, float z) {
  const float f = MulRn(float(tex3D<short>(cudaTextureObject_t(p.texture_point), x, y, z)) * p.texel_scale, 1.0f / 32767.0f);
  return f < -1.0f ? -1.0f : f;
}
template <>
__device__ GVX_INLINE float PointNorm<uint16_t>(const BrickPoolView& p, float x, float y, float z) {
  return MulRn(float(tex3D<unsigned short>(cudaTextureObject_t(p.texture_point), x, y, z)) * p.texel_scale, 1.0f / 65535.0f);
}
template <>
__device__ GVX_INLINE float PointNorm<float>(const BrickPoolView& p, float x, float y, float z) {
  return tex3D<float>(cudaTextureObject_t(p.texture_point), x, y, z);
}
}  // namespace detail

// CentralDifferences on CUDA: the CPU's arithmetic over the 27 texels around the point, read
// point-sampled from the slot at atlas origin `org` (x, y, z slot-local, as on the CPU).
template <typename T>
__device__ GVX_INLINE Vec3 CentralDifferencesAtlas(const BrickPoolView& p, Vec3 org, float x, float y, float z) {
  return detail::CentralDifferencesOf(
      [&](uint32_t ix, uint32_t iy, uint32_t iz) {
        return detail::PointNorm<T>(p, org.x + float(ix) + 0.5f, org.y + float(iy) + 0.5f, org.z + float(iz) + 0.5f);
      },
      p.side, x, y, z);
}
__device__ GVX_INLINE Vec3 CentralDifferencesAtlas(const BrickPoolView& p, Vec3 org, float x, float y, float z) {
  switch (p.format) {
    case PoolFormat::kU8: return CentralDifferencesAtlas<uint8_t>(p, org, x, y, z);
    case PoolFormat::kI16: return CentralDifferencesAtlas<int16_t>(p, org, x, y, z);
    case PoolFormat::kU16: return CentralDifferencesAtlas<uint16_t>(p, org, x, y, z);
    case PoolFormat::kF32: return CentralDifferencesAtlas<float>(p, org, x, y, z);
  }
  return V3(0, 0, 0);
}
#endif

// The software filter on both devices: the CPU's Trilinear, and on CUDA the same arithmetic
// over eight point-sampled texels (no contraction), so that both give the same bits for the
// same slot-local coordinates. Used where a threshold decides (the iso surface's first hit).
template <typename T>
GVX_HOSTDEV GVX_INLINE float TrilinearExact(const BrickPoolView& p, uint32_t slot, float x, float y,
                                            float z) {
#if defined(__CUDA_ARCH__)
  const uint32_t S = p.side;
  const uint32_t sx = slot % p.slots[0], sy = (slot / p.slots[0]) % p.slots[1],
                 sz = slot / (p.slots[0] * p.slots[1]);
  const Tap tx = CellOf(x, S), ty = CellOf(y, S), tz = CellOf(z, S);
  // Texel centres in the atlas (integers + 0.5: exact in float).
  const float x0 = float(sx * S + tx.i) + 0.5f, y0 = float(sy * S + ty.i) + 0.5f,
              z0 = float(sz * S + tz.i) + 0.5f;
  const float c000 = detail::PointNorm<T>(p, x0, y0, z0), c100 = detail::PointNorm<T>(p, x0 + 1, y0, z0);
  const float c010 = detail::PointNorm<T>(p, x0, y0 + 1, z0), c110 = detail::PointNorm<T>(p, x0 + 1, y0 + 1, z0);
  const float c001 = detail::PointNorm<T>(p, x0, y0, z0 + 1), c101 = detail::PointNorm<T>(p, x0 + 1, y0, z0 + 1);
  const float c011 = detail::PointNorm<T>(p, x0, y0 + 1, z0 + 1), c111 = detail::PointNorm<T>(p, x0 + 1, y0 + 1, z0 + 1);
  const float c00 = LerpRn(c000, c100, tx.w), c10 = LerpRn(c010, c110, tx.w);
  const float c01 = LerpRn(c001, c101, tx.w), c11 = LerpRn(c011, c111, tx.w);
  const float c0 = LerpRn(c00, c10, ty.w), c1 = LerpRn(c01, c11, ty.w);
  return LerpRn(c0, c1, tz.w);
#else
  return detail::Trilinear<T>(p, slot, x, y, z);
#endif
}

GVX_HOSTDEV GVX_INLINE float SampleAtlasExact(const BrickPoolView& p, uint32_t slot, float x,
                                              float y, float z) {
  switch (p.format) {
    case PoolFormat::kU8: return TrilinearExact<uint8_t>(p, slot, x, y, z);
    case PoolFormat::kI16: return TrilinearExact<int16_t>(p, slot, x, y, z);
    case PoolFormat::kU16: return TrilinearExact<uint16_t>(p, slot, x, y, z);
    case PoolFormat::kF32: return TrilinearExact<float>(p, slot, x, y, z);
  }
  return 0.0f;
}

// Atlas origin (voxels) of slot s in the 3D atlas (the CUDA layout).
GVX_HOSTDEV GVX_INLINE Vec3 SlotOrigin(const BrickPoolView& p, uint32_t s) {
  const uint32_t sx = s % p.slots[0], sy = (s / p.slots[0]) % p.slots[1],
                 sz = s / (p.slots[0] * p.slots[1]);
  return V3(float(sx * p.side), float(sy * p.side), float(sz * p.side));
}

// Origin of slot s in texture coordinates: its atlas origin on CUDA, 0 on the CPU.
GVX_HOSTDEV GVX_INLINE Vec3 SlotTexOrigin(const BrickPoolView& p, uint32_t s) {
#if defined(__CUDA_ARCH__)
  return SlotOrigin(p, s);
#else
  (void)p;
  (void)s;
  return V3(0, 0, 0);
#endif
}

}  // namespace gvx
