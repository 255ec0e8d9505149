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
