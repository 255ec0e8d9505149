// The randomized differential check (differential.h) on the CPU back end, over fixed seeds, and
// focused cases of the bugs it found. Single-threaded.
#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "brickstore/core/phantom.h"
#include "brickstore/core/prefilter.h"
#include "server/core/differential.h"
#include "server/core/reference.h"
#include "server/core/renderer.h"

namespace gvx {
namespace {

// Runs seeds [first, first + count) on `devices`; each failed view is a test failure.
DifferentialTally RunSeeds(uint32_t first, uint32_t count, const DifferentialOptions& opt) {
  DifferentialTally t;
  for (uint32_t s = first; s < first + count; ++s) {
    const Status st = RunDifferentialSeed(s, opt, &t);
    EXPECT_TRUE(st.ok()) << "seed " << s << ": " << st.message();
  }
  for (const std::string& f : t.failures) ADD_FAILURE() << f;
  return t;
}

// The fixed seeds: the first 60 (720 level-0 views and 240 coarse ones, a few seconds in
// Release on two cores); GVX_DIFF_SEEDS=first:count runs others (exploration, not for CI). Each
// fix this test came with fails some of them when undone: the upper-face sample 3 views, the
// brick-face sample of negative rays 3, the constant-node stride 1, the iso gradient 1, the
// reference's float clipping and grid 2 (aligned views).
TEST(Differential, ConvergedCpuMatchesTheReferenceOnRandomViews) {
  unsigned first = 1, count = 60;
  if (const char* e = std::getenv("GVX_DIFF_SEEDS")) {
    unsigned f = 0, c = 0;
    if (std::sscanf(e, "%u:%u", &f, &c) == 2) first = f, count = c;
  }
  const DifferentialTally t = RunSeeds(first, count, DifferentialOptions());
  EXPECT_GT(t.near.views, int(count) * 10);
  EXPECT_GT(t.near.coarse_views, int(count) * 3);
  EXPECT_GT(t.far.views, int(count));
  EXPECT_GT(t.far.coarse_views, int(count) / 2);
  std::printf("  differential: %d level-0 and %d coarse views of %u volumes, %d off the reference "
              "(lowest coarse PSNR %.1f dB); eye far away: %d and %d, %d off (%.1f dB)\n",
              t.near.views, t.near.coarse_views, count, t.near.failed, t.near.worst_coarse_psnr, t.far.views,
              t.far.coarse_views, t.far.failed, t.far.worst_coarse_psnr);
}

// The far views are what they are for: eyes that BuildParams moves up to the volume, perspective
// and orthographic, level-0 and coarse, up to the generator's 1e9 mm (seeds 1-30, far views
// alone); and each set is the same with the other or without it (seeds 1-6: the same figures).
TEST(Differential, FarViewsPutTheEyeFarAway) {
  DifferentialOptions far_only;
  far_only.views = far_only.coarse_views = 0;
  DifferentialTally far;
  for (uint32_t seed = 1; seed <= 30; ++seed) ASSERT_TRUE(RunDifferentialSeed(seed, far_only, &far).ok()) << seed;
  for (const std::string& f : far.failures) ADD_FAILURE() << f;
  EXPECT_EQ(far.near.views + far.near.coarse_views, 0);
  // 2 level-0 views and (on a volume of more than one level) one coarse view per seed.
  EXPECT_GT(far.far.views, 50);
  EXPECT_GT(far.far.coarse_views, 10);
  EXPECT_GT(far.far_moved_perspective, 20);
  EXPECT_GT(far.far_moved_orthographic, 10);
  EXPECT_GT(far.far_moved_perspective + far.far_moved_orthographic,
            (far.far.views + far.far.coarse_views) * 9 / 10);
  EXPECT_GT(far.farthest_eye_mm, 1e8);
  EXPECT_LE(far.farthest_eye_mm, 1e9);
  std::printf("  far views: %d level-0 and %d coarse, %d perspective and %d orthographic eyes moved, "
              "the farthest %.3g mm away\n",
              far.far.views, far.far.coarse_views, far.far_moved_perspective,
              far.far_moved_orthographic, far.farthest_eye_mm);

  DifferentialOptions near_only;
  near_only.far_views = near_only.far_coarse_views = 0;
  DifferentialTally near, both, far6;
  for (uint32_t seed = 1; seed <= 6; ++seed) {
    ASSERT_TRUE(RunDifferentialSeed(seed, near_only, &near).ok()) << seed;
    ASSERT_TRUE(RunDifferentialSeed(seed, DifferentialOptions(), &both).ok()) << seed;
    ASSERT_TRUE(RunDifferentialSeed(seed, far_only, &far6).ok()) << seed;
  }
  EXPECT_EQ(near.far.views + near.far.coarse_views, 0);
  for (auto [a, b] : {std::make_pair(&both.near, &near.near), std::make_pair(&both.far, &far6.far)}) {
    EXPECT_EQ(a->views, b->views);
    EXPECT_EQ(a->coarse_views, b->coarse_views);
    EXPECT_EQ(a->worst_coarse_psnr, b->worst_coarse_psnr);
    EXPECT_EQ(a->worst_value_share, b->worst_value_share);
    EXPECT_EQ(a->lowest_dvr_psnr, b->lowest_dvr_psnr);
  }
}

// Seeds beyond the fixed 60 whose views found a fault, kept as regressions: 231, 295 and 461
// have a coarse slab or thin slice whose last sample lies on the slab's end or the box face,
// where the reference once decided in double and the marcher in float (one pixel each off,
// until the reference took the marcher's SliceSpan).
TEST(Differential, RegressionSeeds) {
  for (uint32_t seed : {231u, 295u, 461u}) RunSeeds(seed, 1, DifferentialOptions());
}

// ---- Focused cases of what the differential test found (each failed before its fix). ----

// A uint16 volume of `dims` voxels of 1 mm at the origin (voxel i at i mm), value f(x, y, z),
// pre-filtered in bricks of `brick`.
template <typename F>
std::unique_ptr<StoreBrickSource> FunctionStore(const uint32_t dims[3], uint32_t brick, const char* tag, F f) {
  class Slabs : public SlabSource {
   public:
    Slabs(const uint32_t d[3], F fn) : f_(fn) {
      for (int a = 0; a < 3; ++a) info_.dims[a] = d[a];
      info_.dtype = DType::kUInt16;
    }
    const VolumeInfo& info() const override { return info_; }
    Status ReadSlices(uint32_t z0, uint32_t n, void* dst) override {
      uint16_t* o = static_cast<uint16_t*>(dst);
      for (uint32_t z = z0; z < z0 + n; ++z)
        for (uint32_t y = 0; y < info_.dims[1]; ++y)
          for (uint32_t x = 0; x < info_.dims[0]; ++x)
            *o++ = uint16_t(std::clamp(std::lround(f_(x, y, z)), 0l, 65535l));
      return Status::Ok();
    }

   private:
    F f_;
    VolumeInfo info_;
  } slabs(dims, f);
  std::unique_ptr<StoreBrickSource> s;
  const Status made = TemporaryStore(slabs, brick, std::string("diff_") + tag, &s);
  EXPECT_TRUE(made.ok()) << made.message();
  return s;
}

// Orthographic along -x (from the +x side), one pixel per voxel column in y and z, level 0,
// a level-0 step of one voxel: every sample lies on an integer x, brick faces included.
ViewParams AlongMinusX(const VolumeInfo& info, RenderMode mode) {
  ViewParams v;
  double c[3], rad;
  VolumeBounds(info, c, &rad);
  for (int k = 0; k < 3; ++k) v.camera.center[k] = v.camera.eye[k] = c[k];
  v.camera.eye[0] += 3 * rad;
  v.camera.up[0] = v.camera.up[1] = 0;
  v.camera.up[2] = 1;
  v.camera.ortho = true;
  v.camera.ortho_height = info.dims[2];
  v.width = info.dims[1];
  v.height = info.dims[2];
  v.mode = mode;
  v.quality = 1e4;
  v.step_factor = 1;
  v.has_window = true;
  v.window_center = 1000;
  v.window_width = 2000;
  v.want_value = true;
  return v;
}

struct Rendered {
  Image img, ref;
};

Rendered RenderBoth(BrickSource* src, const ViewParams& v) {
  Rendered out;
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> r;
  EXPECT_TRUE(Renderer::Create(src, o, &r).ok());
  FrameStats st;
  EXPECT_TRUE(r->RenderConverged(v, &out.img, &st).ok());
  EXPECT_TRUE(st.converged);
  DenseVolume dense;
  EXPECT_TRUE(LoadDense(src, &dense).ok());
  RenderReference(*r, dense, v, &out.ref);
  return out;
}

// Every pixel of the MIP along -x, the reference's and the marcher's, is `want` (the marcher
// within 1/255 of it).
void ExpectMipAlongMinusX(BrickSource* src, double want) {
  const Rendered r = RenderBoth(src, AlongMinusX(src->info(), RenderMode::kMip));
  for (size_t i = 0; i < r.img.value.size(); ++i) {
    EXPECT_NEAR(r.ref.value[i], want, 1e-3) << i;
    EXPECT_NEAR(r.img.value[i], want, want / 255.0) << i;
  }
}

// A ray that enters through the volume's upper x face has its first sample on the face; with the
// size a multiple of the brick, the descent put that point into the cell beyond the brick grid
// (outside) and the sample was skipped. A bright last slice: MIP 1000 on the face, 500 a voxel in.
TEST(DifferentialCases, TheSampleOnTheUpperFaceOfABrickAlignedVolumeIsTaken) {
  const uint32_t dims[3] = {24, 8, 8};  // 3 bricks: the root's cell reaches beyond, to 32
  auto src = FunctionStore(dims, 8, "face", [](uint32_t x, uint32_t, uint32_t) { return x == 23 ? 1000.0 : 0.0; });
  ExpectMipAlongMinusX(src.get(), 1000);
}

// A ray in a negative direction through a sample on a brick face: the descent puts the sample
// into the cell it leaves, and the sub-block walk of that cell ended at the face before it. Two
// bright slices either side of the face x = 16: the sample on the face is the MIP (1000), its
// neighbours 500.
TEST(DifferentialCases, ANegativeRayTakesTheSampleOnABrickFace) {
  const uint32_t dims[3] = {32, 8, 8};
  auto src = FunctionStore(dims, 8, "brickface",
                           [](uint32_t x, uint32_t, uint32_t) { return x == 15 || x == 16 ? 1000.0 : 0.0; });
  ExpectMipAlongMinusX(src.get(), 1000);
}

// A slab average through a constant region: the descent ends at a constant node above level 0
// (nothing finer to ask for), whose cell was sampled on that level's grid, so its samples
// counted half (or less) in the average. Air for x < 32, 1000 beyond; a 32 mm slab around
// x = 24 averages 8 of 32 samples of 1000: 250.
TEST(DifferentialCases, ASlabAverageCountsAConstantRegionAsMuchAsAnyOther) {
  const uint32_t dims[3] = {64, 8, 8};
  auto src = FunctionStore(dims, 8, "const", [](uint32_t x, uint32_t y, uint32_t z) {
    return x < 32 ? 0.0 : 1000.0 + 20.0 * ((x + 3 * y + 5 * z) % 7);  // not constant beyond
  });
  ViewParams v = AlongMinusX(src->info(), RenderMode::kSlice);
  v.slab_mode = SlabMode::kAverage;
  v.slab_mm = 32;
  double c[3], rad;
  VolumeBounds(src->info(), c, &rad);
  v.camera.center[0] = 24;  // the slab's plane
  v.camera.eye[0] = 24 + 3 * rad;
  const Rendered r = RenderBoth(src.get(), v);
  for (size_t i = 0; i < r.img.value.size(); ++i) {
    EXPECT_NEAR(r.ref.value[i], 250 + 60, 60) << i;
    EXPECT_NEAR(r.img.value[i], r.ref.value[i], 1000 / 255.0) << i;
  }
}

// Iso shading where the surface lies just before a brick face and the first sample past it just
// beyond: the shading point (on the surface, up to a step back) was given the gradient of the
// brick beyond, whose taps there are clamped to its edge, a seam of wrong shading along brick
// faces. A smooth sphere whose surface runs along the faces x, y, z = 16 of bricks of 16, seen
// from eight oblique directions: where both find the surface at the same depth (not a grazing
// ray's sample either side of the threshold), the shading agrees within 3/255.
TEST(DifferentialCases, IsoShadingNextToABrickFaceUsesTheBrickThatHoldsThePoint) {
  const uint32_t dims[3] = {32, 32, 32};
  auto src = FunctionStore(dims, 16, "iso", [](uint32_t x, uint32_t y, uint32_t z) {
    const double r = std::sqrt((x - 25.0) * (x - 25.0) + (y - 24.5) * (y - 24.5) + (z - 23.0) * (z - 23.0));
    return 2000 / (1 + std::exp((r - 9.2) * 1.5));
  });
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> r;
  ASSERT_TRUE(Renderer::Create(src.get(), o, &r).ok());
  DenseVolume dense;
  ASSERT_TRUE(LoadDense(src.get(), &dense).ok());
  size_t worst_off = 0;
  for (int k = 0; k < 8; ++k) {
    ViewParams v;
    v.camera.center[0] = 20;
    v.camera.center[1] = 20;
    v.camera.center[2] = 19;
    const double dir[3] = {k & 1 ? 1.0 : -1.0, k & 2 ? 0.7 : -0.7, k & 4 ? 0.4 : -0.4};
    for (int a = 0; a < 3; ++a) v.camera.eye[a] = v.camera.center[a] - 80 * dir[a];
    v.camera.fov_deg = 14;
    v.width = v.height = 96;
    v.mode = RenderMode::kIso;
    v.iso_value = 1000;
    v.quality = 1e4;
    v.step_factor = 0.7;
    v.want_depth = true;
    Image img, ref;
    FrameStats st;
    ASSERT_TRUE(r->RenderConverged(v, &img, &st).ok());
    ASSERT_TRUE(st.converged);
    RenderReference(*r, dense, v, &ref);
    const ImageDiff d = CompareImages(img, ref);
    EXPECT_GT(d.covered, img.rgba.size() / 20) << k;
    size_t off = 0, same_depth = 0;
    for (size_t i = 0; i < img.rgba.size(); ++i) {
      if (!std::isfinite(img.depth[i]) || !(std::fabs(img.depth[i] - ref.depth[i]) < 0.05f)) continue;
      ++same_depth;
      for (int c = 0; c < 3; ++c)
        if (std::abs(int((img.rgba[i] >> (8 * c)) & 255) - int((ref.rgba[i] >> (8 * c)) & 255)) > 3) {
          ++off;
          break;
        }
    }
    EXPECT_GT(same_depth, d.covered * 9 / 10) << k;
    EXPECT_EQ(off, 0u) << "view " << k << ": of " << same_depth << " pixels";
    worst_off = std::max(worst_off, off);
  }
  std::printf("  iso next to brick faces: at most %zu pixels shaded differently\n", worst_off);
}

}  // namespace
}  // namespace gvx
