// The CPU back end's AVX2 spans (cpu_simd.h) against its scalar loop: the same image, bit for
// bit, for DVR with and without shading from several views, perspective and orthographic.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cstdio>
#include <cstdlib>

#include "brickstore/core/phantom.h"
#include "brickstore/core/prefilter.h"
#include "server/core/renderer.h"

namespace gvx {
namespace {

Image RenderWith(const char* simd, const std::string& path, const char* view, bool shading,
                 bool ortho) {
  setenv("GVX_CPU_SIMD", simd, 1);
  std::unique_ptr<StoreBrickSource> src;
  EXPECT_TRUE(StoreBrickSource::Open(path, &src).ok());
  RendererOptions o;
  o.device = "cpu";
  std::unique_ptr<Renderer> r;
  EXPECT_TRUE(Renderer::Create(src.get(), o, &r).ok());
  unsetenv("GVX_CPU_SIMD");
  ViewParams v;
  NamedView(view, src->info(), &v.camera);
  v.camera.ortho = ortho;
  v.width = 96;
  v.height = 80;
  v.quality = 8;
  v.shading = shading;
  GetPreset("ct-bone", src->info(), &v.tf);
  Image img;
  FrameStats st;
  EXPECT_TRUE(r->RenderConverged(v, &img, &st).ok());
  EXPECT_TRUE(st.converged);
  return img;
}

TEST(CpuSimd, SpansGiveTheScalarImageBitForBit) {
  if (!__builtin_cpu_supports("avx2")) GTEST_SKIP() << "no AVX2 on this CPU";
  PhantomOptions po;
  po.dims[0] = 64;
  po.dims[1] = 56;
  po.dims[2] = 72;
  po.fov_mm = 300;
  PhantomSource ph(po);
  const std::string path = ::testing::TempDir() + "/gvx_simd_" + std::to_string(getpid()) + ".gvx";
  PrefilterOptions pf;
  pf.brick_size = 16;  // sub-blocks of 4^3 voxels
  ASSERT_TRUE(Prefilter(ph, path, pf, nullptr).ok());
  for (const char* view : {"anterior", "left", "superior"})
    for (bool shading : {true, false})
      for (bool ortho : {false, true}) {
        const Image a = RenderWith("1", path, view, shading, ortho);
        const Image b = RenderWith("0", path, view, shading, ortho);
        ASSERT_EQ(a.rgba.size(), b.rgba.size());
        size_t differ = 0, lit = 0;
        for (size_t i = 0; i < a.rgba.size(); ++i) {
          differ += a.rgba[i] != b.rgba[i];
          lit += (a.rgba[i] >> 24) != 0;
        }
        EXPECT_EQ(differ, 0u) << view << (shading ? " shaded" : " unshaded") << (ortho ? " ortho" : "");
        EXPECT_GT(lit, a.rgba.size() / 20) << "the view must show something";
      }
  std::remove(path.c_str());
}

}  // namespace
}  // namespace gvx
