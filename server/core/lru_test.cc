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
  // evicted (may be null): receives the previous owner of each upload's slot.
  void Upload(const std::vector<uint32_t>& nodes, std::vector<uint32_t>* node_brick, uint32_t frame,
              std::vector<uint32_t>* evicted = nullptr) {
    const uint32_t m = uint32_t(nodes.size());
    if (evicted) evicted->assign(m, 0xABCDu);  // every entry must be written
    for (uint32_t j = 0; j < m; ++j)
      LruAssign(list.data(), nodes.data(), node_brick->data(), owner.data(), stamp.data(), frame,
                evicted ? evicted->data() : nullptr, j);
    Rotate(m);
  }
  // The m head slots give up their bricks (LruRelease), then the same rotation.
  void Release(uint32_t m, std::vector<uint32_t>* node_brick, std::vector<uint32_t>* evicted) {
    evicted->assign(m, 0xABCDu);
    for (uint32_t j = 0; j < m; ++j) LruRelease(list.data(), node_brick->data(), owner.data(), evicted->data(), j);
    Rotate(m);
  }
  void Rotate(uint32_t m) {
    const uint32_t n = uint32_t(list.size());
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

// Random usage and uploads of fresh nodes against a reference LRU that tracks each slot's
// owner: the evicted list names exactly the nodes that lost their bricks (kNoBrick for a slot
// that had none), and a node holds a brick iff it was uploaded and not reported evicted since,
// which is what the renderer's residency mirror relies on to free node tiles. Now and then the
// renderer releases head slots (FlushLru): their owners are reported the same way, no slot used
// this frame is released, and the released slots go to the tail empty.
TEST(Lru, EvictedListMatchesReferenceOwners) {
  std::mt19937 rng(7);
  const uint32_t n = 97, nodes = 5000;
  DeviceLru dev(n);
  std::vector<uint32_t> node_brick(nodes, kNoBrick);
  std::list<uint32_t> ref(dev.list.begin(), dev.list.end());  // LRU first
  std::vector<uint32_t> ref_owner(n, kNoBrick);
  std::vector<uint8_t> mirror(nodes, 0);  // the host's "has a brick"
  uint32_t next_node = 1, evictions = 0, releases = 0;
  for (uint32_t frame = 1; frame <= 400; ++frame) {
    // Rays use some resident bricks.
    std::set<uint32_t> use;
    for (uint32_t i = 0, k = rng() % (n / 2); i < k; ++i) {
      const uint32_t node = 1 + rng() % next_node;
      if (node < nodes && node_brick[node] != kNoBrick) use.insert(node_brick[node]);
    }
    for (uint32_t s : use) dev.stamp[s] = frame;
    const uint32_t unused = dev.Update(frame);
    std::list<uint32_t> a, b;
    for (uint32_t s : ref) (use.count(s) ? b : a).push_back(s);
    a.splice(a.end(), b);
    ref.swap(a);
    // Uploads of new nodes (and now and then one whose brick was evicted) into the head.
    std::vector<uint32_t> up;
    const uint32_t m = unused ? rng() % (std::min(unused, 20u) + 1) : 0;
    for (uint32_t j = 0; j < m && next_node < nodes; ++j) {
      uint32_t node = next_node++;
      if (rng() % 4 == 0) {
        const uint32_t old = 1 + rng() % node;
        if (old < node && !mirror[old] && std::find(up.begin(), up.end(), old) == up.end())
          node = old, --next_node;
      }
      up.push_back(node);
    }
    std::vector<uint32_t> evicted;
    dev.Upload(up, &node_brick, frame, &evicted);
    ASSERT_EQ(evicted.size(), up.size());
    auto it = ref.begin();
    std::vector<uint32_t> taken;
    for (size_t j = 0; j < up.size(); ++j, ++it) {
      const uint32_t slot = *it;
      ASSERT_EQ(evicted[j], ref_owner[slot]) << "frame " << frame << " upload " << j;
      ref_owner[slot] = up[j];
      taken.push_back(slot);
      evictions += evicted[j] != kNoBrick;
    }
    ref.erase(ref.begin(), it);
    ref.insert(ref.end(), taken.begin(), taken.end());
    ASSERT_TRUE(std::equal(ref.begin(), ref.end(), dev.list.begin()));
    for (uint32_t e : evicted)
      if (e != kNoBrick) mirror[e] = 0;
    for (uint32_t node : up) mirror[node] = 1;
    if (frame % 3 == 0 && unused > m) {
      const uint32_t r = 1 + rng() % (unused - m);
      std::vector<uint32_t> released;
      dev.Release(r, &node_brick, &released);
      ASSERT_EQ(released.size(), size_t(r));
      auto rt = ref.begin();
      std::vector<uint32_t> emptied;
      for (uint32_t j = 0; j < r; ++j, ++rt) {
        ASSERT_EQ(use.count(*rt), 0u) << "a slot used this frame was released";
        ASSERT_EQ(released[j], ref_owner[*rt]) << "frame " << frame << " release " << j;
        releases += released[j] != kNoBrick;
        ref_owner[*rt] = kNoBrick;
        emptied.push_back(*rt);
      }
      ref.erase(ref.begin(), rt);
      ref.insert(ref.end(), emptied.begin(), emptied.end());
      ASSERT_TRUE(std::equal(ref.begin(), ref.end(), dev.list.begin()));
      for (uint32_t e : released)
        if (e != kNoBrick) mirror[e] = 0;
    }
    for (uint32_t node = 0; node < nodes; ++node)
      ASSERT_EQ(mirror[node] != 0, node_brick[node] != kNoBrick) << "node " << node;
  }
  EXPECT_GT(evictions, 100u);  // the pool was full most of the time
  EXPECT_GT(releases, 20u);
}

}  // namespace
}  // namespace gvx
