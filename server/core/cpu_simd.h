// AVX2 twins of the CPU sampler's scalar code, for eight samples of one ray at a time: the
// trilinear filter on a uint16 slot (sampler.h's CellOf and Trilinear, operation for operation,
// without FMA contraction, so each lane's result is bit-identical to the scalar one) and the
// step-corrected opacity look-up (ray_marcher.h's LookupTfCorrected). The marcher uses them
// for DVR spans where most samples are transparent: one vector test rejects eight at once.
// Host only; chosen at run time (BrickPoolView::cpu_simd) where the CPU has AVX2.
#pragma once

#if !defined(__CUDACC__) && defined(__x86_64__)
#define GVX_HAVE_CPU_SIMD 1
#include <immintrin.h>

#include <cstdint>

#include "server/core/render_types.h"
#include "server/core/vec.h"

namespace gvx {
namespace simd {

bool CpuHasAvx2();

// Per lane: cell i in [0, n - 2] and weight w, as sampler.h's CellOf.
__attribute__((target("avx2"))) inline void CellOf8(__m256 x, uint32_t n, __m256i* i, __m256* w) {
  const __m256 hi = _mm256_set1_ps(float(n) - 0.5f);
  x = _mm256_max_ps(x, _mm256_set1_ps(0.5f));
  x = _mm256_min_ps(x, hi);
  const __m256 s = _mm256_add_ps(_mm256_mul_ps(_mm256_sub_ps(x, _mm256_set1_ps(0.5f)),
                                               _mm256_set1_ps(256.0f)),
                                 _mm256_set1_ps(0.5f));
  const __m256i q = _mm256_cvttps_epi32(s);
  __m256i c = _mm256_srai_epi32(q, 8);
  __m256 f = _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_and_si256(q, _mm256_set1_epi32(255))),
                           _mm256_set1_ps(1.0f / 256.0f));
  const __m256i last = _mm256_set1_epi32(int(n) - 2);
  const __m256i edge = _mm256_cmpgt_epi32(c, last);  // i >= n - 1
  c = _mm256_blendv_epi8(c, last, edge);
  f = _mm256_blendv_ps(f, _mm256_set1_ps(1.0f), _mm256_castsi256_ps(edge));
  *i = c;
  *w = f;
}

// uint16 texels held in 32-bit lanes (nothing above bit 15) to normalised floats, as Norm<uint16_t>.
__attribute__((target("avx2"))) inline __m256 Norm16x8(__m256i t) {
  return _mm256_mul_ps(_mm256_cvtepi32_ps(t), _mm256_set1_ps(1.0f / 65535.0f));
}
__attribute__((target("avx2"))) inline __m256 Low16x8(__m256i g) {
  return Norm16x8(_mm256_and_si256(g, _mm256_set1_epi32(0xFFFF)));
}
__attribute__((target("avx2"))) inline __m256 High16x8(__m256i g) { return Norm16x8(_mm256_srli_epi32(g, 16)); }

__attribute__((target("avx2"))) inline __m256i Gather32x8(const uint16_t* data, __m256i idx) {
  // 32-bit gathers at 2-byte steps; the pool keeps padding after its last texel.
  return _mm256_i32gather_epi32(reinterpret_cast<const int*>(data), idx, 2);
}

__attribute__((target("avx2"))) inline __m256 Texel8(const uint16_t* data, __m256i idx) {
  return Low16x8(Gather32x8(data, idx));
}

// Texels idx and idx + 1 (the two ends of a cell along x) from one 32-bit gather.
__attribute__((target("avx2"))) inline void TexelPair8(const uint16_t* data, __m256i idx, __m256* lo,
                                                      __m256* hi) {
  const __m256i g = Gather32x8(data, idx);
  *lo = Low16x8(g);
  *hi = High16x8(g);
}

// Texels idx, idx + 1 and idx + 2 of eight lanes from two 64-bit gathers of four lanes each.
__attribute__((target("avx2"))) inline void TexelTriple8(const uint16_t* data, __m256i idx, __m256* t0,
                                                        __m256* t1, __m256* t2) {
  const long long* base = reinterpret_cast<const long long*>(data);
  const __m256i a = _mm256_i32gather_epi64(base, _mm256_castsi256_si128(idx), 2);       // lanes 0-3
  const __m256i b = _mm256_i32gather_epi64(base, _mm256_extracti128_si256(idx, 1), 2);  // lanes 4-7
  // Low and high 32 bits of each 64-bit lane, in lane order.
  const __m256i even = _mm256_setr_epi32(0, 2, 4, 6, 1, 3, 5, 7);
  const __m256i pa = _mm256_permutevar8x32_epi32(a, even), pb = _mm256_permutevar8x32_epi32(b, even);
  const __m256i lo = _mm256_permute2x128_si256(pa, pb, 0x20), hi = _mm256_permute2x128_si256(pa, pb, 0x31);
  *t0 = Low16x8(lo);
  *t1 = High16x8(lo);
  *t2 = Low16x8(hi);
}

__attribute__((target("avx2"))) inline __m256 Lerp8(__m256 a, __m256 b, __m256 w) {
  return _mm256_add_ps(a, _mm256_mul_ps(w, _mm256_sub_ps(b, a)));
}

// Filtered values of slot texels `data` (side S) at 8 slot-local points, times `scale`.
__attribute__((target("avx2"))) inline void TrilinearU16x8(const uint16_t* data, uint32_t S,
                                                           const float* x, const float* y,
                                                           const float* z, float scale,
                                                           float* out) {
  __m256i ix, iy, iz;
  __m256 ax, ay, az;
  CellOf8(_mm256_loadu_ps(x), S, &ix, &ax);
  CellOf8(_mm256_loadu_ps(y), S, &iy, &ay);
  CellOf8(_mm256_loadu_ps(z), S, &iz, &az);
  const __m256i vs = _mm256_set1_epi32(int(S)), vss = _mm256_set1_epi32(int(S * S));
  const __m256i base = _mm256_add_epi32(
      _mm256_add_epi32(_mm256_mullo_epi32(iz, vss), _mm256_mullo_epi32(iy, vs)), ix);
  const __m256i r10 = _mm256_add_epi32(base, vs), r01 = _mm256_add_epi32(base, vss);
  const __m256i r11 = _mm256_add_epi32(r01, vs);
  __m256 c000, c100, c010, c110, c001, c101, c011, c111;
  TexelPair8(data, base, &c000, &c100);
  TexelPair8(data, r10, &c010, &c110);
  TexelPair8(data, r01, &c001, &c101);
  TexelPair8(data, r11, &c011, &c111);
  const __m256 c00 = Lerp8(c000, c100, ax), c10 = Lerp8(c010, c110, ax);
  const __m256 c01 = Lerp8(c001, c101, ax), c11 = Lerp8(c011, c111, ax);
  const __m256 c0 = Lerp8(c00, c10, ay), c1 = Lerp8(c01, c11, ay);
  _mm256_storeu_ps(out, _mm256_mul_ps(Lerp8(c0, c1, az), _mm256_set1_ps(scale)));
}

// sampler.h's Frac8: the fraction quantised to 1/256.
__attribute__((target("avx2"))) inline __m256 Frac8x8(__m256 f) {
  const __m256i q = _mm256_cvttps_epi32(_mm256_add_ps(_mm256_mul_ps(f, _mm256_set1_ps(256.0f)),
                                                      _mm256_set1_ps(0.5f)));
  return _mm256_mul_ps(_mm256_cvtepi32_ps(q), _mm256_set1_ps(1.0f / 256.0f));
}

__attribute__((target("avx2"))) inline __m256 Sel8(__m256 mask, __m256 if0, __m256 if1) {
  return _mm256_blendv_ps(if0, if1, mask);
}

// tap(+) - tap(-) over cells j..j+2 with weight bb (sampler.h's diff).
__attribute__((target("avx2"))) inline __m256 Diff8(__m256 v0, __m256 v1, __m256 v2, __m256 bb) {
  return _mm256_sub_ps(Lerp8(v1, v2, bb), Lerp8(v0, v1, bb));
}

// sampler.h's CentralDifferences for 8 slot-local points of one uint16 slot, lane by lane the
// same operations (gx, gy, gz into out[0..7], out[8..15], out[16..23]).
__attribute__((target("avx2"))) inline void CentralDifferencesU16x8(const uint16_t* data, uint32_t S,
                                                                    const float* x, const float* y,
                                                                    const float* z, float* out) {
  const __m256 c[3] = {_mm256_loadu_ps(x), _mm256_loadu_ps(y), _mm256_loadu_ps(z)};
  __m256 a[3], b[3], oc[3];  // oc: mask of lanes whose centre cell is j + 1
  __m256i idx[3][3];
  const __m256i zero = _mm256_setzero_si256(), top = _mm256_set1_epi32(int(S) - 1);
  __m256i outside = zero;  // lanes whose block crosses the slot's edge (clamped indices) on any axis
  const __m256i last_start = _mm256_set1_epi32(int(S) - 3);
  for (int k = 0; k < 3; ++k) {
    const __m256 f = _mm256_sub_ps(c[k], _mm256_set1_ps(0.5f));
    const __m256 fl = _mm256_floor_ps(f);
    const __m256i i = _mm256_cvttps_epi32(fl);
    a[k] = Frac8x8(_mm256_sub_ps(f, fl));
    const __m256 h = _mm256_sub_ps(f, _mm256_set1_ps(0.5f));
    const __m256 hl = _mm256_floor_ps(h);
    const __m256i m = _mm256_cvttps_epi32(hl);
    b[k] = Frac8x8(_mm256_sub_ps(h, hl));
    oc[k] = _mm256_castsi256_ps(_mm256_cmpgt_epi32(i, m));
    outside = _mm256_or_si256(outside, _mm256_or_si256(_mm256_cmpgt_epi32(zero, m),
                                                       _mm256_cmpgt_epi32(m, last_start)));
    for (int q = 0; q < 3; ++q) {
      const __m256i v = _mm256_add_epi32(m, _mm256_set1_epi32(q));
      idx[k][q] = _mm256_min_epi32(_mm256_max_epi32(v, zero), top);
    }
  }
  const __m256i vs = _mm256_set1_epi32(int(S));
  __m256 B[3][3][3];  // [z][y][x]
  // Inside the slot the three texels of a row are consecutive: one 64-bit gather per four lanes.
  const bool rows = _mm256_testz_si256(outside, outside) != 0;
  for (int zz = 0; zz < 3; ++zz)
    for (int yy = 0; yy < 3; ++yy) {
      const __m256i row = _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(idx[2][zz], vs), idx[1][yy]), vs);
      if (rows) {
        TexelTriple8(data, _mm256_add_epi32(row, idx[0][0]), &B[zz][yy][0], &B[zz][yy][1], &B[zz][yy][2]);
      } else {
        for (int xx = 0; xx < 3; ++xx) B[zz][yy][xx] = Texel8(data, _mm256_add_epi32(row, idx[0][xx]));
      }
    }
  // Bz[v]: the block's z plane at the lane's centre cell + v.
  __m256 Bz[2][3][3];
  for (int v = 0; v < 2; ++v)
    for (int yy = 0; yy < 3; ++yy)
      for (int xx = 0; xx < 3; ++xx) Bz[v][yy][xx] = Sel8(oc[2], B[v][yy][xx], B[v + 1][yy][xx]);
  __m256 dx[2][2], dy[2][2], dz[2][2];
  for (int u = 0; u < 2; ++u)
    for (int v = 0; v < 2; ++v) {
      __m256 r[3];
      for (int xx = 0; xx < 3; ++xx) r[xx] = Sel8(oc[1], Bz[v][u][xx], Bz[v][u + 1][xx]);
      dx[u][v] = Diff8(r[0], r[1], r[2], b[0]);
      for (int yy = 0; yy < 3; ++yy) r[yy] = Sel8(oc[0], Bz[v][yy][u], Bz[v][yy][u + 1]);
      dy[u][v] = Diff8(r[0], r[1], r[2], b[1]);
      for (int zz = 0; zz < 3; ++zz) {
        const __m256 y0 = Sel8(oc[0], B[zz][v][u], B[zz][v][u + 1]);
        const __m256 y1 = Sel8(oc[0], B[zz][v + 1][u], B[zz][v + 1][u + 1]);
        r[zz] = Sel8(oc[1], y0, y1);
      }
      dz[u][v] = Diff8(r[0], r[1], r[2], b[2]);
    }
  _mm256_storeu_ps(out, Lerp8(Lerp8(dx[0][0], dx[1][0], a[1]), Lerp8(dx[0][1], dx[1][1], a[1]), a[2]));
  _mm256_storeu_ps(out + 8, Lerp8(Lerp8(dy[0][0], dy[1][0], a[0]), Lerp8(dy[0][1], dy[1][1], a[0]), a[2]));
  _mm256_storeu_ps(out + 16, Lerp8(Lerp8(dz[0][0], dz[1][0], a[0]), Lerp8(dz[0][1], dz[1][1], a[0]), a[1]));
}

// (oc + dc t) * inv + bc per lane; lanes outside `keep` take lane 0's value.
__attribute__((target("avx2"))) inline void SpanCoord8(__m256 t, float oc, float dc, float inv, float bc,
                                                      __m256 keep, float* out) {
  const __m256 c = _mm256_add_ps(
      _mm256_mul_ps(_mm256_add_ps(_mm256_set1_ps(oc), _mm256_mul_ps(_mm256_set1_ps(dc), t)), _mm256_set1_ps(inv)),
      _mm256_set1_ps(bc));
  const __m256 first = _mm256_permutevar8x32_ps(c, _mm256_setzero_si256());
  _mm256_storeu_ps(out, _mm256_blendv_ps(first, c, keep));
}

// The span's sample points as the scalar loop computes them: sample k at t = t0 + (idx + k *
// stride) * dt0 while t < t_end and t < t1 (ray_end: stopped by t1), its slot-local coordinate
// (o + d t) * inv + base. Returns the count n; lanes from n on repeat lane 0's coordinate (they
// are computed, then ignored).
__attribute__((target("avx2"))) inline int SpanPositionsX8(float t0, float dt0, uint32_t idx,
                                                          uint32_t stride, float t_end, float t1,
                                                          Vec3 o, Vec3 d, float inv, Vec3 base,
                                                          float* ts, float* cx, float* cy,
                                                          float* cz, bool* ray_end) {
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  const __m256i u = _mm256_add_epi32(_mm256_set1_epi32(int(idx)),
                                     _mm256_mullo_epi32(lane, _mm256_set1_epi32(int(stride))));
  const __m256 t = _mm256_add_ps(_mm256_set1_ps(t0), _mm256_mul_ps(_mm256_cvtepi32_ps(u), _mm256_set1_ps(dt0)));
  const int before_end = _mm256_movemask_ps(_mm256_cmp_ps(t, _mm256_set1_ps(t_end), _CMP_LT_OQ));
  const int before_t1 = _mm256_movemask_ps(_mm256_cmp_ps(t, _mm256_set1_ps(t1), _CMP_LT_OQ));
  // t grows with k, so both masks are prefixes: n is the first lane outside either.
  const int n = __builtin_ctz(~(before_end & before_t1) | 0x100);
  *ray_end = n < 8 && ((before_end >> n) & 1);
  _mm256_storeu_ps(ts, t);
  const __m256 keep = _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_set1_epi32(n), lane));
  SpanCoord8(t, o.x, d.x, inv, base.x, keep, cx);
  SpanCoord8(t, o.y, d.y, inv, base.y, keep, cy);
  SpanCoord8(t, o.z, d.z, inv, base.z, keep, cz);
  return n;
}

__attribute__((target("avx2"))) inline __m256 MulS8(float a, __m256 b) {
  return _mm256_mul_ps(_mm256_set1_ps(a), b);
}

// ray_marcher.h's Shade for 8 gradients (gx, gy, gz in g[0..7], g[8..15], g[16..23], each times
// gs first), lane by lane the same operations; m: world_to_voxel's 3x3 (row-major).
__attribute__((target("avx2"))) inline void ShadeX8(const float* m, const float* g, float gs, float vx,
                                                   float vy, float vz, float* out) {
  const __m256 s = _mm256_set1_ps(gs);
  const __m256 gx = _mm256_mul_ps(_mm256_loadu_ps(g), s), gy = _mm256_mul_ps(_mm256_loadu_ps(g + 8), s),
               gz = _mm256_mul_ps(_mm256_loadu_ps(g + 16), s);
  __m256 nx = _mm256_add_ps(_mm256_add_ps(MulS8(m[0], gx), MulS8(m[3], gy)), MulS8(m[6], gz));
  __m256 ny = _mm256_add_ps(_mm256_add_ps(MulS8(m[1], gx), MulS8(m[4], gy)), MulS8(m[7], gz));
  __m256 nz = _mm256_add_ps(_mm256_add_ps(MulS8(m[2], gx), MulS8(m[5], gy)), MulS8(m[8], gz));
  const __m256 len = _mm256_sqrt_ps(
      _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(nx, nx), _mm256_mul_ps(ny, ny)), _mm256_mul_ps(nz, nz)));
  const __m256 inv = _mm256_div_ps(_mm256_set1_ps(1.0f), len);
  nx = _mm256_mul_ps(nx, inv);
  ny = _mm256_mul_ps(ny, inv);
  nz = _mm256_mul_ps(nz, inv);
  const __m256 dot = _mm256_add_ps(_mm256_add_ps(MulS8(vx, nx), MulS8(vy, ny)), MulS8(vz, nz));
  const __m256 ndl = _mm256_andnot_ps(_mm256_set1_ps(-0.0f), dot);
  __m256 spec = _mm256_mul_ps(ndl, ndl);
  for (int i = 0; i < 4; ++i) spec = _mm256_mul_ps(spec, spec);
  const __m256 lit = _mm256_add_ps(_mm256_add_ps(_mm256_set1_ps(0.25f), MulS8(0.65f, ndl)), MulS8(0.35f, spec));
  const __m256 flat = _mm256_cmp_ps(len, _mm256_set1_ps(1e-12f), _CMP_LT_OQ);
  _mm256_storeu_ps(out, _mm256_blendv_ps(lit, _mm256_set1_ps(1.0f), flat));
}

// Step-corrected opacity of 8 values (stored units) for a level below tf.corr_levels; returns
// the mask of lanes with opacity > 0.
__attribute__((target("avx2"))) inline int CorrectedAlphaX8(const TransferFunctionView& tf, int level,
                                                            const float* v, float* out) {
  const float top = float(tf.size - 1);
  __m256 f = _mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(v), _mm256_set1_ps(tf.value_lo)),
                           _mm256_set1_ps(tf.index_scale));
  // f < 0 ? 0 : (f > top ? top : f), NaN-free inputs.
  f = _mm256_min_ps(_mm256_max_ps(f, _mm256_setzero_ps()), _mm256_set1_ps(top));
  const __m256i i = _mm256_cvttps_epi32(f);
  const __m256i j = _mm256_min_epi32(_mm256_add_epi32(i, _mm256_set1_epi32(1)),
                                     _mm256_set1_epi32(int(tf.size - 1)));
  const __m256 w = _mm256_sub_ps(f, _mm256_cvtepi32_ps(i));
  const float* k = tf.alpha_corr + size_t(level) * tf.size;
  const __m256 ki = _mm256_i32gather_ps(k, i, 4), kj = _mm256_i32gather_ps(k, j, 4);
  const __m256 a = Lerp8(ki, kj, w);
  _mm256_storeu_ps(out, a);
  return _mm256_movemask_ps(_mm256_cmp_ps(a, _mm256_setzero_ps(), _CMP_GT_OQ));
}

}  // namespace simd
}  // namespace gvx
#endif
