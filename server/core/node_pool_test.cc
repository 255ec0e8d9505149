// Node-tile eviction (renderer.cc: AllocTile, Reclaim, FreeTile) on the CPU back end: a node
// pool sized far below the full trees still converges view after view to the image of a
// renderer whose pool holds every node (bit for bit), never holds more tiles than its capacity,
// frees and reuses tiles (shared level-0 tiles included, across variant changes), and with a
// pool too small for one view keeps rendering complete, coarser images without an error.
#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>

#include "brickstore/core/phantom.h"
#include "brickstore/core/prefilter.h"
#include "server/core/renderer.h"
#include "server/core/test_views.h"

namespace gvx {
namespace {

class NodePoolTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    // 64^3 in bricks of 8: levels of 512, 64, 8 and 1 bricks, so that the tiles below the
    // root's (the evictable ones) are many.
    PhantomOptions po;
    po.dims[0] = po.dims[1] = po.dims[2] = 64;
    po.fov_mm = 300;
    PhantomSource ph(po);
    path_ = new std::string(::testing::TempDir() + "/gvx_np_" + std::to_string(getpid()) + ".gvx");
    PrefilterOptions pf;
    pf.brick_size = 8;
    ASSERT_TRUE(Prefilter(ph, *path_, pf, nullptr).ok());
  }
  static void TearDownTestSuite() {
    std::remove(path_->c_str());
    delete path_;
  }
  void SetUp() override { ASSERT_TRUE(StoreBrickSource::Open(*path_, &src_).ok()); }

  // A close view of one corner of the volume (test_views.h), 48 x 48 pixels.
  ViewParams Corner(double side, RenderMode mode = RenderMode::kDvr) {
    return CornerView(src_->info(), side, mode, 48);
  }

  double CacheGbForSlots(double slots) { return slots * src_->brick_bytes() / double(1ull << 30); }

  struct Run {
    bool converged = false;
    Image img;
    uint32_t tiles = 0;      // tiles in use at the end
    uint32_t max_tiles = 0;  // the most at any frame
    uint64_t uploaded = 0;
    int frames = 0;
  };
  static Run Converge(Renderer* r, const ViewParams& v, int max_frames = 300) {
    Run out;
    FrameStats st;
    for (; out.frames < max_frames && !st.converged; ++out.frames) {
      EXPECT_TRUE(r->RenderFrame(v, &out.img, &st).ok());
      out.max_tiles = std::max(out.max_tiles, st.tiles_live);
      EXPECT_LE(st.tiles_live, r->tile_capacity());
      out.uploaded += st.uploaded;
    }
    out.converged = st.converged;
    out.tiles = st.tiles_live;
    return out;
  }
  // A CPU renderer over the store with a brick cache of cache_gb and a node pool of the root
  // plus `tiles` tiles (0: the automatic size).
  std::unique_ptr<Renderer> Make(double cache_gb, uint32_t tiles) {
    RendererOptions o;
    o.device = "cpu";
    o.cache_gb = cache_gb;
    o.node_capacity = tiles ? 1 + 8 * tiles : 0;
    std::unique_ptr<Renderer> r;
    EXPECT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
    return r;
  }
  // A fresh renderer with the automatic node pool (here: every node) renders v alone.
  Run Fresh(const ViewParams& v, double cache_gb) { return Converge(Make(cache_gb, 0).get(), v); }

  static std::string* path_;
  std::unique_ptr<StoreBrickSource> src_;
};
std::string* NodePoolTest::path_ = nullptr;

size_t Lit(const Image& img) {
  size_t lit = 0;
  for (uint32_t px : img.rgba) lit += (px >> 24) > 0;
  return lit;
}

TEST_F(NodePoolTest, AutomaticPoolHoldsTheFullTreesOfASmallVolume) {
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> r;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
  // 64^3 / 8^3: levels of 512, 64, 8, 1 bricks; level-0 tiles once, the others per variant.
  const PyramidGeometry& pyr = src_->pyramid();
  ASSERT_EQ(pyr.num_levels, 4u);
  ASSERT_EQ(pyr.variants, 3u);
  EXPECT_EQ(r->pool_config().node_capacity, 1u + 8 * (64 + 3 * 8 + 3 * 1));
  // Forced: rounded down to whole tiles, at least one,
  // never above the full trees.
  o.node_capacity = 100;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
  EXPECT_EQ(r->tile_capacity(), 12u);
  o.node_capacity = 2;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
  EXPECT_EQ(r->tile_capacity(), 1u);
  o.node_capacity = 1u << 30;
  ASSERT_TRUE(Renderer::Create(src_.get(), o, &r).ok());
  EXPECT_EQ(r->pool_config().node_capacity, 1u + 8 * (64 + 3 * 8 + 3 * 1));
}

TEST_F(NodePoolTest, SmallNodePoolConvergesViewAfterViewLikeTheFullPool) {
  const ViewParams a = Corner(-1), b = Corner(+1);
  const Run fa0 = Fresh(a, 1.0), fb0 = Fresh(b, 1.0);
  ASSERT_TRUE(fa0.converged && fb0.converged);
  // A node pool of a few tiles more than one view's tree, and a brick pool of a little more
  // than one view's bricks (the LRU takes the other view's bricks back as it goes, and their
  // tiles can go) or one that holds every brick (the renderer has to empty the oldest slots
  // itself, FlushLru, before their tiles can go).
  for (double gb : {CacheGbForSlots(1.3 * double(std::max(fa0.uploaded, fb0.uploaded)) + 8),
                    CacheGbForSlots(3.0 * src_->pyramid().total_bricks)}) {
    SCOPED_TRACE(gb);
    const Run fa = Fresh(a, gb), fb = Fresh(b, gb);
    ASSERT_TRUE(fa.converged && fb.converged);
    const uint32_t need = std::max(fa.tiles, fb.tiles);
    std::unique_ptr<Renderer> r = Make(gb, need + 3);
    ASSERT_TRUE(r);
    ASSERT_LT(r->tile_capacity(), 64u + 3 * 8 + 3 * 1);
    // The two views together need more tiles than the pool has.
    {
      std::unique_ptr<Renderer> rf = Make(1.0, 0);
      ASSERT_TRUE(rf);
      ASSERT_TRUE(Converge(rf.get(), a).converged);
      ASSERT_TRUE(Converge(rf.get(), b).converged);
      ASSERT_GT(rf->tiles_live(), r->tile_capacity());
    }
    const ViewParams seq[] = {a, b, a, b};
    const Run* want[] = {&fa, &fb, &fa, &fb};
    for (int k = 0; k < 4; ++k) {
      const Run got = Converge(r.get(), seq[k]);
      ASSERT_TRUE(got.converged) << "step " << k << " after " << got.frames << " frames";
      EXPECT_LE(got.max_tiles, r->tile_capacity());
      EXPECT_TRUE(got.img.rgba == want[k]->img.rgba) << "step " << k;
    }
    EXPECT_GT(r->tiles_freed(), 0u);
    EXPECT_LE(r->tiles_live(), r->tile_capacity());
  }
}

TEST_F(NodePoolTest, NodePoolTooSmallForTheViewRendersCoarserWithoutErrors) {
  const ViewParams a = Corner(-1), b = Corner(+1);
  const Run fa = Fresh(a, 1.0);
  ASSERT_TRUE(fa.converged);
  ASSERT_GE(fa.tiles, 6u);
  for (double gb : {1.0, CacheGbForSlots(24)}) {  // bricks that all fit, and far too few
    std::unique_ptr<Renderer> r = Make(gb, fa.tiles / 2);
    ASSERT_TRUE(r);
    Image img;
    FrameStats st;
    uint32_t deferred = 0;
    for (const ViewParams* v : {&a, &b, &a}) {
      for (int i = 0; i < 40; ++i) {
        ASSERT_TRUE(r->RenderFrame(*v, &img, &st).ok()) << "frame " << i;
        ASSERT_LE(st.tiles_live, r->tile_capacity());
        deferred += st.deferred;
      }
      EXPECT_FALSE(st.converged);
      EXPECT_GT(st.misses, 0u);  // still asking: finer data would be used when it fits
    }
    EXPECT_GT(deferred, 0u);
    // A complete image of the body at coarser levels, not the converged one.
    ASSERT_EQ(img.rgba.size(), fa.img.rgba.size());
    EXPECT_GT(Lit(img), img.rgba.size() / 10);
    EXPECT_FALSE(img.rgba == fa.img.rgba);
    // The view's own bricks are served meanwhile: more than the root went up.
    EXPECT_GT(r->tiles_live(), 0u);
  }
}

TEST_F(NodePoolTest, VariantChangesWithASmallNodePoolRenderLikeFreshRenderers) {
  const RenderMode seq[] = {RenderMode::kDvr, RenderMode::kMip, RenderMode::kDvr,
                            RenderMode::kMinIp, RenderMode::kDvr};
  const double sides[] = {-1, -1, +1, +1, -1};
  const size_t n = sizeof seq / sizeof seq[0];
  std::vector<Run> fresh0(n);
  uint64_t most = 0;
  for (size_t k = 0; k < n; ++k) {
    fresh0[k] = Fresh(Corner(sides[k], seq[k]), 1.0);
    ASSERT_TRUE(fresh0[k].converged);
    most = std::max(most, fresh0[k].uploaded);
  }
  for (double gb : {CacheGbForSlots(1.3 * double(most) + 8),
                    CacheGbForSlots(3.0 * src_->pyramid().total_bricks)}) {
    SCOPED_TRACE(gb);
    std::vector<Run> fresh(n);
    uint32_t need = 0;
    for (size_t k = 0; k < n; ++k) {
      fresh[k] = Fresh(Corner(sides[k], seq[k]), gb);
      ASSERT_TRUE(fresh[k].converged);
      need = std::max(need, fresh[k].tiles);
    }
    std::unique_ptr<Renderer> r = Make(gb, need + 4);
    ASSERT_TRUE(r);
    for (size_t k = 0; k < n; ++k) {
      const Run got = Converge(r.get(), Corner(sides[k], seq[k]));
      ASSERT_TRUE(got.converged) << "step " << k;
      EXPECT_TRUE(got.img.rgba == fresh[k].img.rgba) << "step " << k;
      EXPECT_TRUE(got.img.value == fresh[k].img.value) << "step " << k;
    }
    EXPECT_GT(r->tiles_freed(), 0u);
  }
}

}  // namespace
}  // namespace gvx
