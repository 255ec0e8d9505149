// Renderer behaviour on the CPU back end: convergence, the miss list, small caches that still
// converge when the working set fits, graceful degradation when it does not or the source
// fails, and agreement with the reference renderer.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>

#include "brickstore/core/phantom.h"
#include "brickstore/core/prefilter.h"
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

TEST_F(RendererTest, EachBrickFetchedOnceWhenTheCacheHoldsEverything) {
  FaultInjectingSource counting(src_.get());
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
  uint64_t before = counting.fetched;
  st = FrameStats{};
  for (int i = 0; i < 200 && !st.converged; ++i) ASSERT_TRUE(r->RenderFrame(v2, &img, &st).ok());
  ASSERT_TRUE(st.converged);
  uint64_t total_bricks = src_->pyramid().total_bricks;
  EXPECT_LE(counting.fetched, total_bricks);  // nothing fetched twice
  EXPECT_GE(counting.fetched, before);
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
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> r;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
  DenseVolume vol;
  ASSERT_TRUE(LoadDense(src_.get(), &vol).ok());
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
    size_t hits = 0;
    for (size_t i = 0; i < img.value.size(); ++i) {
      if (!std::isfinite(img.depth[i]) || !std::isfinite(ref.depth[i])) continue;
      ++hits;
      EXPECT_NEAR(img.value[i], ref.value[i], 0.01 * span + 1.0) << "pixel " << i;
      if (::testing::Test::HasFailure()) return;
    }
    EXPECT_GT(hits, img.value.size() / 4);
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
  for (int i = 0; i < 3; ++i) ASSERT_TRUE(r->RenderFrame(v, &img, &st).ok());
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

}  // namespace
}  // namespace gvx
