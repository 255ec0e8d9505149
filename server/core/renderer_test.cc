// Renderer behaviour on the CPU back end: convergence, the miss list, small caches that still
// converge when the working set fits, graceful degradation when it does not or the source
// fails, agreement with the reference renderer, the host-memory brick cache (hits and
// misses, budget, bytes, failures, concurrent use) under a renderer, and the max/min pyramids
// of MIP/MinIP at coarse levels (a thin vessel keeps its value; coarse projections equal
// block extremes of the full-resolution projection; variant changes mid-session).
#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <map>
#include <random>
#include <thread>
#include <tuple>

#include "brickstore/core/phantom.h"
#include "brickstore/core/prefilter.h"
#include "server/core/ray_marcher.h"
#include "server/core/reference.h"
#include "server/core/renderer.h"

namespace gvx {
namespace {

class RendererTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    PhantomOptions po;
    po.dims[0] = 48; po.dims[1] = 40; po.dims[2] = 56;
    po.fov_mm = 300;
    PhantomSource ph(po);
    path_ = new std::string(::testing::TempDir() + "/gvx_rt_" + std::to_string(getpid()) + ".gvx");
    PrefilterOptions pf;
    pf.brick_size = 16;  // sub-blocks on
    ASSERT_TRUE(Prefilter(ph, *path_, pf, nullptr).ok());
  }
  static void TearDownTestSuite() { std::remove(path_->c_str()); delete path_; }

  void SetUp() override { ASSERT_TRUE(StoreBrickSource::Open(*path_, &src_).ok()); }

  ViewParams View(const char* name, uint32_t size = 64) {
    ViewParams v;
    NamedView(name, src_->info(), &v.camera);
    v.width = v.height = size;
    v.quality = 8;
    GetPreset("ct-bone", src_->info(), &v.tf);
    return v;
  }

  // The converged image of v from a fresh CPU renderer over the test store.
  Image FreshConverged(const ViewParams& v) {
    RendererOptions o;
    o.device = "cpu";
    std::unique_ptr<Renderer> r;
    Image img;
    FrameStats st;
    EXPECT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
    EXPECT_TRUE(r && r->RenderConverged(v, &img, &st).ok());
    EXPECT_TRUE(st.converged);
    return img;
  }

  // A fresh CPU renderer over the test store, and its level 0 for the reference renderer.
  void CpuRendererAndDense(std::unique_ptr<Renderer>* r, DenseVolume* vol) {
    RendererOptions o;
    o.device = "cpu";
    ASSERT_TRUE(Renderer::Create(src_.get(), o, r).ok());
    ASSERT_TRUE(LoadDense(src_.get(), vol).ok());
  }

  double CacheGbForSlots(double slots) {
    return slots * src_->brick_bytes() / double(1ull << 30);
  }

  static std::string* path_;
  std::unique_ptr<StoreBrickSource> src_;
};
std::string* RendererTest::path_ = nullptr;

double Rms(const Image& a, const Image& b) {
  double se = 0;
  for (size_t i = 0; i < a.rgba.size(); ++i)
    for (int c = 0; c < 4; ++c) {
      double d = (int((a.rgba[i] >> (8 * c)) & 255) - int((b.rgba[i] >> (8 * c)) & 255)) / 255.0;
      se += d * d;
    }
  return std::sqrt(se / (4.0 * a.rgba.size()));
}

TEST_F(RendererTest, FirstFrameAsksForTheRootThenConverges) {
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> r;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
  ViewParams v = View("anterior");
  Image img;
  FrameStats st;
  ASSERT_TRUE(r->RenderFrame(v, &img, &st).ok());
  EXPECT_EQ(st.misses, 1u);  // only the root brick
  EXPECT_EQ(st.uploaded, 1u);
  int frames = 1;
  while (!st.converged && frames < 200) {
    ASSERT_TRUE(r->RenderFrame(v, &img, &st).ok());
    ++frames;
  }
  EXPECT_TRUE(st.converged);
  EXPECT_LE(st.miss_list_bytes, 64u * 1024);
  // Converged means a further frame asks for nothing and uploads nothing.
  ASSERT_TRUE(r->RenderFrame(v, &img, &st).ok());
  EXPECT_EQ(st.misses, 0u);
  EXPECT_EQ(st.uploaded, 0u);
}

// Forwards to `inner` and counts how often each brick was fetched.
class KeyCountingSource : public BrickSource {
 public:
  explicit KeyCountingSource(BrickSource* inner) : inner_(inner) {}
  const VolumeInfo& info() const override { return inner_->info(); }
  const PyramidGeometry& pyramid() const override { return inner_->pyramid(); }
  const BrickEntry& entry(uint64_t index) const override { return inner_->entry(index); }
  Status Fetch(const std::vector<BrickKey>& keys, uint8_t* out, std::vector<bool>* ok) override {
    for (const BrickKey& k : keys) {
      ++times[std::make_tuple(k.level, k.x, k.y, k.z, int(k.variant))];
      ++fetched;
    }
    return inner_->Fetch(keys, out, ok);
  }
  std::map<std::tuple<uint32_t, uint32_t, uint32_t, uint32_t, int>, int> times;
  uint64_t fetched = 0;

 private:
  BrickSource* inner_;
};

// A store whose voxel axes do not span a volume (from before the pre-filter refused such
// geometry, or from another writer) cannot be rendered: Create says why instead of the marcher
// stepping through a non-invertible matrix.
TEST_F(RendererTest, SingularGeometryIsRefused) {
  struct Flat : KeyCountingSource {
    using KeyCountingSource::KeyCountingSource;
    VolumeInfo flat;
    const VolumeInfo& info() const override { return flat; }
  } src(src_.get());
  src.flat = src_->info();
  src.flat.patient_matrix[5] = 0;  // the j axis loses its length
  src.flat.patient_matrix[1] = src.flat.patient_matrix[4] = src.flat.patient_matrix[9] = 0;
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> r;
  const Status s = Renderer::Create(&src, o, &r);
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.message().find("geometry is singular"), std::string::npos) << s.message();
}

// A budget past what uint64 counts saturates: every brick, as a large finite one gives. (The
// tools no longer take one, --cache-gb is at most kMaxCacheGb; the API still does, and the byte
// count used to overflow to a cache of 8 slots.)
TEST_F(RendererTest, ABudgetBeyondUint64HoldsEveryBrick) {
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> large, huge;
  o.cache_gb = kMaxCacheGb;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &large).ok());
  o.cache_gb = 1e300;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &huge).ok());
  EXPECT_EQ(huge->pool_config().slot_count, large->pool_config().slot_count);
  EXPECT_GT(large->pool_config().slot_count, 8u);
}

TEST_F(RendererTest, EachBrickFetchedOnceWhenTheCacheHoldsEverything) {
  KeyCountingSource counting(src_.get());
  RendererOptions o;
  o.device = "cpu";
  o.cache_gb = 1;
  std::unique_ptr<Renderer> r;
  ASSERT_TRUE(Renderer::Create(&counting, o, &r).ok());
  ViewParams v = View("anterior");
  Image img;
  FrameStats st;
  uint64_t uploads = 0;
  for (int i = 0; i < 200 && !st.converged; ++i) {
    ASSERT_TRUE(r->RenderFrame(v, &img, &st).ok());
    uploads += st.uploaded;
  }
  ASSERT_TRUE(st.converged);
  EXPECT_EQ(uploads, counting.fetched);
  // Another view of the same data needs only what it has not seen.
  ViewParams v2 = View("posterior");
  const size_t seen = counting.times.size();
  uploads = 0;
  st = FrameStats{};
  for (int i = 0; i < 200 && !st.converged; ++i) {
    ASSERT_TRUE(r->RenderFrame(v2, &img, &st).ok());
    uploads += st.uploaded;
  }
  ASSERT_TRUE(st.converged);
  // Nothing fetched twice over both views: every fetch was of a brick not seen before.
  for (const auto& kv : counting.times) EXPECT_EQ(kv.second, 1) << "brick fetched " << kv.second << " times";
  EXPECT_EQ(counting.fetched, counting.times.size());
  EXPECT_EQ(uploads, counting.times.size() - seen);  // the second view uploaded only new bricks
}

TEST_F(RendererTest, ConvergedMatchesReference) {
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> r;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
  ViewParams v = View("anterior", 80);
  Image img, ref;
  FrameStats st;
  ASSERT_TRUE(r->RenderConverged(v, &img, &st).ok());
  ASSERT_TRUE(st.converged);
  DenseVolume vol;
  ASSERT_TRUE(LoadDense(src_.get(), &vol).ok());
  RenderReference(*r, vol, v, &ref);
  const double rms = Rms(img, ref);
  EXPECT_GT(20 * std::log10(1 / std::max(rms, 1e-9)), 40.0);
}

TEST_F(RendererTest, ValueOutputMatchesReferenceForMipMinIpAndSlab) {
  std::unique_ptr<Renderer> r;
  DenseVolume vol;
  CpuRendererAndDense(&r, &vol);
  if (HasFatalFailure()) return;
  const double span = src_->info().value_max - src_->info().value_min;
  for (RenderMode mode : {RenderMode::kMip, RenderMode::kMinIp, RenderMode::kSlice}) {
    ViewParams v = View("left", 64);
    v.mode = mode;
    v.slab_mm = mode == RenderMode::kSlice ? 20 : 0;
    v.want_value = true;
    v.want_depth = true;
    Image img, ref;
    FrameStats st;
    ASSERT_TRUE(r->RenderConverged(v, &img, &st).ok());
    ASSERT_TRUE(st.converged);
    RenderReference(*r, vol, v, &ref);
    ASSERT_EQ(img.value.size(), img.rgba.size());
    ASSERT_EQ(ref.value.size(), ref.rgba.size());
    size_t hits = 0, mismatched = 0;
    for (size_t i = 0; i < img.value.size(); ++i) {
      // The same pixels take a value on both sides.
      if (std::isfinite(img.depth[i]) != std::isfinite(ref.depth[i])) ++mismatched;
      if (!std::isfinite(img.depth[i]) || !std::isfinite(ref.depth[i])) continue;
      ++hits;
      // Within 1/255 of the value range (the texel weights' rounding; measured: at most 4.2 of
      // 2274 stored units, the tolerance is 8.9).
      EXPECT_NEAR(img.value[i], ref.value[i], span / 255.0) << "pixel " << i;
      if (::testing::Test::HasFailure()) return;
    }
    EXPECT_GT(hits, img.value.size() / 4);
    EXPECT_EQ(mismatched, 0u);
  }
}

TEST_F(RendererTest, SmallCacheConvergesWhenTheWorkingSetFits) {
  // A zoomed view of one corner needs a fraction of the bricks.
  ViewParams v = View("anterior", 64);
  double c[3], rad;
  VolumeBounds(src_->info(), c, &rad);
  for (int i = 0; i < 3; ++i) v.camera.center[i] = c[i] - rad * 0.3;
  v.camera.eye[0] = v.camera.center[0];
  v.camera.eye[1] = v.camera.center[1] - rad * 0.9;
  v.camera.eye[2] = v.camera.center[2];
  RendererOptions big;
  big.device = "cpu";
  std::unique_ptr<Renderer> rb;
  ASSERT_TRUE(Renderer::Create(src_.get(), big, &rb).ok());
  Image want, got;
  FrameStats st;
  ASSERT_TRUE(rb->RenderConverged(v, &want, &st).ok());
  ASSERT_TRUE(st.converged);
  const uint64_t total = src_->pyramid().total_bricks;
  RendererOptions small;
  small.device = "cpu";
  small.cache_gb = CacheGbForSlots(double(total) * 0.45);
  std::unique_ptr<Renderer> rs;
  ASSERT_TRUE(Renderer::Create(src_.get(), small, &rs).ok());
  ASSERT_LT(rs->pool_config().slot_count, total / 2);
  ASSERT_TRUE(rs->RenderConverged(v, &got, &st).ok());
  EXPECT_TRUE(st.converged);
  // Same bricks, other atlas slots: texture coordinates round differently by a hair.
  EXPECT_LT(Rms(want, got), 0.1 / 255);
}

TEST_F(RendererTest, TinyCacheDegradesToCoarserButNeverBreaks) {
  RendererOptions o;
  o.device = "cpu";
  o.cache_gb = CacheGbForSlots(12);
  std::unique_ptr<Renderer> r;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
  ViewParams v = View("anterior");
  v.mode = RenderMode::kMip;
  Image img;
  FrameStats st;
  for (int i = 0; i < 30; ++i) ASSERT_TRUE(r->RenderFrame(v, &img, &st).ok());
  EXPECT_FALSE(st.converged);
  // Still an image of the body (coarse levels), not an empty frame.
  size_t lit = 0;
  for (uint32_t px : img.rgba) lit += (px >> 24) > 0;
  EXPECT_GT(lit, img.rgba.size() / 10);
}

TEST_F(RendererTest, SourceOutageKeepsFramesComingThenRefines) {
  FaultInjectingSource flaky(src_.get());
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> r;
  ASSERT_TRUE(Renderer::Create(&flaky, o, &r).ok());
  ViewParams v = View("anterior");
  Image img;
  FrameStats st;
  // One frame brings the root; the view's own bricks are asked for from the next one on.
  ASSERT_TRUE(r->RenderFrame(v, &img, &st).ok());
  flaky.down = true;
  bool saw_down = false;
  for (int i = 0; i < 10; ++i) {
    ASSERT_TRUE(r->RenderFrame(v, &img, &st).ok());
    EXPECT_FALSE(st.converged);
    EXPECT_EQ(st.uploaded, 0u);
    saw_down = saw_down || !st.source_ok;
  }
  EXPECT_TRUE(saw_down);  // the stats say so
  flaky.down = false;
  for (int i = 0; i < 300 && !st.converged; ++i) ASSERT_TRUE(r->RenderFrame(v, &img, &st).ok());
  EXPECT_TRUE(st.converged);
}

// ---- the host-memory brick cache ----------------------------------------------------------

std::vector<BrickKey> KeysOf(const BrickSource& s, size_t first, size_t n) {
  std::vector<BrickKey> k;
  for (size_t i = first; i < first + n && i < s.pyramid().total_bricks; ++i)
    k.push_back(s.pyramid().KeyOf(i));
  return k;
}

std::vector<uint8_t> Direct(BrickSource* s, const std::vector<BrickKey>& keys) {
  std::vector<uint8_t> b(keys.size() * s->brick_bytes());
  std::vector<bool> ok;
  EXPECT_TRUE(s->Fetch(keys, b.data(), &ok).ok());
  for (bool o : ok) EXPECT_TRUE(o);
  return b;
}

TEST_F(RendererTest, HostCacheCountsHitsAndMissesAndReturnsTheSameBytes) {
  FaultInjectingSource counting(src_.get());
  HostBrickCache cache(&counting, 1ull << 30);
  const size_t bb = src_->brick_bytes();
  std::vector<BrickKey> a = KeysOf(*src_, 0, 20);
  std::vector<uint8_t> want = Direct(src_.get(), a);
  std::vector<uint8_t> got(a.size() * bb, 0xAB);
  std::vector<bool> ok;
  ASSERT_TRUE(cache.Fetch(a, got.data(), &ok).ok());
  EXPECT_EQ(got, want);
  HostBrickCache::Stats st = cache.stats();
  EXPECT_EQ(st.misses, 20u);
  EXPECT_EQ(st.hits, 0u);
  EXPECT_EQ(st.resident, 20u);
  EXPECT_EQ(counting.fetched, 20u);
  // All hits: the inner source is not asked again.
  std::fill(got.begin(), got.end(), 0);
  ASSERT_TRUE(cache.Fetch(a, got.data(), &ok).ok());
  EXPECT_EQ(got, want);
  EXPECT_EQ(cache.stats().hits, 20u);
  EXPECT_EQ(counting.fetched, 20u);
  // Mixed, out of order: ten cached, five new, interleaved.
  std::vector<BrickKey> mixed;
  std::vector<BrickKey> fresh = KeysOf(*src_, 40, 5);
  for (int i = 0; i < 10; ++i) {
    mixed.push_back(a[size_t(19 - 2 * i)]);
    if (i < 5) mixed.push_back(fresh[size_t(i)]);
  }
  std::vector<uint8_t> want_mixed = Direct(src_.get(), mixed);
  std::vector<uint8_t> got_mixed(mixed.size() * bb, 0);
  ASSERT_TRUE(cache.Fetch(mixed, got_mixed.data(), &ok).ok());
  EXPECT_EQ(got_mixed, want_mixed);
  st = cache.stats();
  EXPECT_EQ(st.hits, 30u);
  EXPECT_EQ(st.misses, 25u);
  EXPECT_EQ(counting.fetched, 25u);
  for (const BrickKey& k : fresh) EXPECT_TRUE(cache.Contains(k));
}

TEST_F(RendererTest, HostCacheKeepsToItsBudgetLeastRecentlyUsedOut) {
  const size_t bb = src_->brick_bytes();
  const uint64_t budget = 5 * bb + bb / 2;  // room for 5 bricks, not 6
  HostBrickCache cache(src_.get(), budget);
  EXPECT_EQ(cache.stats().capacity, 5u);
  std::vector<BrickKey> k = KeysOf(*src_, 0, 12);
  std::vector<uint8_t> buf(bb);
  std::vector<bool> ok;
  for (size_t i = 0; i < 5; ++i) ASSERT_TRUE(cache.Fetch({k[i]}, buf.data(), &ok).ok());
  ASSERT_TRUE(cache.Fetch({k[0]}, buf.data(), &ok).ok());  // k0 is now the most recent
  ASSERT_TRUE(cache.Fetch({k[5]}, buf.data(), &ok).ok());  // evicts k1, the least recent
  EXPECT_TRUE(cache.Contains(k[0]));
  EXPECT_FALSE(cache.Contains(k[1]));
  EXPECT_TRUE(cache.Contains(k[5]));
  // A batch larger than the whole cache: every brick still arrives, the cache stays in budget.
  std::vector<uint8_t> all(k.size() * bb);
  ASSERT_TRUE(cache.Fetch(k, all.data(), &ok).ok());
  EXPECT_EQ(all, Direct(src_.get(), k));
  const HostBrickCache::Stats st = cache.stats();
  EXPECT_EQ(st.resident, 5u);
  EXPECT_LE(st.resident_bytes, budget);
  EXPECT_GE(st.evicted, 1u);
  // No budget at all: a pass-through.
  HostBrickCache none(src_.get(), 0);
  ASSERT_TRUE(none.Fetch(k, all.data(), &ok).ok());
  EXPECT_EQ(all, Direct(src_.get(), k));
  EXPECT_EQ(none.stats().resident, 0u);
}

TEST_F(RendererTest, HostCacheDoesNotCacheFailures) {
  FaultInjectingSource flaky(src_.get());
  HostBrickCache cache(&flaky, 1ull << 30);
  const size_t bb = src_->brick_bytes();
  // Level-0 bricks (the first in index order) fail, a coarser one arrives.
  std::vector<BrickKey> k = KeysOf(*src_, 0, 3);
  const BrickKey coarse = src_->pyramid().KeyOf(src_->pyramid().total_bricks - 1);
  ASSERT_EQ(k[0].level, 0u);
  ASSERT_GT(coarse.level, 0u);
  k.push_back(coarse);
  flaky.fail_level_below = 1;
  std::vector<uint8_t> buf(k.size() * bb);
  std::vector<bool> ok;
  ASSERT_TRUE(cache.Fetch(k, buf.data(), &ok).ok());
  EXPECT_FALSE(ok[0]);
  EXPECT_TRUE(ok[3]);
  EXPECT_FALSE(cache.Contains(k[0]));
  EXPECT_TRUE(cache.Contains(coarse));
  EXPECT_EQ(cache.stats().not_cached, 3u);
  // Source down: a batch with nothing cached is an error, one with a hit delivers the hit.
  flaky.down = true;
  EXPECT_FALSE(cache.Fetch({k[0]}, buf.data(), &ok).ok());
  ASSERT_TRUE(cache.Fetch({k[0], coarse}, buf.data(), &ok).ok());
  EXPECT_FALSE(ok[0]);
  EXPECT_TRUE(ok[1]);
  // Back up: the failed bricks are fetched now (they were never cached as failures).
  flaky.down = false;
  flaky.fail_level_below = 0;
  ASSERT_TRUE(cache.Fetch(k, buf.data(), &ok).ok());
  for (bool o : ok) EXPECT_TRUE(o);
  EXPECT_EQ(buf, Direct(src_.get(), k));
  EXPECT_TRUE(cache.Contains(k[0]));
}

TEST_F(RendererTest, HostCacheSharedByThreadsStaysCorrect) {
  const size_t bb = src_->brick_bytes();
  const size_t n = std::min<size_t>(60, src_->pyramid().total_bricks);
  std::vector<BrickKey> keys = KeysOf(*src_, 0, n);
  const std::vector<uint8_t> want = Direct(src_.get(), keys);
  HostBrickCache cache(src_.get(), 16 * bb);  // far smaller than the keys: evictions race fetches
  std::vector<int> bad(4, 0);
  std::vector<std::thread> th;
  for (int t = 0; t < 4; ++t)
    th.emplace_back([&, t] {
      std::mt19937 rng(uint32_t(t) + 1);
      std::vector<uint8_t> buf(8 * bb);
      std::vector<bool> ok;
      for (int it = 0; it < 40; ++it) {
        std::vector<size_t> pick;
        std::vector<BrickKey> k;
        for (int j = 0; j < 8; ++j) {
          pick.push_back(rng() % n);
          k.push_back(keys[pick.back()]);
        }
        if (!cache.Fetch(k, buf.data(), &ok).ok()) { ++bad[size_t(t)]; continue; }
        for (size_t j = 0; j < k.size(); ++j)
          if (!ok[j] || std::memcmp(buf.data() + j * bb, want.data() + pick[j] * bb, bb) != 0)
            ++bad[size_t(t)];
      }
    });
  for (auto& x : th) x.join();
  for (int b : bad) EXPECT_EQ(b, 0);
  const HostBrickCache::Stats st = cache.stats();
  EXPECT_LE(st.resident, 16u);
  EXPECT_EQ(st.hits + st.misses, 4u * 40u * 8u);
}

TEST_F(RendererTest, HostCacheKeepsVariantsApartAndSharesLevelZero) {
  ASSERT_EQ(src_->pyramid().variants, 3u);
  FaultInjectingSource counting(src_.get());
  HostBrickCache cache(&counting, 1ull << 30);
  const BrickKey root = src_->pyramid().KeyOf(src_->pyramid().total_bricks - 1);
  ASSERT_GT(root.level, 0u);
  std::vector<BrickKey> keys;
  for (BrickVariant v : {BrickVariant::kMean, BrickVariant::kMax, BrickVariant::kMin}) {
    BrickKey k = root;
    k.variant = v;
    keys.push_back(k);
  }
  const std::vector<uint8_t> want = Direct(src_.get(), keys);
  const size_t bb = src_->brick_bytes();
  // Three bricks of one position, three different pyramids.
  EXPECT_NE(std::memcmp(want.data(), want.data() + bb, bb), 0);
  EXPECT_NE(std::memcmp(want.data(), want.data() + 2 * bb, bb), 0);
  std::vector<uint8_t> got(keys.size() * bb);
  std::vector<bool> ok;
  for (int pass = 0; pass < 2; ++pass) {  // misses, then hits: each variant from its own slot
    for (size_t i = 0; i < keys.size(); ++i)
      ASSERT_TRUE(cache.Fetch({keys[i]}, got.data() + i * bb, &ok).ok());
    EXPECT_EQ(got, want);
  }
  EXPECT_EQ(cache.stats().resident, 3u);
  EXPECT_EQ(counting.fetched, 3u);
  // Level 0 is one brick in every variant: cached once.
  BrickKey l0{0, 1, 1, 1};
  ASSERT_TRUE(cache.Fetch({l0}, got.data(), &ok).ok());
  l0.variant = BrickVariant::kMax;
  ASSERT_TRUE(cache.Fetch({l0}, got.data() + bb, &ok).ok());
  EXPECT_TRUE(ok[0]);
  EXPECT_EQ(std::memcmp(got.data(), got.data() + bb, bb), 0);
  EXPECT_EQ(counting.fetched, 4u);
  EXPECT_TRUE(cache.Contains(l0));
}

TEST_F(RendererTest, RendererOverAWarmHostCacheNeedsNothingFromTheStore) {
  FaultInjectingSource counting(src_.get());
  HostBrickCache cache(&counting, 1ull << 30);
  RendererOptions o;
  o.device = "cpu";
  ViewParams v = View("anterior", 80);
  const Image direct = FreshConverged(v);
  Image first, second;
  FrameStats st;
  {
    std::unique_ptr<Renderer> r;
    ASSERT_TRUE(Renderer::Create(&cache, o, &r).ok());
    ASSERT_TRUE(r->RenderConverged(v, &first, &st).ok());
    ASSERT_TRUE(st.converged);
  }
  const uint64_t from_store = counting.fetched;
  EXPECT_GT(from_store, 0u);
  cache.ResetCounters();
  uint64_t uploaded = 0;
  {
    // A second GPU pool (here a second CPU one) on the same cache: every brick from RAM.
    std::unique_ptr<Renderer> r;
    ASSERT_TRUE(Renderer::Create(&cache, o, &r).ok());
    st = FrameStats{};
    for (int i = 0; i < 200 && !st.converged; ++i) {
      ASSERT_TRUE(r->RenderFrame(v, &second, &st).ok());
      uploaded += st.uploaded;
    }
    ASSERT_TRUE(st.converged);
  }
  EXPECT_EQ(counting.fetched, from_store);
  EXPECT_EQ(cache.stats().misses, 0u);
  EXPECT_EQ(cache.stats().hits, uploaded);
  EXPECT_LT(Rms(first, direct), 0.1 / 255);
  EXPECT_LT(Rms(second, direct), 0.1 / 255);
}

// ---- descent and invisible-node skipping --------------------------------------------------

struct Converged {
  Image img;
  int frames = 0;
  uint64_t uploaded = 0, masked = 0, passed_over = 0, refined = 0;
  bool converged = false;
};

Converged RenderUntilConverged(Renderer* r, const ViewParams& v) {
  Converged c;
  FrameStats st;
  for (int i = 0; i < 300 && !st.converged; ++i) {
    if (!r->RenderFrame(v, &c.img, &st).ok()) break;
    ++c.frames;
    c.uploaded += st.uploaded;
    c.masked += st.masked;
    c.passed_over += st.passed_over;
    c.refined += st.refined;
  }
  c.converged = st.converged;
  return c;
}

// A fresh CPU renderer over `src` with options `o`, rendered until `v` converges.
Converged ConvergeOnCpu(BrickSource* src, RendererOptions o, const ViewParams& v) {
  o.device = "cpu";
  std::unique_ptr<Renderer> r;
  if (!Renderer::Create(src, o, &r).ok()) {
    ADD_FAILURE() << "Renderer::Create";
    return Converged{};
  }
  return RenderUntilConverged(r.get(), v);
}

TEST_F(RendererTest, DirectDescentGivesTheSameImageInFewerFramesWithFewerBricks) {
  for (const char* name : {"anterior", "left", "superior"}) {
    ViewParams v = View(name, 96);
    v.quality = 4;
    RendererOptions o;
    o.device = "cpu";
    o.skip_invisible = false;
    o.refine_to_target = false;
    std::unique_ptr<Renderer> paper, direct;
    ASSERT_TRUE(Renderer::Create(src_.get(), o, &paper).ok());
    o.refine_to_target = true;
    ASSERT_TRUE(Renderer::Create(src_.get(), o, &direct).ok());
    const Converged a = RenderUntilConverged(paper.get(), v);
    const Converged b = RenderUntilConverged(direct.get(), v);
    ASSERT_TRUE(a.converged && b.converged) << name;
    EXPECT_LT(Rms(a.img, b.img), 0.1 / 255) << name;
    EXPECT_LT(b.frames, a.frames) << name;
    EXPECT_LE(b.frames, 4) << name;  // root, target bricks, converged (+1 for a late ask)
    EXPECT_LT(b.uploaded, a.uploaded) << name;  // no bricks of levels every ray passes through
    std::printf("  %s: coarse-to-fine %d frames %llu bricks, direct %d frames %llu bricks\n", name,
                a.frames, (unsigned long long)a.uploaded, b.frames, (unsigned long long)b.uploaded);
  }
  // Orthographic: one target level for the whole view.
  ViewParams v = View("anterior", 64);
  v.camera.ortho = true;
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> paper, direct;
  o.refine_to_target = false;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &paper).ok());
  o.refine_to_target = true;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &direct).ok());
  const Converged a = RenderUntilConverged(paper.get(), v);
  const Converged b = RenderUntilConverged(direct.get(), v);
  ASSERT_TRUE(a.converged && b.converged);
  EXPECT_LT(Rms(a.img, b.img), 0.1 / 255);
  EXPECT_LT(b.frames, a.frames);
}

// Direct descent refines only cells the rays can sample: none that a clip box, a clip plane or
// the near/far planes cut away, and the image is still the one the rays' own requests give.
TEST_F(RendererTest, DirectDescentRefinesNothingThatClippingCutsAway) {
  const ViewParams full = View("anterior", 96);
  ViewParams box = full, plane = full, slab = full;
  box.clip_hi[0] = 0.35;  // the patient's right third
  plane.clip_plane = true;  // keep what lies above 70% of the volume's height
  plane.clip_normal[0] = 0; plane.clip_normal[1] = 0; plane.clip_normal[2] = 1;
  {
    const double* m = src_->info().patient_matrix;
    const uint32_t* n = src_->info().dims;
    plane.clip_offset = -(m[8] * 0.5 * n[0] + m[9] * 0.5 * n[1] + m[10] * 0.7 * n[2] + m[11]);
  }
  const double dist = Length(V3(float(full.camera.eye[0] - full.camera.center[0]),
                                float(full.camera.eye[1] - full.camera.center[1]),
                                float(full.camera.eye[2] - full.camera.center[2])));
  ASSERT_TRUE(SetNearFar(dist - 30, dist + 10, &slab.camera).ok());
  auto run = [&](const ViewParams& v, bool direct) {
    RendererOptions o;
    o.skip_invisible = false;
    o.refine_to_target = direct;
    return ConvergeOnCpu(src_.get(), o, v);
  };
  const Converged whole = run(full, true);
  ASSERT_TRUE(whole.converged);
  for (const ViewParams* v : {&box, &plane, &slab}) {
    const Converged paper = run(*v, false), direct = run(*v, true);
    ASSERT_TRUE(paper.converged && direct.converged);
    EXPECT_LT(Rms(paper.img, direct.img), 0.1 / 255);
    EXPECT_GT(Rms(whole.img, direct.img), 1.0 / 255);  // the clip changed the picture
    EXPECT_LT(direct.refined, whole.refined * 3 / 4);
    EXPECT_LT(direct.uploaded, whole.uploaded);
    std::printf("  clipped: %llu tiles, %llu bricks (unclipped %llu, %llu)\n",
                (unsigned long long)direct.refined, (unsigned long long)direct.uploaded,
                (unsigned long long)whole.refined, (unsigned long long)whole.uploaded);
  }
}

// An MPR samples only its plane (or slab): direct descent refines the cells that meet it, not
// the whole frustum, and the image is the one the rays' own requests give.
TEST_F(RendererTest, DirectDescentRefinesOnlyAroundTheMprPlane) {
  ViewParams full = View("anterior", 96);
  full.mode = RenderMode::kMip;
  ViewParams thin = full, slab = full;
  thin.mode = slab.mode = RenderMode::kSlice;
  slab.slab_mm = 12;
  auto run = [&](const ViewParams& v, bool direct) {
    RendererOptions o;
    o.refine_to_target = direct;
    return ConvergeOnCpu(src_.get(), o, v);
  };
  const Converged whole = run(full, true);
  ASSERT_TRUE(whole.converged);
  for (const ViewParams* v : {&thin, &slab}) {
    const Converged paper = run(*v, false), direct = run(*v, true);
    ASSERT_TRUE(paper.converged && direct.converged);
    EXPECT_LT(Rms(paper.img, direct.img), 0.1 / 255);
    EXPECT_LT(direct.refined, whole.refined);
    EXPECT_LT(direct.uploaded, whole.uploaded);
    std::printf("  MPR (slab %.0f mm): %llu tiles, %llu bricks (MIP of the frustum %llu, %llu)\n",
                v->slab_mm, (unsigned long long)direct.refined, (unsigned long long)direct.uploaded,
                (unsigned long long)whole.refined, (unsigned long long)whole.uploaded);
  }
}

TEST_F(RendererTest, SkippingInvisibleNodesKeepsTheImageAndUndoesOnANewTransferFunction) {
  ViewParams bone = View("anterior", 96);
  ViewParams soft = bone;
  GetPreset("ct-soft-tissue", src_->info(), &soft.tf);
  RendererOptions o;
  o.device = "cpu";
  o.skip_invisible = false;
  std::unique_ptr<Renderer> plain, skip;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &plain).ok());
  o.skip_invisible = true;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &skip).ok());
  const Converged a = RenderUntilConverged(plain.get(), bone);
  const Converged b = RenderUntilConverged(skip.get(), bone);
  ASSERT_TRUE(a.converged && b.converged);
  EXPECT_LT(Rms(a.img, b.img), 0.1 / 255);
  // The bone preset hides soft tissue: its bricks stay away. The rays themselves stop at
  // invisible nodes without asking for them (Descend), so the host's masking fetches no fewer.
  EXPECT_LE(b.uploaded, a.uploaded);
  // Another transfer function on the same renderer: what was hidden is shown again.
  const Converged c = RenderUntilConverged(skip.get(), soft);
  std::unique_ptr<Renderer> fresh;
  o.skip_invisible = false;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &fresh).ok());
  const Converged d = RenderUntilConverged(fresh.get(), soft);
  ASSERT_TRUE(c.converged && d.converged);
  EXPECT_LT(Rms(c.img, d.img), 0.1 / 255);
  EXPECT_LT(a.uploaded, d.uploaded);  // soft tissue shows more of the volume than bone
  // And against the reference renderer, with skipping on.
  DenseVolume vol;
  ASSERT_TRUE(LoadDense(src_.get(), &vol).ok());
  Image ref;
  RenderReference(*skip, vol, soft, &ref);
  EXPECT_GT(20 * std::log10(1 / std::max(Rms(c.img, ref), 1e-9)), 40.0);
  // MIP is never masked (a node's visibility depends on the ray there).
  ViewParams mip = bone;
  mip.mode = RenderMode::kMip;
  const Converged m = RenderUntilConverged(skip.get(), mip);
  EXPECT_TRUE(m.converged);
  EXPECT_EQ(m.masked, 0u);
}

// ---- max and min pyramids (MIP/MinIP at coarse levels) ------------------------------------

// A 64^3 uint16 volume, 1 mm voxels: `background` everywhere and `line` along x at (y 29, z 37),
// one voxel thin (a vessel); or, with random = true, uniform noise in [0, 4000).
class TestVolume : public SlabSource {
 public:
  TestVolume(uint16_t background, uint16_t line, bool random = false) : v_(64 * 64 * 64) {
    info_.dtype = DType::kUInt16;
    info_.dims[0] = info_.dims[1] = info_.dims[2] = 64;
    std::mt19937 rng(17);
    for (uint32_t z = 0; z < 64; ++z)
      for (uint32_t y = 0; y < 64; ++y)
        for (uint32_t x = 0; x < 64; ++x)
          v_[(z * 64 + y) * 64 + x] =
              random ? uint16_t(rng() % 4000) : (y == 29 && z == 37 ? line : background);
  }
  const VolumeInfo& info() const override { return info_; }
  Status ReadSlices(uint32_t z0, uint32_t n, void* dst) override {
    std::memcpy(dst, v_.data() + size_t(z0) * 64 * 64, size_t(n) * 64 * 64 * 2);
    return Status::Ok();
  }
  uint16_t At(uint32_t x, uint32_t y, uint32_t z) const { return v_[(z * 64 + y) * 64 + x]; }

 private:
  VolumeInfo info_;
  std::vector<uint16_t> v_;
};

std::unique_ptr<StoreBrickSource> MakeStore(SlabSource& src, const PrefilterOptions& pf,
                                            const char* name) {
  const std::string path = ::testing::TempDir() + "/gvx_x_" + std::to_string(getpid()) + "_" + name;
  EXPECT_TRUE(Prefilter(src, path, pf, nullptr).ok());
  std::unique_ptr<StoreBrickSource> s;
  EXPECT_TRUE(StoreBrickSource::Open(path, &s).ok());
  std::remove(path.c_str());  // the reader keeps the file open
  return s;
}

std::unique_ptr<StoreBrickSource> MakeStore(SlabSource& src, bool extremes, const char* name) {
  PrefilterOptions pf;
  pf.brick_size = 8;  // 64 -> 32 -> 16 -> 8 voxels: levels 0..3
  pf.extremes = extremes;
  return MakeStore(src, pf, name);
}

// Aprons other than the default: 2 renders as well as 1 (the marcher reads the apron from the
// store), and 0 is refused at Create rather than filtered across slot borders.
TEST(RendererApron, WiderApronMatchesReferenceAndNoApronIsRefused) {
  PhantomOptions po;
  po.dims[0] = 48; po.dims[1] = 40; po.dims[2] = 56;
  po.fov_mm = 300;
  for (uint32_t apron : {0u, 2u}) {
    PhantomSource ph(po);
    PrefilterOptions pf;
    pf.brick_size = 16;
    pf.apron = apron;
    std::unique_ptr<StoreBrickSource> src = MakeStore(ph, pf, apron ? "apron2.gvx" : "apron0.gvx");
    ASSERT_TRUE(src);
    RendererOptions o;
    o.device = "cpu";
    std::unique_ptr<Renderer> r;
    const Status s = Renderer::Create(src.get(), o, &r);
    if (apron == 0) {
      EXPECT_FALSE(s.ok());
      EXPECT_NE(s.message().find("apron of 0"), std::string::npos) << s.message();
      continue;
    }
    ASSERT_TRUE(s.ok()) << s.message();
    DenseVolume vol;
    ASSERT_TRUE(LoadDense(src.get(), &vol).ok());
    for (RenderMode mode : {RenderMode::kDvr, RenderMode::kIso}) {
      ViewParams v;
      NamedView("anterior", src->info(), &v.camera);
      v.width = v.height = 80;
      v.quality = 8;
      v.mode = mode;
      GetPreset("ct-bone", src->info(), &v.tf);
      Image img, ref;
      FrameStats st;
      ASSERT_TRUE(r->RenderConverged(v, &img, &st).ok());
      ASSERT_TRUE(st.converged);
      RenderReference(*r, vol, v, &ref);
      EXPECT_GT(20 * std::log10(1 / std::max(Rms(img, ref), 1e-9)), 40.0) << int(mode);
    }
  }
}

// Orthographic, looking along +z, 16 x 16 pixels over the 64 mm volume: 4 mm per pixel, so the
// LOD is level 2, and every pixel centre sits on a level-2 voxel centre (x = 62 - 4i,
// y = 62 - 4j in level-0 voxel coordinates) while the samples along z fall on level-2 voxel
// centres and half-way between them.
ViewParams CoarseView(RenderMode mode) {
  ViewParams v;
  v.camera.center[0] = v.camera.center[1] = v.camera.center[2] = 31.5;
  v.camera.eye[0] = v.camera.eye[1] = 31.5;
  v.camera.eye[2] = 31.5 - 100;
  v.camera.up[0] = 0;
  v.camera.up[1] = 1;
  v.camera.up[2] = 0;
  v.camera.ortho = true;
  v.camera.ortho_height = 64;
  v.width = v.height = 16;
  v.quality = 1;
  v.mode = mode;
  v.has_window = true;
  v.window_center = 2500;
  v.window_width = 5000;
  v.want_value = true;
  return v;
}

struct Projection {
  Image img;
  FrameStats st;
  float max = -1e30f, min = 1e30f;  // over the value image
};

Projection Project(BrickSource* src, RenderMode mode, bool extremes = true) {
  RendererOptions o;
  o.device = "cpu";
  o.extremes = extremes;
  std::unique_ptr<Renderer> r;
  Projection p;
  EXPECT_TRUE(Renderer::Create(src, o, &r).ok());
  const ViewParams v = CoarseView(mode);
  EXPECT_EQ(LodLevel(r->BuildParams(v), 100.0f), 2);  // the level the test is about
  EXPECT_TRUE(r->RenderConverged(v, &p.img, &p.st).ok());
  EXPECT_TRUE(p.st.converged);
  for (float x : p.img.value) {
    p.max = std::max(p.max, x);
    p.min = std::min(p.min, x);
  }
  return p;
}

uint32_t Gray(uint32_t rgba) { return rgba & 255; }

TEST_F(RendererTest, ViewsThatCannotBeRenderedAreRefusedWithTheReason) {
  const ViewParams good = View("anterior");
  ASSERT_TRUE(CheckView(good).ok());
  struct Case {
    const char* why;
    void (*spoil)(ViewParams*);
  };
  const Case cases[] = {
      {"eye equals", [](ViewParams* v) { std::memcpy(v->camera.eye, v->camera.center, sizeof v->camera.eye); }},
      {"parallel", [](ViewParams* v) { for (int i = 0; i < 3; ++i) v->camera.up[i] = v->camera.center[i] - v->camera.eye[i]; }},
      {"up is zero", [](ViewParams* v) { v->camera.up[0] = v->camera.up[1] = v->camera.up[2] = 0; }},
      {"finite", [](ViewParams* v) { v->camera.eye[1] = NAN; }},
      {"finite", [](ViewParams* v) { v->camera.eye[1] = -1e300; }},  // was "up ... parallel"
      {"field of view", [](ViewParams* v) { v->camera.fov_deg = 0; }},
      {"field of view", [](ViewParams* v) { v->camera.fov_deg = 180; }},
      {"orthographic", [](ViewParams* v) { v->camera.ortho = true; v->camera.ortho_height = -1; }},
      {"image size", [](ViewParams* v) { v->width = 0; }},
      {"quality", [](ViewParams* v) { v->quality = 0; }},
      {"quality", [](ViewParams* v) { v->quality = NAN; }},
      {"step", [](ViewParams* v) { v->step_factor = -0.5; }},
      {"window", [](ViewParams* v) { v->has_window = true; v->window_width = 0; }},
      {"slab", [](ViewParams* v) { v->slab_mm = -1; }},
      // Past float range: the marcher's window became inf - (-inf) and drew black.
      {"window", [](ViewParams* v) { v->has_window = true; v->window_width = 1e39; }},
      {"window", [](ViewParams* v) { v->has_window = true; v->window_width = 400; v->window_center = -1e39; }},
      {"iso value", [](ViewParams* v) { v->iso_value = 1e39; }},
      {"slab", [](ViewParams* v) { v->slab_mm = 1e39; }},
      {"clip box", [](ViewParams* v) { v->clip_hi[2] = INFINITY; }},
      {"depth_alpha", [](ViewParams* v) { v->depth_alpha = 0; }},
  };
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> r;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
  for (const Case& c : cases) {
    ViewParams v = good;
    c.spoil(&v);
    const Status s = CheckView(v);
    EXPECT_FALSE(s.ok()) << c.why;
    EXPECT_NE(s.message().find(c.why), std::string::npos) << s.message();
    // The renderer refuses it too (a degenerate camera used to march NaN rays for ever).
    Image img;
    FrameStats st;
    EXPECT_FALSE(r->RenderFrame(v, &img, &st).ok()) << c.why;
  }
  // And renders the next good view as if nothing had happened.
  const Converged after = RenderUntilConverged(r.get(), good);
  EXPECT_TRUE(after.converged);
}

TEST(ClipRay, ANonFiniteRayDrawsNothing) {
  RenderParams p{};
  p.dims = V3(8, 8, 8);
  p.clip_lo = V3(0, 0, 0);
  p.clip_hi = V3(8, 8, 8);
  p.far_mm = kInf;
  float t0, t1;
  EXPECT_TRUE(ClipRay(p, V3(4, -10, 4), V3(0, 1, 0), &t0, &t1));
  EXPECT_FLOAT_EQ(t0, 10);
  EXPECT_FLOAT_EQ(t1, 18);
  EXPECT_FALSE(ClipRay(p, V3(4, -10, 4), V3(NAN, NAN, NAN), &t0, &t1));
  EXPECT_FALSE(ClipRay(p, V3(4, -10, 4), V3(0, 0, 0), &t0, &t1));
  EXPECT_FALSE(ClipRay(p, V3(4, -INFINITY, 4), V3(0, 1, 0), &t0, &t1));
  EXPECT_FALSE(ClipRay(p, V3(NAN, -10, 4), V3(0, 1, 0), &t0, &t1));
}

// A clip box beyond the volume (SetPatientClipBox then gives clip_lo > clip_hi on some axis):
// nothing to draw. The ray used to march the inverted box outside the volume, seconds a frame.
TEST(ClipRay, AClipBoxOutsideTheVolumeDrawsNothing) {
  RenderParams p{};
  p.dims = V3(8, 8, 8);
  p.far_mm = kInf;
  float t0, t1;
  p.clip_lo = V3(0, 0, 0);
  p.clip_hi = V3(8, 8, 8);
  ASSERT_TRUE(ClipRay(p, V3(-10, 4, 4), V3(1, 0, 0), &t0, &t1));
  p.clip_lo = V3(40, 0, 0);  // far beyond +x, as the clamped corners of a box at 1e6 mm
  p.clip_hi = V3(8, 8, 8);
  EXPECT_FALSE(ClipRay(p, V3(-10, 4, 4), V3(1, 0, 0), &t0, &t1));
  p.clip_lo = V3(0, 0, 3);  // empty along z only
  p.clip_hi = V3(8, 8, 3);
  EXPECT_FALSE(ClipRay(p, V3(-10, 4, 4), V3(1, 0, 0), &t0, &t1));
  ViewParams v;
  const double lo[3] = {1e6, 1e6, 1e6}, hi[3] = {1e6 + 10, 1e6 + 10, 1e6 + 10};
  VolumeInfo info;
  info.dims[0] = info.dims[1] = info.dims[2] = 8;
  for (int i = 0; i < 16; ++i) info.patient_matrix[i] = i % 5 == 0 ? 1 : 0;
  ASSERT_TRUE(SetPatientClipBox(info, lo, hi, &v).ok());
  EXPECT_FALSE(v.clip_lo[0] < v.clip_hi[0] && v.clip_lo[1] < v.clip_hi[1] &&
               v.clip_lo[2] < v.clip_hi[2]);
}

TEST_F(RendererTest, CacheTooSmallToConvergeStillEndsOnAFullSizeImage) {
  ViewParams v = View("anterior", 300);  // large enough for RenderConverged's sparse frames
  RendererOptions o;
  o.device = "cpu";
  o.cache_gb = CacheGbForSlots(2);
  std::unique_ptr<Renderer> r;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
  Image img;
  FrameStats st;
  ASSERT_TRUE(r->RenderConverged(v, &img, &st, 6).ok());
  EXPECT_FALSE(st.converged);
  EXPECT_EQ(img.width, 300u);
  EXPECT_EQ(img.rgba.size(), size_t(300) * 300);
  // Coarser, not empty and not wrong: against the converged image of a renderer with room for
  // everything, it shows a good part of the phantom (here 4591 pixels of 12536) and almost
  // nothing where the converged image has nothing (21: the coarse level's blur at the edges).
  size_t lit = 0;
  for (uint32_t px : img.rgba) lit += (px >> 24) > 0;
  {
    std::unique_ptr<Renderer> full;
    RendererOptions of;
    of.device = "cpu";
    ASSERT_TRUE(Renderer::Create(src_.get(), of, &full).ok());
    Image ref;
    FrameStats sf;
    ASSERT_TRUE(full->RenderConverged(v, &ref, &sf).ok());
    size_t lit_ref = 0, outside = 0;
    for (size_t i = 0; i < ref.rgba.size(); ++i) {
      lit_ref += (ref.rgba[i] >> 24) > 0;
      outside += (img.rgba[i] >> 24) > 0 && (ref.rgba[i] >> 24) == 0;
    }
    EXPECT_GT(lit, lit_ref / 5);
    EXPECT_LT(outside, lit / 20);
  }
  EXPECT_FALSE(r->RenderConverged(v, &img, &st, 0).ok());
}

// A volume held in memory, for stores built from an analytic function.
class ArraySlabs : public SlabSource {
 public:
  ArraySlabs(const VolumeInfo& info, std::vector<uint16_t> v) : info_(info), v_(std::move(v)) {}
  const VolumeInfo& info() const override { return info_; }
  Status ReadSlices(uint32_t z0, uint32_t count, void* dst) override {
    const size_t slice = size_t(info_.dims[0]) * info_.dims[1];
    std::memcpy(dst, v_.data() + z0 * slice, count * slice * sizeof(uint16_t));
    return Status::Ok();
  }

 private:
  VolumeInfo info_;
  std::vector<uint16_t> v_;
};

// Opacity is per millimetre (the protocol's unit): the same tissue sampled at 1 mm and at 0.5 mm
// voxels is equally opaque, and as opaque as the integral of its opacity along the ray (double,
// fine steps). The tissue: a slab across y, 1000 over 2 mm around the middle with Gaussian sides
// of 2.5 mm (smooth, so both voxel sizes sample the same function); "grayscale" preset over [0,
// 1000]: opacity per mm from 0 at 150 to 0.25 at 1000.
TEST(OpacityUnits, TheSameTissueAtTwoVoxelSizesIsEquallyOpaque) {
  const double extent[3] = {32, 40, 32}, peak = 1000;
  auto profile = [&](double y) {
    const double off = std::max(std::fabs(y - extent[1] / 2) - 1.0, 0.0);
    return peak * std::exp(-(off / 2.5) * (off / 2.5));
  };
  auto alpha_mm = [&](double v) { return std::clamp(0.25 * (v - 150) / 850, 0.0, 0.25); };
  double log_t = 0;
  const int n = 400000;
  for (int i = 0; i < n; ++i) log_t += std::log1p(-alpha_mm(profile((i + 0.5) * extent[1] / n)));
  const double want = 1 - std::exp(log_t * extent[1] / n);
  const double per_voxel_half_mm = 1 - std::exp(2 * log_t * extent[1] / n);  // the old unit
  ASSERT_GT(want, 0.5);
  ASSERT_GT(per_voxel_half_mm - want, 0.1);
  double got[2];
  for (int k = 0; k < 2; ++k) {
    const double sp = k == 0 ? 1.0 : 0.5;
    VolumeInfo info;
    for (int a = 0; a < 3; ++a) info.dims[a] = uint32_t(std::lround(extent[a] / sp));
    const double spacing[3] = {sp, sp, sp}, origin[3] = {sp / 2, sp / 2, sp / 2};
    const double dir[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
    info.SetGeometry(spacing, origin, dir);
    std::vector<uint16_t> v(info.VoxelCount());
    for (uint32_t z = 0; z < info.dims[2]; ++z)
      for (uint32_t y = 0; y < info.dims[1]; ++y)
        for (uint32_t x = 0; x < info.dims[0]; ++x)
          v[(size_t(z) * info.dims[1] + y) * info.dims[0] + x] =
              uint16_t(std::lround(profile((y + 0.5) * sp)));
    ArraySlabs slabs(info, std::move(v));
    const std::string path = ::testing::TempDir() + "/gvx_opacity_" + std::to_string(getpid()) +
                             "_" + std::to_string(k) + ".gvx";
    PrefilterOptions pf;
    pf.brick_size = 16;
    ASSERT_TRUE(Prefilter(slabs, path, pf, nullptr).ok());
    std::unique_ptr<StoreBrickSource> src;
    ASSERT_TRUE(StoreBrickSource::Open(path, &src).ok());
    ViewParams view;
    view.camera.ortho = true;
    ASSERT_TRUE(NamedView("anterior", src->info(), &view.camera));
    ASSERT_TRUE(GetPreset("grayscale", src->info(), &view.tf));
    view.width = view.height = 64;
    view.shading = false;
    RendererOptions o;
    o.device = "cpu";
    std::unique_ptr<Renderer> r;
    ASSERT_TRUE(Renderer::Create(src.get(), o, &r).ok());
    Image img;
    FrameStats st;
    ASSERT_TRUE(r->RenderConverged(view, &img, &st, 50).ok());
    ASSERT_TRUE(st.converged);
    double sum = 0, lo = 1, hi = 0;
    for (uint32_t y = 24; y < 40; ++y)
      for (uint32_t x = 24; x < 40; ++x) {
        const double a = (img.rgba[y * 64 + x] >> 24) / 255.0;
        sum += a;
        lo = std::min(lo, a);
        hi = std::max(hi, a);
      }
    got[k] = sum / 256;
    EXPECT_LE(hi - lo, 2.0 / 255) << sp;  // uniform across the slab's face
    EXPECT_NEAR(got[k], want, 0.02) << sp;
    r.reset();
    src.reset();
    std::remove(path.c_str());
  }
  EXPECT_NEAR(got[0], got[1], 0.02);
  std::printf("  opacity: integral %.4f, 1 mm voxels %.4f, 0.5 mm voxels %.4f (old unit: %.4f)\n",
              want, got[0], got[1], per_voxel_half_mm);
}

TEST(Extremes, MipKeepsAThinBrightVesselAtLevelTwo) {
  TestVolume vol(1000, 4000);  // a bright vessel in a dark background
  std::unique_ptr<StoreBrickSource> with = MakeStore(vol, true, "vessel_x.gvx");
  std::unique_ptr<StoreBrickSource> without = MakeStore(vol, false, "vessel_m.gvx");
  ASSERT_EQ(with->pyramid().variants, 3u);
  ASSERT_EQ(without->pyramid().variants, 1u);
  const double tol = 5000.0 / 255;  // 1/255 of the window
  const Projection a = Project(with.get(), RenderMode::kMip);
  EXPECT_EQ(a.st.variant, BrickVariant::kMax);
  EXPECT_NEAR(a.max, 4000, tol);
  // The window maps the value to grey: the vessel's brightest pixel is 4000's grey within 1.
  uint32_t g = 0;
  for (uint32_t px : a.img.rgba) g = std::max(g, Gray(px));
  EXPECT_NEAR(double(g), 4000.0 / 5000 * 255, 1.0);
  // The same view of a version-1 store (mean only) averages the vessel away at level 2 (4 of
  // the 64 voxels of a level-2 voxel: 1000 + 3000 / 16), and so does extremes = false.
  const Projection b = Project(without.get(), RenderMode::kMip);
  EXPECT_EQ(b.st.variant, BrickVariant::kMean);
  EXPECT_LT(b.max, 1400);
  const Projection c = Project(with.get(), RenderMode::kMip, /*extremes=*/false);
  EXPECT_LT(c.max, 1400);
}

TEST(Extremes, MinIpKeepsAThinDarkLineAtLevelTwo) {
  TestVolume vol(3000, 200);  // a dark line in a bright background
  std::unique_ptr<StoreBrickSource> with = MakeStore(vol, true, "dark_x.gvx");
  std::unique_ptr<StoreBrickSource> without = MakeStore(vol, false, "dark_m.gvx");
  const double tol = 5000.0 / 255;
  const Projection a = Project(with.get(), RenderMode::kMinIp);
  EXPECT_EQ(a.st.variant, BrickVariant::kMin);
  EXPECT_NEAR(a.min, 200, tol);
  uint32_t g = 255;
  for (uint32_t px : a.img.rgba)
    if ((px >> 24) != 0) g = std::min(g, Gray(px));
  EXPECT_NEAR(double(g), 200.0 / 5000 * 255, 1.0);
  const Projection b = Project(without.get(), RenderMode::kMinIp);
  EXPECT_EQ(b.st.variant, BrickVariant::kMean);
  EXPECT_GT(b.min, 2600);  // 3000 - 2800 / 16, far above 200
}

// 64 x 64 x nz voxels of `background` with one slice z = plane of `value`.
class PlaneVolume : public SlabSource {
 public:
  PlaneVolume(uint32_t nz, uint32_t plane, uint16_t background, uint16_t value)
      : nz_(nz), plane_(plane), background_(background), value_(value) {
    info_.dtype = DType::kUInt16;
    info_.dims[0] = info_.dims[1] = 64;
    info_.dims[2] = nz;
  }
  const VolumeInfo& info() const override { return info_; }
  Status ReadSlices(uint32_t z0, uint32_t n, void* dst) override {
    uint16_t* out = static_cast<uint16_t*>(dst);
    for (uint32_t z = z0; z < z0 + n; ++z)
      std::fill(out + size_t(z - z0) * 64 * 64, out + size_t(z - z0 + 1) * 64 * 64,
                z == plane_ ? value_ : background_);
    return Status::Ok();
  }

 private:
  VolumeInfo info_;
  uint32_t nz_, plane_;
  uint16_t background_, value_;
};

// A volume whose depth along the view is not a multiple of a coarse voxel: its last level-2
// voxel along z is partial (z 60..61 of 62, or only z 60 of 61), and its centre lies on or
// beyond the volume's far face, where no sample of the ray reaches it. A thin structure there
// must still keep its extreme in the coarse MIP/MinIP, as everywhere else (the samples in such
// a voxel take its centre along that axis). Before, the last sample at z = 60 was half-way
// between two level-2 voxels: the bright plane came out at half its contrast.
TEST(Extremes, AThinPlaneInAPartialLastCoarseVoxelKeepsItsExtreme) {
  for (uint32_t nz : {61u, 62u, 63u}) {
    for (uint32_t plane : {nz - 1, 60u}) {
      PlaneVolume bright(nz, plane, 1000, 4000), dark(nz, plane, 3000, 200);
      const std::string tag = "nz " + std::to_string(nz) + " plane " + std::to_string(plane);
      std::unique_ptr<StoreBrickSource> b = MakeStore(bright, true, "plane_b.gvx");
      std::unique_ptr<StoreBrickSource> d = MakeStore(dark, true, "plane_d.gvx");
      const Projection mip = Project(b.get(), RenderMode::kMip);
      const Projection minip = Project(d.get(), RenderMode::kMinIp);
      EXPECT_NEAR(mip.min, 4000, 0.5) << tag;  // every pixel sees the plane
      EXPECT_NEAR(minip.max, 200, 0.5) << tag;
      // A slab MIP/MinIP 24 mm thick around z = 50 reaches the plane as well.
      for (SlabMode sm : {SlabMode::kMip, SlabMode::kMinIp}) {
        const bool max = sm == SlabMode::kMip;
        RendererOptions o;
        o.device = "cpu";
        std::unique_ptr<Renderer> r;
        ASSERT_TRUE(Renderer::Create(max ? b.get() : d.get(), o, &r).ok());
        ViewParams v = CoarseView(RenderMode::kSlice);
        v.slab_mode = sm;
        v.slab_mm = 24;
        v.camera.center[2] = 50;
        v.camera.eye[2] = 50 - 100;
        Image img;
        FrameStats st;
        ASSERT_TRUE(r->RenderConverged(v, &img, &st).ok());
        ASSERT_EQ(st.variant, max ? BrickVariant::kMax : BrickVariant::kMin) << tag;
        for (float x : img.value) ASSERT_NEAR(x, max ? 4000 : 200, 0.5) << tag << " slab";
      }
    }
  }
}

// On random data, the coarse MIP (MinIP) of the max (min) pyramid is exactly the 4 x 4 block max
// (min) of the full-resolution projection: every sample is a level-2 voxel or the mean of two
// neighbours along z, the pixel footprints are the level-2 blocks. A node wrongly skipped by
// the range test (e.g. one given the mean pyramid's range) would show as a lower maximum.
TEST(Extremes, CoarseProjectionsAreBlockExtremesOfTheFullProjection) {
  TestVolume vol(0, 0, /*random=*/true);
  std::unique_ptr<StoreBrickSource> src = MakeStore(vol, true, "noise_x.gvx");
  for (RenderMode mode : {RenderMode::kMip, RenderMode::kMinIp}) {
    const bool mip = mode == RenderMode::kMip;
    const Projection p = Project(src.get(), mode);
    const Projection mean = Project(src.get(), mode, /*extremes=*/false);
    int differ = 0;
    for (uint32_t j = 0; j < 16; ++j)
      for (uint32_t i = 0; i < 16; ++i) {
        const uint32_t x0 = 4 * (15 - i), y0 = 4 * (15 - j);  // right = -x, up = +y
        uint16_t want = mip ? 0 : 65535;
        for (uint32_t z = 0; z < 64; ++z)
          for (uint32_t y = y0; y < y0 + 4; ++y)
            for (uint32_t x = x0; x < x0 + 4; ++x)
              want = mip ? std::max(want, vol.At(x, y, z)) : std::min(want, vol.At(x, y, z));
        const float got = p.img.value[j * 16 + i];
        ASSERT_NEAR(got, want, 0.5) << (mip ? "MIP" : "MinIP") << " pixel " << i << "," << j;
        differ += std::fabs(mean.img.value[j * 16 + i] - want) > 100;
      }
    EXPECT_GT(differ, 200);  // the mean pyramid's projection is another image
  }
}

// One renderer through DVR -> MIP -> DVR -> MinIP -> slab MIP -> DVR (with a pool that cannot
// hold every variant's bricks at once, and down to the root level) renders each view as a
// fresh renderer does.
TEST_F(RendererTest, VariantChangesMidSessionRenderLikeAFreshRenderer) {
  ASSERT_EQ(src_->pyramid().variants, 3u);
  auto view = [&](RenderMode mode, uint32_t size, double quality) {
    ViewParams v = View("anterior", size);
    v.mode = mode;
    v.quality = quality;
    v.want_value = mode != RenderMode::kDvr;
    if (mode == RenderMode::kSlice) {
      v.slab_mm = 60;
      v.slab_mode = SlabMode::kMip;
    }
    return v;
  };
  const RenderMode seq[] = {RenderMode::kDvr,   RenderMode::kMip,   RenderMode::kDvr,
                            RenderMode::kMinIp, RenderMode::kSlice, RenderMode::kDvr,
                            RenderMode::kMip};
  const BrickVariant want[] = {BrickVariant::kMean, BrickVariant::kMax, BrickVariant::kMean,
                               BrickVariant::kMin,  BrickVariant::kMax, BrickVariant::kMean,
                               BrickVariant::kMax};
  const size_t n = sizeof seq / sizeof seq[0];
  for (double quality : {0.25, 1.0, 0.03}) {  // coarse, finer, the root level
    // Each view by a fresh renderer, and the most bricks one view needs.
    std::vector<Image> fresh(n);
    uint64_t most = 0;
    for (size_t k = 0; k < n; ++k) {
      RendererOptions o;
      o.device = "cpu";
      std::unique_ptr<Renderer> f;
      ASSERT_TRUE(Renderer::Create(src_.get(), o, &f).ok());
      const Converged c = RenderUntilConverged(f.get(), view(seq[k], 48, quality));
      ASSERT_TRUE(c.converged);
      fresh[k] = c.img;
      most = std::max(most, c.uploaded);
    }
    // Pools that hold everything, and one that holds a little more than one view's bricks (so
    // a variant's bricks push out another's).
    for (double slots : {double(3 * src_->pyramid().total_bricks), 1.3 * double(most) + 8}) {
      RendererOptions o;
      o.device = "cpu";
      o.cache_gb = CacheGbForSlots(slots);
      std::unique_ptr<Renderer> r;
      ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
      for (size_t k = 0; k < n; ++k) {
        const ViewParams v = view(seq[k], 48, quality);
        Image got;
        FrameStats st;
        ASSERT_TRUE(r->RenderConverged(v, &got, &st).ok());
        ASSERT_TRUE(st.converged) << "step " << k << " quality " << quality << " slots "
                                  << r->pool_config().slot_count;
        EXPECT_EQ(st.variant, want[k]);
        EXPECT_LT(Rms(got, fresh[k]), 0.1 / 255)
            << "step " << k << " quality " << quality << " slots " << r->pool_config().slot_count;
        for (size_t i = 0; i < got.value.size(); ++i)
          ASSERT_NEAR(got.value[i], fresh[k].value[i], 1.0) << "step " << k << " pixel " << i;
      }
    }
  }
  // And the variants really differ at a coarse level: the max pyramid's MIP is brighter than
  // the mean's.
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> rx, rm;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &rx).ok());
  o.extremes = false;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &rm).ok());
  const ViewParams v = view(RenderMode::kMip, 48, 0.25);
  Image a, b;
  FrameStats st;
  ASSERT_TRUE(rx->RenderConverged(v, &a, &st).ok());
  ASSERT_TRUE(rm->RenderConverged(v, &b, &st).ok());
  double sa = 0, sb = 0;
  for (size_t i = 0; i < a.value.size(); ++i) {
    EXPECT_GE(a.value[i] + 1.0f, b.value[i]);
    sa += a.value[i];
    sb += b.value[i];
  }
  EXPECT_GT(sa, sb * 1.01);
}

// Two views of different pyramids on one renderer (two sessions on one volume, as the render
// service runs them): frames alternate, and each batch of bricks is delivered only after the
// other view's frame (the fetch runs while that frame renders). Both converge to a fresh
// renderer's image; a root brick fetched for one view arrives while the other's pyramid is
// current, which must not stall either.
TEST_F(RendererTest, InterleavedViewsOfTwoPyramidsWithLateDeliveriesBothConverge) {
  for (RenderMode other : {RenderMode::kMip, RenderMode::kMinIp}) {
    ViewParams v[2] = {View("anterior", 48), View("anterior", 48)};
    v[0].quality = v[1].quality = 1;
    v[1].mode = other;
    RendererOptions o;
    o.device = "cpu";
    std::unique_ptr<Renderer> r;
    ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
    Image img[2];
    bool done[2] = {false, false};
    std::vector<uint32_t> nodes;
    std::vector<uint8_t> bricks;
    std::vector<bool> ok;
    bool busy = false;
    int frames = 0;
    for (; frames < 200 && !(done[0] && done[1]); ++frames) {
      const int s = frames % 2;
      FrameStats st;
      ASSERT_TRUE(r->RenderOnly(v[s], &img[s], &st).ok());
      if (st.misses == 0) done[s] = true;
      if (busy) {  // the batch asked after the other view's frame arrives now
        ASSERT_TRUE(r->Deliver(nodes, bricks.data(), ok, &st).ok());
        busy = false;
        continue;  // the fetch thread was busy: this frame's misses are not taken
      }
      const auto req = r->TakeRequests(r->pool_config().max_uploads, &st);
      if (req.empty()) continue;
      std::vector<BrickKey> keys;
      nodes.clear();
      for (const auto& q : req) {
        nodes.push_back(q.first);
        keys.push_back(q.second);
      }
      bricks.resize(keys.size() * r->brick_bytes());
      ASSERT_TRUE(src_->Fetch(keys, bricks.data(), &ok).ok());
      busy = true;
    }
    EXPECT_TRUE(done[0] && done[1]) << frames << " frames";
    for (int s = 0; s < 2; ++s) {
      std::unique_ptr<Renderer> f;
      ASSERT_TRUE(Renderer::Create(src_.get(), o, &f).ok());
      const Converged c = RenderUntilConverged(f.get(), v[s]);
      ASSERT_TRUE(c.converged);
      EXPECT_LT(Rms(img[s], c.img), 0.1 / 255) << s;
    }
  }
}

// Two views of one renderer, as two sessions of the render node take turns, each of one half of
// the volume, with a cache that holds either half's bricks but not both. When each frame
// protected only its own bricks, each view's frame evicted the other's and asked for its own
// again, for as long as both stayed: uploads never stopped (400 in the 20 rounds counted here).
// With the second view's frames sharing the first's usage stamp (ViewParams::same_stamp), what
// does not fit renders coarser and the uploads stop.
TEST_F(RendererTest, TwoViewsThatDoNotFitTogetherSettleWhenTheyShareAStamp) {
  ViewParams v[2] = {View("anterior", 64), View("anterior", 64)};
  v[0].clip_hi[0] = 0.5;
  v[1].clip_lo[0] = 0.5;
  // Each view's working set alone, from the uploads of a fresh renderer with room for all.
  uint64_t alone[2];
  for (int s = 0; s < 2; ++s) {
    RendererOptions big;
    big.cache_gb = 1;
    const Converged c = ConvergeOnCpu(src_.get(), big, v[s]);
    ASSERT_TRUE(c.converged);
    alone[s] = c.uploaded;
  }
  const uint64_t slots = std::max(alone[0], alone[1]) + 1;
  uint64_t late_uploads[2] = {0, 0};  // rounds 100-119, without and with the shared stamp
  for (int share = 0; share < 2; ++share) {
    RendererOptions o;
    o.device = "cpu";
    o.cache_gb = CacheGbForSlots(double(slots));
    std::unique_ptr<Renderer> r;
    ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
    Image img;
    for (int round = 0; round < 120; ++round)
      for (int s = 0; s < 2; ++s) {
        ViewParams view = v[s];
        view.same_stamp = share && s == 1;
        FrameStats st;
        ASSERT_TRUE(r->RenderOnly(view, &img, &st).ok());
        const auto req = r->TakeRequests(r->pool_config().max_uploads, &st);
        if (req.empty()) continue;
        std::vector<uint32_t> nodes;
        std::vector<BrickKey> keys;
        for (const auto& q : req) {
          nodes.push_back(q.first);
          keys.push_back(q.second);
        }
        std::vector<uint8_t> bricks(keys.size() * r->brick_bytes());
        std::vector<bool> ok;
        ASSERT_TRUE(src_->Fetch(keys, bricks.data(), &ok).ok());
        FrameStats ds;
        ASSERT_TRUE(r->Deliver(nodes, bricks.data(), ok, &ds).ok());
        if (round >= 100) late_uploads[share] += ds.uploaded;
      }
  }
  // The harness shows the churn without the shared stamp, and none with it.
  EXPECT_GT(late_uploads[0], 20u) << slots << " slots";
  EXPECT_EQ(late_uploads[1], 0u) << slots << " slots";
}

// A renderer warm from an MPR slab whose cache is nearly full of bricks the next view's transfer
// function hides: the rays used to stamp those bricks as used (Descend stamped every brick it
// passed, the invisible node's too), so the LRU could never free them and the DVR view stayed
// coarse for ever. Now a ray stops at the first invisible node and marks nothing below it.
TEST(RendererWarm, ConvergesAfterAModeChangeWithAFullCache) {
  PhantomOptions po;
  po.dims[0] = 100; po.dims[1] = 90; po.dims[2] = 110;
  PhantomSource ph(po);
  const std::string path = ::testing::TempDir() + "/gvx_warm_" + std::to_string(getpid()) + ".gvx";
  PrefilterOptions pf;
  pf.brick_size = 8;
  ASSERT_TRUE(Prefilter(ph, path, pf, nullptr).ok());
  std::unique_ptr<StoreBrickSource> src;
  ASSERT_TRUE(StoreBrickSource::Open(path, &src).ok());
  std::remove(path.c_str());
  const VolumeInfo& info = src->info();
  double c[3], rad;
  VolumeBounds(info, c, &rad);
  ViewParams slab;
  slab.width = slab.height = 64;
  slab.quality = 2;
  NamedView("inferior", info, &slab.camera);
  slab.mode = RenderMode::kSlice;
  slab.slab_mm = 0.6 * rad;
  slab.slab_mode = SlabMode::kAverage;
  GetPreset("ct-lung", info, &slab.tf);
  ViewParams dvr;
  dvr.width = dvr.height = 64;
  dvr.quality = 2;
  NamedView("superior", info, &dvr.camera);
  dvr.camera.ortho = true;
  dvr.camera.ortho_height = 2.1 * rad;
  GetPreset("ct-soft-tissue", info, &dvr.tf);
  RendererOptions o;
  o.device = "cpu";
  o.cache_gb = 0.0021;  // 1127 slots: the DVR view needs about 1100 of them
  std::unique_ptr<Renderer> warm, fresh;
  ASSERT_TRUE(Renderer::Create(src.get(), o, &warm).ok());
  ASSERT_TRUE(Renderer::Create(src.get(), o, &fresh).ok());
  Image a, b, ref;
  FrameStats st;
  ASSERT_TRUE(warm->RenderConverged(slab, &a, &st, 200).ok());
  ASSERT_TRUE(st.converged);
  ASSERT_TRUE(warm->RenderConverged(dvr, &b, &st, 200).ok());
  EXPECT_TRUE(st.converged) << "frames " << st.frames_rendered << ", misses " << st.misses;
  ASSERT_TRUE(fresh->RenderConverged(dvr, &ref, &st, 200).ok());
  ASSERT_TRUE(st.converged);
  EXPECT_EQ(Rms(b, ref), 0.0);
}

// A thin MPR far from the eye: its one sample per ray must survive the float spacing at that
// distance (t1 = t_plane + 1e-3 mm was no step at all beyond 32 m, and the plane came out black).
TEST_F(RendererTest, ThinMprFarFromTheEyeIsNotBlack) {
  std::unique_ptr<Renderer> r;
  DenseVolume vol;
  CpuRendererAndDense(&r, &vol);
  if (HasFatalFailure()) return;
  // Orthographic and perspective eyes this far (beyond 8 radii, 2100 mm here) are now moved up
  // to the volume (AnOrthographicEyeFarAwayDrawsTheSameImage, APerspectiveEyeFarAwayDrawsWhat
  // ItsRaysSee), so the rays here meet the plane 4 to 6 radii from their start; the step past
  // t_plane still matters where 8 radii are over 32 m.
  for (double dist : {3000.0, 40000.0, -40000.0}) {
    ViewParams v = View("anterior", 48);
    v.mode = RenderMode::kSlice;
    double c[3], rad;
    VolumeBounds(src_->info(), c, &rad);
    v.camera.ortho = dist > 0;
    v.camera.ortho_height = 2.2 * rad;
    dist = std::fabs(dist);
    v.camera.fov_deg = 2 * std::atan(1.1 * rad / dist) * 180 / M_PI;
    for (int i = 0; i < 3; ++i) v.camera.center[i] = c[i];
    v.camera.eye[0] = c[0];
    v.camera.eye[1] = c[1] - dist;
    v.camera.eye[2] = c[2];
    Image img, ref;
    FrameStats st;
    ASSERT_TRUE(r->RenderConverged(v, &img, &st).ok());
    ASSERT_TRUE(st.converged);
    RenderReference(*r, vol, v, &ref);
    size_t lit = 0;
    for (uint32_t px : img.rgba) lit += (px & 0xFF) > 0;
    const std::string what = std::string(v.camera.ortho ? "orthographic" : "perspective") +
                             " eye " + std::to_string(dist) + " mm away";
    EXPECT_GT(lit, img.rgba.size() / 10) << what;
    EXPECT_GT(20 * std::log10(1 / std::max(Rms(img, ref), 1e-9)), 40.0) << what;
  }
}

// An orthographic camera draws the same picture from any distance on its line of sight: the
// eye may sit a kilometre or more away (as a client that puts ortho cameras "at infinity" does)
// and still give the image of an eye just outside the volume, with depths larger by the
// difference and the near and far planes where they were asked for. The ray origins used to
// carry the eye's float rounding (0.06 mm at 1e6 mm, 1 mm at 1e7), and those images were wrong.
TEST_F(RendererTest, AnOrthographicEyeFarAwayDrawsTheSameImage) {
  std::unique_ptr<Renderer> r;
  DenseVolume vol;
  CpuRendererAndDense(&r, &vol);
  if (HasFatalFailure()) return;
  double c[3], rad;
  VolumeBounds(src_->info(), c, &rad);
  // An oblique line of sight, so that no coordinate of the eye is the centre's.
  const double dir[3] = {0.48, -0.8, 0.36};  // unit length
  struct Case { RenderMode mode; bool near_far; };
  for (Case k : {Case{RenderMode::kDvr, false}, Case{RenderMode::kMip, false},
                 Case{RenderMode::kSlice, false}, Case{RenderMode::kDvr, true}}) {
    Image base;
    for (double dist : {1000.0, 1e6, 1e7, 1e9}) {
      ViewParams v = View("anterior", 48);
      v.mode = k.mode;
      v.want_depth = true;
      v.camera.ortho = true;
      v.camera.ortho_height = 2.2 * rad;
      for (int i = 0; i < 3; ++i) {
        v.camera.center[i] = c[i];
        v.camera.eye[i] = c[i] - dist * dir[i];
      }
      v.camera.up[0] = 0; v.camera.up[1] = 0; v.camera.up[2] = 1;
      if (k.near_far) {  // keep the middle third of the volume's depth
        v.camera.near_mm = dist - rad / 3;
        v.camera.far_mm = dist + rad / 3;
      }
      Image img, ref;
      FrameStats st;
      ASSERT_TRUE(r->RenderConverged(v, &img, &st).ok());
      ASSERT_TRUE(st.converged);
      const std::string what = std::string("mode ") + std::to_string(int(k.mode)) +
                               (k.near_far ? " near/far" : "") + ", eye " + std::to_string(dist) + " mm away";
      size_t lit = 0;
      for (uint32_t px : img.rgba) lit += (px >> 24) > 0;
      EXPECT_GT(lit, img.rgba.size() / 10) << what;
      RenderReference(*r, vol, v, &ref);
      EXPECT_GT(20 * std::log10(1 / std::max(Rms(img, ref), 1e-9)), 40.0) << what;
      if (dist == 1000.0) {
        base = img;
        continue;
      }
      EXPECT_LT(Rms(img, base), 1.0 / 255) << what;
      // Depths: larger by the difference of the distances, to the float resolution at dist.
      size_t both = 0;
      for (size_t i = 0; i < img.depth.size(); ++i) {
        const bool a = std::isfinite(img.depth[i]), b = std::isfinite(base.depth[i]);
        if (!a || !b) continue;
        ++both;
        const double want = base.depth[i] + (dist - 1000.0);
        EXPECT_NEAR(img.depth[i], want, 2.0 + want * 2e-7) << what << ", pixel " << i;
        if (HasFailure()) return;
      }
      EXPECT_GT(both, lit / 2) << what;
    }
  }
}

// A perspective camera far away with a field of view that the volume fills (a telephoto eye
// 1e6 to 1e9 mm off, a stand-in some clients use for an orthographic view): its
// float ray origins used to carry the eye's rounding (|eye| * 6e-8: 0.6 mm at 1e7 mm, 60 mm at
// 1e9 mm) into every sample, and the image was wrong. The rays now start on a plane near the
// volume (BuildParams, GenerateRay). The eye sits on an oblique line of sight at 400 mm (a
// near camera, left where it is) and at 1e6, 1e7 and 1e9 mm, its field of view framing the same
// 2.2 radii at the volume's centre; DVR, MIP, a thin MPR, a slab, near and far planes and an iso
// surface are checked three ways:
//   - against the reference renderer, whose rays come from the camera's own eye in double, at
//     the 40 dB the differential check asks of every near view (iso: 30 dB, gvx-render-check's
//     bar for first hits, where a sample either side of the threshold flips a pixel);
//   - against an orthographic camera near the volume, the limit of perspective as the eye
//     recedes: at 1e6 mm a point a radius (262 mm) off the centre plane is drawn at most
//     1.1 radii * 262 / (1e6 - 262) = 0.08 mm from where the orthographic camera draws it (1.2%
//     of a voxel), so the images must agree as the orthographic test's do, RMS < 1/255;
//   - depths against the reference's, to 0.05 mm (the software filter's part of an iso hit, as
//     in IsoShadingNextToABrickFace...) plus one float step of the distance (2^-23 of it: each
//     renderer rounds its depth to float once), in 95% of the pixels (a DVR or MIP depth is a
//     sample's, and a near tie can pick the next one).
// At quality 0.7 the footprint asks for level 1 at the volume: the far views must then match the
// orthographic limit at that quality, which differs from level 0 by far more than 1/255 (a
// footprint from the rays' start on the plane, not from the eye, would draw level 0). A fresh
// renderer converges on each far view in as many frames, with as many tiles, as on the limit:
// bounds measured from the moved eye took 5 frames instead of 3 and, at quality 0.7, 6 tiles
// instead of 1 (refinement to levels no ray asks for).
TEST_F(RendererTest, APerspectiveEyeFarAwayDrawsWhatItsRaysSee) {
  DenseVolume vol;
  ASSERT_TRUE(LoadDense(src_.get(), &vol).ok());
  double c[3], rad;
  VolumeBounds(src_->info(), c, &rad);
  const double dir[3] = {0.48, -0.8, 0.36};  // unit length
  RendererOptions o;
  o.device = "cpu";
  struct Case { RenderMode mode; bool near_far; double quality, slab_mm; };
  Image fine_limit;  // the first case's orthographic limit (DVR, level 0)
  for (Case k : {Case{RenderMode::kDvr, false, 8, 0}, Case{RenderMode::kMip, false, 8, 0},
                 Case{RenderMode::kSlice, false, 8, 0}, Case{RenderMode::kSlice, false, 8, 60},
                 Case{RenderMode::kDvr, true, 8, 0}, Case{RenderMode::kIso, false, 8, 0},
                 Case{RenderMode::kDvr, false, 0.7, 0}}) {
    const bool coarse = k.quality < 1;
    ViewParams base = View("anterior", 48);
    base.mode = k.mode;
    base.quality = k.quality;
    base.slab_mm = k.slab_mm;
    base.want_depth = true;
    base.camera.up[0] = 0; base.camera.up[1] = 0; base.camera.up[2] = 1;
    // The orthographic limit, its eye near enough to stay where it is.
    ViewParams ortho = base;
    ortho.camera.ortho = true;
    ortho.camera.ortho_height = 2.2 * rad;
    for (int i = 0; i < 3; ++i) {
      ortho.camera.center[i] = c[i];
      ortho.camera.eye[i] = c[i] - 4 * rad * dir[i];
    }
    if (k.near_far) {  // keep the middle third of the volume's depth
      ortho.camera.near_mm = 4 * rad - rad / 3;
      ortho.camera.far_mm = 4 * rad + rad / 3;
    }
    std::unique_ptr<Renderer> lr;
    ASSERT_TRUE(Renderer::Create(src_.get(), o, &lr).ok());
    Image limit;
    FrameStats st;
    ASSERT_TRUE(lr->RenderConverged(ortho, &limit, &st).ok());
    ASSERT_TRUE(st.converged);
    const uint32_t limit_frames = st.frames_rendered;
    if (fine_limit.rgba.empty()) fine_limit = limit;
    if (coarse) {
      EXPECT_GT(Rms(limit, fine_limit), 4.0 / 255);  // the levels do differ
    }
    for (double dist : {400.0, 1e6, 1e7, 1e9}) {
      ViewParams v = base;
      v.camera.fov_deg = 2 * std::atan(1.1 * rad / dist) * 180 / M_PI;
      for (int i = 0; i < 3; ++i) {
        v.camera.center[i] = c[i];
        v.camera.eye[i] = c[i] - dist * dir[i];
      }
      if (k.near_far) {
        v.camera.near_mm = dist - rad / 3;
        v.camera.far_mm = dist + rad / 3;
      }
      std::unique_ptr<Renderer> r;
      ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
      Image img;
      ASSERT_TRUE(r->RenderConverged(v, &img, &st).ok());
      ASSERT_TRUE(st.converged);
      const std::string what = std::string("mode ") + std::to_string(int(k.mode)) +
                               (k.slab_mm > 0 ? " slab" : "") + (k.near_far ? " near/far" : "") +
                               (coarse ? " coarse" : "") +
                               ", eye " + std::to_string(dist) + " mm away";
      size_t lit = 0;
      for (uint32_t px : img.rgba) lit += (px >> 24) > 0;
      EXPECT_GT(lit, img.rgba.size() / 20) << what;
      if (dist != 400.0) {
        EXPECT_LT(Rms(img, limit), 1.0 / 255) << what;
        // The host's refinement bounds (frustum, distance from the eye) count from the
        // camera's own eye too: the far view converges as the limit does, with no tile more.
        EXPECT_EQ(st.frames_rendered, limit_frames) << what;
        EXPECT_EQ(r->tiles_live(), lr->tiles_live()) << what;
      }
      if (coarse) continue;  // the reference is level 0
      Image ref;
      RenderReference(*r, vol, v, &ref);
      const double psnr = 20 * std::log10(1 / std::max(Rms(img, ref), 1e-9));
      EXPECT_GT(psnr, k.mode == RenderMode::kIso ? 30.0 : 40.0) << what;
      size_t both = 0, close = 0;
      for (size_t i = 0; i < img.depth.size(); ++i) {
        if (!std::isfinite(img.depth[i]) || !std::isfinite(ref.depth[i])) continue;
        ++both;
        close += std::fabs(double(img.depth[i]) - ref.depth[i]) <= 0.05 + ref.depth[i] * 0x1p-23;
      }
      EXPECT_GT(both, lit / 2) << what;
      EXPECT_GE(close, both * 95 / 100) << what << ": " << both - close << " of " << both;
      std::printf("  %s: %.2f dB against the reference, RMS %.5f against the orthographic "
                  "limit, %zu of %zu depths within 0.05 mm + 2^-23\n",
                  what.c_str(), psnr, Rms(img, limit), close, both);
    }
  }
}

// A frame left in the back end's host buffer (image_in_backend) is the frame that would have
// been copied into the image, bit for bit, at every frame of a convergence and after a change of
// size; the image's own pixels stay empty then, and host_image() is null for a frame without it.
TEST_F(RendererTest, AFrameLeftInTheBackEndsBufferIsTheSameFrame) {
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> a, b;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &a).ok());
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &b).ok());
  for (uint32_t size : {40u, 64u, 24u}) {
    ViewParams v = View(size == 64 ? "left" : "anterior", size);
    v.height = size + 3;
    v.want_depth = true;
    ViewParams w = v;
    w.image_in_backend = true;
    FrameStats sa, sb;
    for (int f = 0; f < 50 && !(sa.converged && sb.converged); ++f) {
      Image ia, ib;
      ASSERT_TRUE(a->RenderFrame(v, &ia, &sa).ok());
      ASSERT_TRUE(b->RenderFrame(w, &ib, &sb).ok());
      ASSERT_EQ(a->host_image(), nullptr);
      ASSERT_NE(b->host_image(), nullptr);
      EXPECT_TRUE(ib.rgba.empty());
      EXPECT_EQ(ib.width, v.width);
      EXPECT_EQ(ib.height, v.height);
      ASSERT_EQ(ia.rgba.size(), size_t(v.width) * v.height);
      EXPECT_TRUE(std::equal(ia.rgba.begin(), ia.rgba.end(), b->host_image())) << "size " << size << ", frame " << f;
      EXPECT_EQ(ia.depth, ib.depth);  // depth and value still come in the image
      EXPECT_EQ(sa.converged, sb.converged);
    }
    EXPECT_TRUE(sa.converged && sb.converged);
  }
  Image img;
  FrameStats st;
  ASSERT_TRUE(b->RenderFrame(View("anterior", 16), &img, &st).ok());
  EXPECT_EQ(b->host_image(), nullptr);
  EXPECT_EQ(img.rgba.size(), 16u * 16u);
}

// The same scan stored with a negative rescale slope (stored = C - HU) renders as with a
// positive one: MIP and MinIP still mean the largest and smallest modality value (they swap in
// stored units), and the window's grey ramp follows the slope (it used to collapse to black and
// white). Iso surfaces are refused there, with the reason.
TEST(RendererRescale, ANegativeSlopeRendersAsAPositiveOne) {
  TestVolume pos(1000, 3000, true);
  struct Flipped : SlabSource {
    explicit Flipped(TestVolume* v) : v_(v) {
      info_ = v->info();
      info_.rescale_slope = -1;
      info_.rescale_intercept = 4000;  // HU = 4000 - stored: the same HU as `pos` with 4000 - v
    }
    const VolumeInfo& info() const override { return info_; }
    Status ReadSlices(uint32_t z0, uint32_t n, void* dst) override {
      GVX_RETURN_IF_ERROR(v_->ReadSlices(z0, n, dst));
      uint16_t* p = static_cast<uint16_t*>(dst);
      for (size_t i = 0; i < size_t(n) * 64 * 64; ++i) p[i] = uint16_t(4000 - p[i]);
      return Status::Ok();
    }
    TestVolume* v_;
    VolumeInfo info_;
  } neg(&pos);
  std::unique_ptr<StoreBrickSource> a = MakeStore(pos, true, "pos.gvx");
  std::unique_ptr<StoreBrickSource> b = MakeStore(neg, true, "neg.gvx");
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> ra, rb;
  ASSERT_TRUE(Renderer::Create(a.get(), o, &ra).ok());
  ASSERT_TRUE(Renderer::Create(b.get(), o, &rb).ok());
  for (RenderMode mode : {RenderMode::kMip, RenderMode::kMinIp, RenderMode::kSlice}) {
    for (bool windowed : {false, true}) {
      ViewParams v;
      NamedView("anterior", a->info(), &v.camera);
      v.width = v.height = 48;
      v.quality = 4;
      v.mode = mode;
      v.slab_mm = mode == RenderMode::kSlice ? 12 : 0;
      v.has_window = windowed;
      v.window_center = 2000;
      v.window_width = 1500;
      Image ia, ib;
      FrameStats sa, sb;
      ASSERT_TRUE(ra->RenderConverged(v, &ia, &sa).ok());
      ASSERT_TRUE(rb->RenderConverged(v, &ib, &sb).ok());
      ASSERT_TRUE(sa.converged && sb.converged);
      std::vector<bool> greys(256, false);
      for (uint32_t px : ib.rgba) greys[px & 0xFF] = true;
      EXPECT_GT(std::count(greys.begin(), greys.end(), true), 20) << int(mode) << " windowed " << windowed;
      EXPECT_LT(Rms(ia, ib), 1.5 / 255) << int(mode) << " windowed " << windowed;
    }
  }
  ViewParams iso;
  NamedView("anterior", b->info(), &iso.camera);
  iso.width = iso.height = 16;
  iso.mode = RenderMode::kIso;
  iso.iso_value = 2000;
  Image img;
  FrameStats st;
  const Status s = rb->RenderFrame(iso, &img, &st);
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.message().find("negative rescale slope"), std::string::npos) << s.message();
}

// A constant volume without a window: MIP, MinIP and the MPR show its one value as the centre
// grey, on the marcher and on the reference alike (the window was narrower than float resolution
// there, and 0 / 0 gave NaN greys).
TEST(RendererWindow, AConstantVolumeShowsTheCentreGrey) {
  TestVolume flat(500, 500);
  std::unique_ptr<StoreBrickSource> src = MakeStore(flat, true, "flat.gvx");
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> r;
  ASSERT_TRUE(Renderer::Create(src.get(), o, &r).ok());
  DenseVolume vol;
  ASSERT_TRUE(LoadDense(src.get(), &vol).ok());
  for (RenderMode mode : {RenderMode::kMip, RenderMode::kMinIp, RenderMode::kSlice}) {
    ViewParams v;
    NamedView("anterior", src->info(), &v.camera);
    v.width = v.height = 24;
    v.mode = mode;
    Image img, ref;
    FrameStats st;
    ASSERT_TRUE(r->RenderConverged(v, &img, &st).ok());
    RenderReference(*r, vol, v, &ref);
    size_t hit = 0;
    for (size_t i = 0; i < img.rgba.size(); ++i) {
      if ((img.rgba[i] >> 24) == 0) continue;
      ++hit;
      EXPECT_NEAR(int(img.rgba[i] & 0xFF), 128, 1) << "mode " << int(mode) << " pixel " << i;
      EXPECT_NEAR(int(img.rgba[i] & 0xFF), int(ref.rgba[i] & 0xFF), 1) << "mode " << int(mode);
    }
    EXPECT_GT(hit, img.rgba.size() / 5) << "mode " << int(mode);  // the volume covers a quarter
  }
}

// The render service abandons a full-size CPU frame when its session sends a newer view. Such
// a frame leaves the rest of its image unrendered, never counts as converged, and leaves the
// renderer in a state from which the next frames converge on the same image as a renderer
// that never abandoned one.
TEST_F(RendererTest, AnAbandonedFrameIsNeverConvergedAndTheNextFramesConverge) {
  RendererOptions o;
  o.device = "cpu";
  ViewParams v = View("anterior");
  const Image ref = FreshConverged(v);
  FrameStats st;
  std::unique_ptr<Renderer> r;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
  std::atomic<bool> abandon{false};
  r->SetAbandonFlag(&abandon);
  Image img;
  // Half-way through convergence: the frames so far have loaded part of the tree.
  for (int i = 0; i < 2; ++i) ASSERT_TRUE(r->RenderFrame(v, &img, &st).ok());
  abandon = true;
  Image left;
  ASSERT_TRUE(r->RenderFrame(v, &left, &st).ok());
  EXPECT_TRUE(st.abandoned);
  EXPECT_FALSE(st.converged);
  size_t drawn = 0;
  for (uint32_t px : left.rgba) drawn += px != 0;
  EXPECT_EQ(drawn, 0u) << "the flag was set before the frame: no tile is rendered";
  abandon = false;
  int frames = 0;
  do {
    ASSERT_TRUE(r->RenderFrame(v, &img, &st).ok());
    EXPECT_FALSE(st.abandoned);
  } while (!st.converged && ++frames < 200);
  ASSERT_TRUE(st.converged);
  EXPECT_EQ(img.rgba, ref.rgba);
  // Converged, then abandoned: the frame asks for nothing, and still is not converged.
  abandon = true;
  ASSERT_TRUE(r->RenderFrame(v, &img, &st).ok());
  EXPECT_TRUE(st.abandoned);
  EXPECT_FALSE(st.converged);
  abandon = false;
  ASSERT_TRUE(r->RenderFrame(v, &img, &st).ok());
  EXPECT_TRUE(st.converged);
  EXPECT_EQ(img.rgba, ref.rgba);
}


// The grey presets ramp over the store's window (or value range) in modality units. With a
// negative rescale slope the stored window's low end is the modality high end: the ramp must
// be the same as that of a positive-slope store with the same modality window (it collapsed
// to [lo, lo + 1], a step at the window's top, instead).
TEST(Presets, GreyRampsFollowTheModalityWindowUnderANegativeSlope) {
  VolumeInfo pos, neg;
  pos.rescale_slope = 1;
  pos.rescale_intercept = -1000;  // stored 800..1200 -> HU -200..200
  pos.has_window = true;
  pos.window_center = 1000;
  pos.window_width = 400;
  pos.value_min = 0;
  pos.value_max = 3000;
  neg = pos;
  neg.rescale_slope = -1;
  neg.rescale_intercept = 1000;  // stored 800..1200 -> HU 200..-200
  for (bool windowed : {true, false}) {
    pos.has_window = neg.has_window = windowed;
    if (!windowed) neg.rescale_intercept = 2000;  // stored 0..3000 -> HU 2000..-1000, as pos
    for (const char* name : {"grayscale", "mr-default"}) {
      TransferFunction a, b;
      ASSERT_TRUE(GetPreset(name, pos, &a));
      ASSERT_TRUE(GetPreset(name, neg, &b));
      ASSERT_EQ(a.points.size(), b.points.size());
      for (size_t i = 0; i < a.points.size(); ++i)
        EXPECT_DOUBLE_EQ(a.points[i].value, b.points[i].value) << name << " windowed " << windowed << " " << i;
    }
  }
}


// The renderer re-tabulates the transfer function only when it changes, and told changes apart
// by a key of its points printed with 6 decimals: on a volume whose modality values are small
// (a rescale slope of 1e-9: 0..4e-6, as an ADC map in m^2/s), two custom ramps 0.4e-6 apart
// printed alike, and the second view was drawn with the first one's table.
TEST(RendererTransferFunction, APointMovedBelowSixDecimalsIsANewTable) {
  VolumeInfo info;
  info.dtype = DType::kUInt16;
  info.dims[0] = info.dims[1] = info.dims[2] = 32;
  info.rescale_slope = 1e-9;
  std::vector<uint16_t> v(info.VoxelCount());
  for (uint32_t z = 0; z < 32; ++z)
    for (uint32_t y = 0; y < 32; ++y)
      for (uint32_t x = 0; x < 32; ++x) v[(size_t(z) * 32 + y) * 32 + x] = uint16_t(x * 125);
  ArraySlabs slabs(info, std::move(v));
  PrefilterOptions pf;
  pf.brick_size = 16;
  std::unique_ptr<StoreBrickSource> src = MakeStore(slabs, pf, "tiny_units.gvx");
  ASSERT_TRUE(src);
  ViewParams a;
  ASSERT_TRUE(NamedView("anterior", src->info(), &a.camera));
  a.width = a.height = 32;
  a.shading = false;
  a.tf.name = "custom";
  a.tf.points = {{1.0e-6, 1, 1, 1, 0}, {2.0e-6, 1, 1, 1, 1}};
  ViewParams b = a;
  b.tf.points = {{1.4e-6, 1, 1, 1, 0}, {2.4e-6, 1, 1, 1, 1}};
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> r, fresh;
  ASSERT_TRUE(Renderer::Create(src.get(), o, &r).ok());
  ASSERT_TRUE(Renderer::Create(src.get(), o, &fresh).ok());
  Image ia, ib, want;
  FrameStats st;
  ASSERT_TRUE(r->RenderConverged(a, &ia, &st).ok());
  ASSERT_TRUE(st.converged);
  ASSERT_TRUE(r->RenderConverged(b, &ib, &st).ok());
  ASSERT_TRUE(st.converged);
  ASSERT_TRUE(fresh->RenderConverged(b, &want, &st).ok());
  ASSERT_TRUE(st.converged);
  ASSERT_NE(ia.rgba, want.rgba);  // the two ramps do look different
  EXPECT_EQ(ib.rgba, want.rgba);
}

}  // namespace
}  // namespace gvx
