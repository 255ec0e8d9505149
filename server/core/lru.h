// The GPU-side LRU of the paper (section III-A), as per-element functions that both back ends
// run over their ParallelFor: a flag pass over the usage list (used this frame or not), then
// an order-preserving split into unused-then-used (two stream compactions expressed as one
// exclusive scan of the flags and a scatter), so the least recently used slots stay at the
// head of the list. Uploads take the head (never a slot used this frame), and the list is then
// rotated so the fresh slots sit at the tail. Releases empty head slots without an upload.
#pragma once

#include <cstdint>

#include "server/core/render_types.h"

namespace gvx {

// used[i] = 1 if slot list[i] was sampled in `frame`.
GVX_HOSTDEV GVX_INLINE void LruFlag(const uint32_t* list, const uint32_t* slot_stamp, uint32_t frame,
                                    uint32_t* used, uint32_t i) {
  used[i] = slot_stamp[list[i]] == frame ? 1u : 0u;
}

// With scan = exclusive prefix sum of used and n_unused = n - total used: the unused keep
// their relative order at the front, the used keep theirs at the back.
GVX_HOSTDEV GVX_INLINE void LruScatter(const uint32_t* list, const uint32_t* used,
                                       const uint32_t* scan, uint32_t n_unused, uint32_t* out,
                                       uint32_t i) {
  if (used[i]) out[n_unused + scan[i]] = list[i];
  else out[i - scan[i]] = list[i];
}

// Upload j of a batch: the brick for node `nodes[j]` goes into slot list[j] (the LRU head);
// the slot's previous owner loses its brick and falls back to its ancestors. evicted[j] (when
// `evicted` is not null) receives that previous owner, or kNoBrick for a slot that had none, so
// that the host knows which nodes hold a brick (node-tile eviction, renderer.cc). Within one
// batch a node both evicted (upload j) and uploaded (upload k) may end up with or without a
// brick (the uploads run in no set order); the host then counts it as holding one.
GVX_HOSTDEV GVX_INLINE void LruAssign(const uint32_t* list, const uint32_t* nodes,
                                      uint32_t* node_brick, uint32_t* slot_owner,
                                      uint32_t* slot_stamp, uint32_t frame, uint32_t* evicted,
                                      uint32_t j) {
  const uint32_t slot = list[j];
  const uint32_t old = slot_owner[slot];
  if (old != kNoBrick) node_brick[old] = kNoBrick;
  node_brick[nodes[j]] = slot;
  slot_owner[slot] = nodes[j];
  slot_stamp[slot] = frame;
  if (evicted) evicted[j] = old;
}

// Release j: slot list[j] (the LRU head) gives up its brick without taking a new one, so that a
// node tile that only this brick kept can be freed (renderer.cc, FlushLru); evicted[j] receives
// the node that lost it, or kNoBrick. The list is then rotated as after an upload.
GVX_HOSTDEV GVX_INLINE void LruRelease(const uint32_t* list, uint32_t* node_brick,
                                       uint32_t* slot_owner, uint32_t* evicted, uint32_t j) {
  const uint32_t slot = list[j];
  const uint32_t old = slot_owner[slot];
  if (old != kNoBrick) node_brick[old] = kNoBrick;
  slot_owner[slot] = kNoBrick;
  evicted[j] = old;
}

// out = list[m..n) ++ list[0..m): the slots just filled become the most recent.
GVX_HOSTDEV GVX_INLINE void LruRotate(const uint32_t* list, uint32_t n, uint32_t m, uint32_t* out,
                                      uint32_t i) {
  out[i] = list[(i + m) % n];
}

// Miss-list entry for a requested node.
GVX_HOSTDEV GVX_INLINE uint32_t MissWord(uint32_t node, uint8_t request) {
  return node | (request == kNeedChildren ? kMissRefineBit : 0u);
}

}  // namespace gvx
