// Sub-block ranges: a finer occupancy grid inside each resident brick (sub_k^3 blocks of
// sub_size^3 interior voxels), computed when the brick is uploaded and read by the ray marcher
// to skip invisible parts of a brick (the node range alone is too coarse at 32^3: most bricks
// touching bone are mostly soft tissue). Each range covers the texels trilinear filtering can
// read for a sample inside the block (one voxel beyond it on each side). GVX_HOSTDEV.
#pragma once

#include <cstdint>

#include "server/core/hostdev.h"

namespace gvx {

// Range of sub-block b of a decoded brick (S^3 voxels, apron A) into out[0] (min), out[1] (max).
template <typename T>
GVX_HOSTDEV GVX_INLINE void SubBlockRange(const T* brick, uint32_t S, uint32_t A, uint32_t sub,
                                          uint32_t k, uint32_t b, float* out) {
  const uint32_t bx = b % k, by = (b / k) % k, bz = b / (k * k);
  auto lo_of = [&](uint32_t i) -> uint32_t { return A + i * sub >= 1 ? A + i * sub - 1 : 0; };
  auto hi_of = [&](uint32_t i) -> uint32_t {
    const uint32_t e = A + (i + 1) * sub + 1;
    return e < S ? e : S;
  };
  const uint32_t x0 = lo_of(bx), x1 = hi_of(bx), y0 = lo_of(by), y1 = hi_of(by);
  const uint32_t z0 = lo_of(bz), z1 = hi_of(bz);
  float lo = 3.0e38f, hi = -3.0e38f;
  for (uint32_t z = z0; z < z1; ++z)
    for (uint32_t y = y0; y < y1; ++y) {
      const T* row = brick + (size_t(z) * S + y) * S;
      for (uint32_t x = x0; x < x1; ++x) {
        const float v = float(row[x]);
        lo = v < lo ? v : lo;
        hi = v > hi ? v : hi;
      }
    }
  out[0] = lo;
  out[1] = hi;
}

}  // namespace gvx
