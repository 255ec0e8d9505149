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

__attribute__((target("avx2"))) inline __m256 Texel8(const uint16_t* data, __m256i idx) {
  // 32-bit gathers at 2-byte steps; the pool keeps padding after its last texel.
  const __m256i g = _mm256_i32gather_epi32(reinterpret_cast<const int*>(data), idx, 2);
  const __m256i t = _mm256_and_si256(g, _mm256_set1_epi32(0xFFFF));
  return _mm256_mul_ps(_mm256_cvtepi32_ps(t), _mm256_set1_ps(1.0f / 65535.0f));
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
  const __m256i one = _mm256_set1_epi32(1);
  const __m256i r10 = _mm256_add_epi32(base, vs), r01 = _mm256_add_epi32(base, vss);
  const __m256i r11 = _mm256_add_epi32(r01, vs);
  const __m256 c000 = Texel8(data, base), c100 = Texel8(data, _mm256_add_epi32(base, one));
  const __m256 c010 = Texel8(data, r10), c110 = Texel8(data, _mm256_add_epi32(r10, one));
  const __m256 c001 = Texel8(data, r01), c101 = Texel8(data, _mm256_add_epi32(r01, one));
  const __m256 c011 = Texel8(data, r11), c111 = Texel8(data, _mm256_add_epi32(r11, one));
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
    for (int q = 0; q < 3; ++q) {
      const __m256i v = _mm256_add_epi32(m, _mm256_set1_epi32(q));
      idx[k][q] = _mm256_min_epi32(_mm256_max_epi32(v, zero), top);
    }
  }
  const __m256i vs = _mm256_set1_epi32(int(S));
  __m256 B[3][3][3];  // [z][y][x]
  for (int zz = 0; zz < 3; ++zz)
    for (int yy = 0; yy < 3; ++yy) {
      const __m256i row = _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(idx[2][zz], vs), idx[1][yy]), vs);
      for (int xx = 0; xx < 3; ++xx) B[zz][yy][xx] = Texel8(data, _mm256_add_epi32(row, idx[0][xx]));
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
