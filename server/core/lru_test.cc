// Property tests of the GPU-side LRU steps (lru.h) against a plain reference LRU: random usage
// sets per frame, uploads into the head, and the invariants the paper relies on.
#include <gtest/gtest.h>

#include <algorithm>
#include <list>
#include <numeric>
#include <random>
#include <set>
#include <vector>

#include "server/core/lru.h"

namespace gvx {
namespace {

// The device-side list, driven exactly as both back ends drive it.
struct DeviceLru {
  explicit DeviceLru(uint32_t n) : list(n), tmp(n), used(n), scan(n), stamp(n, 0), owner(n, kNoBrick) {
    std::iota(list.begin(), list.end(), 0u);
  }
  uint32_t Update(uint32_t frame) {
    const uint32_t n = uint32_t(list.size());
    for (uint32_t i = 0; i < n; ++i) LruFlag(list.data(), stamp.data(), frame, used.data(), i);
    uint32_t total = 0;
    for (uint32_t i = 0; i < n; ++i) { scan[i] = total; total += used[i]; }
    const uint32_t unused = n - total;
    for (uint32_t i = 0; i < n; ++i) LruScatter(list.data(), used.data(), scan.data(), unused, tmp.data(), i);
    list.swap(tmp);
    return unused;
  }
  void Upload(const std::vector<uint32_t>& nodes, std::vector<uint32_t>* node_brick, uint32_t frame) {
    const uint32_t n = uint32_t(list.size()), m = uint32_t(nodes.size());
    for (uint32_t j = 0; j < m; ++j)
      LruAssign(list.data(), nodes.data(), node_brick->data(), owner.data(), stamp.data(), frame, j);
    for (uint32_t i = 0; i < n; ++i) LruRotate(list.data(), n, m, tmp.data(), i);
    list.swap(tmp);
  }
  std::vector<uint32_t> list, tmp, used, scan, stamp, owner;
};

TEST(Lru, MatchesReferenceLru) {
  std::mt19937 rng(42);
  const uint32_t n = 257;
  DeviceLru dev(n);
  std::list<uint32_t> ref(dev.list.begin(), dev.list.end());  // LRU first
  for (uint32_t frame = 1; frame <= 300; ++frame) {
    std::set<uint32_t> use;
    const uint32_t k = rng() % (n / 2);
    for (uint32_t i = 0; i < k; ++i) use.insert(rng() % n);
    for (uint32_t s : use) dev.stamp[s] = frame;  // what rays do
    const uint32_t unused = dev.Update(frame);
    // Reference: used slots move to the back, both groups keeping their order.
    std::list<uint32_t> a, b;
    for (uint32_t s : ref) (use.count(s) ? b : a).push_back(s);
    a.splice(a.end(), b);
    ref.swap(a);
    ASSERT_EQ(unused, n - use.size());
    ASSERT_TRUE(std::equal(ref.begin(), ref.end(), dev.list.begin()));
    // A slot used this frame is never at the head (never evicted).
    for (uint32_t i = 0; i < unused; ++i) ASSERT_EQ(use.count(dev.list[i]), 0u);
  }
}

TEST(Lru, UploadsTakeTheHeadAndEvictOwners) {
  const uint32_t n = 16;
  DeviceLru dev(n);
  std::vector<uint32_t> node_brick(100, kNoBrick);
  std::vector<uint32_t> first;
  for (uint32_t i = 0; i < 10; ++i) first.push_back(i);
  dev.Update(1);
  dev.Upload(first, &node_brick, 1);
  for (uint32_t i = 0; i < 10; ++i) EXPECT_NE(node_brick[i], kNoBrick);
  // Frame 2 uses nodes 0..4's slots; 12 new bricks arrive: only unused slots are taken.
  for (uint32_t i = 0; i < 5; ++i) dev.stamp[node_brick[i]] = 2;
  const uint32_t unused = dev.Update(2);
  EXPECT_EQ(unused, 11u);
  std::vector<uint32_t> more;
  for (uint32_t i = 50; i < 50 + unused; ++i) more.push_back(i);
  dev.Upload(more, &node_brick, 2);
  for (uint32_t i = 0; i < 5; ++i) EXPECT_NE(node_brick[i], kNoBrick) << "used brick evicted";
  uint32_t evicted = 0;
  for (uint32_t i = 5; i < 10; ++i) evicted += node_brick[i] == kNoBrick;
  EXPECT_EQ(evicted, 5u);  // 6 free slots first, then the 5 unused old ones
  std::set<uint32_t> slots;
  for (uint32_t b : node_brick) {
    if (b == kNoBrick) continue;
    EXPECT_TRUE(slots.insert(b).second) << "slot shared";
  }
}

}  // namespace
}  // namespace gvx
