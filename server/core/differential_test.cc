// A randomized differential test of the converged CPU renderer against the double-precision
// reference (reference.h), over what the fixed scenes do not cover: oblique, flipped and
// anisotropic patient matrices (spacing 0.5, 1 and 2.5 mm), sizes that are not multiples of the
// brick, bricks of 8, 16 and 32, every dtype, random cameras (perspective and orthographic,
// inside and outside the volume, near and far, any up vector), every mode and preset, clip box,
// clip plane and near/far planes, at a quality that forces level 0. The seeds are fixed, so the
// test is deterministic; GVX_DIFF_SEEDS=first:count runs others (exploration, not for CI).
// Thresholds are gvx-render-check's: DVR, MIP/MinIP, slice and slab PSNR >= 40 dB; MIP/MinIP
// on voxel-aligned orthographic views max error <= 1/255; iso by the share of pixels off by
// more than 2/255 (a grazing ray whose largest sample is within rounding of the iso value flips
// whole). Beside it, focused cases of the bugs it found. Single-threaded; CPU back end only.
#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "brickstore/core/phantom.h"
#include "brickstore/core/prefilter.h"
#include "server/core/reference.h"
#include "server/core/renderer.h"

namespace gvx {
namespace {

// Portable draws (the <random> distributions differ between standard libraries).
class Rng {
 public:
  explicit Rng(uint32_t seed) : g_(seed) {}
  double U(double a, double b) { return a + (b - a) * (double(g_()) / 4294967296.0); }
  int I(int a, int b) { return a + int(g_() % uint32_t(b - a + 1)); }
  double N() {  // Box-Muller
    const double u = (double(g_()) + 1) / 4294967297.0, v = double(g_()) / 4294967296.0;
    return std::sqrt(-2 * std::log(u)) * std::cos(2 * M_PI * v);
  }

 private:
  std::mt19937 g_;
};

// The phantom's voxels under another patient matrix.
class ReorientedPhantom : public SlabSource {
 public:
  ReorientedPhantom(const PhantomOptions& po, const double m[16]) : ph_(po), info_(ph_.info()) {
    std::memcpy(info_.patient_matrix, m, sizeof info_.patient_matrix);
  }
  const VolumeInfo& info() const override { return info_; }
  Status ReadSlices(uint32_t z0, uint32_t n, void* dst) override { return ph_.ReadSlices(z0, n, dst); }

 private:
  PhantomSource ph_;
  VolumeInfo info_;
};

// Smooth tissue (uint16 = HU + 1024): a soft-tissue ellipsoid in air with bright spheres, a dark
// one and a faint one, edges a voxel or two wide. Iso surfaces and shading of smooth data are
// judged far more sharply than of the noisy phantom.
class SmoothBlobs : public SlabSource {
 public:
  SmoothBlobs(const uint32_t dims[3], const double m[16], Rng* rng) {
    for (int a = 0; a < 3; ++a) info_.dims[a] = dims[a];
    std::memcpy(info_.patient_matrix, m, sizeof info_.patient_matrix);
    info_.dtype = DType::kUInt16;
    info_.rescale_intercept = -1024;
    info_.modality = "CT";
    for (int k = 0; k < 6; ++k) {
      Blob b;
      for (int a = 0; a < 3; ++a) b.c[a] = rng->U(0.2, 0.8) * dims[a];
      b.r = rng->U(2, 7);
      b.v = k < 4 ? 1500 : (k == 4 ? -900 : 300);
      blobs_.push_back(b);
    }
  }
  const VolumeInfo& info() const override { return info_; }
  Status ReadSlices(uint32_t z0, uint32_t n, void* dst) override {
    uint16_t* o = static_cast<uint16_t*>(dst);
    const uint32_t* d = info_.dims;
    for (uint32_t z = z0; z < z0 + n; ++z)
      for (uint32_t y = 0; y < d[1]; ++y)
        for (uint32_t x = 0; x < d[0]; ++x) {
          const double p[3] = {double(x), double(y), double(z)};
          double q = 0;
          for (int a = 0; a < 3; ++a) {
            const double u = (p[a] - 0.5 * d[a]) / (0.42 * d[a]);
            q += u * u;
          }
          double hu = -1000 + 1040 / (1 + std::exp((std::sqrt(q) - 1) * 12));
          for (const Blob& b : blobs_) {
            double r2 = 0;
            for (int a = 0; a < 3; ++a) r2 += (p[a] - b.c[a]) * (p[a] - b.c[a]);
            hu += b.v / (1 + std::exp((std::sqrt(r2) - b.r) * 1.5));
          }
          *o++ = uint16_t(std::clamp(hu + 1024, 0.0, 65535.0));
        }
    return Status::Ok();
  }

 private:
  struct Blob {
    double c[3], r, v;
  };
  std::vector<Blob> blobs_;
  VolumeInfo info_;
};

struct Diff {
  double psnr = 99, max = 0;
  size_t off = 0;      // pixels with a channel off by more than 2/255
  size_t covered = 0;  // reference pixels with alpha > 0
};

Diff Compare(const Image& a, const Image& ref) {
  Diff d;
  double se = 0;
  for (size_t i = 0; i < a.rgba.size(); ++i) {
    bool off = false;
    for (int c = 0; c < 4; ++c) {
      const double x = ((a.rgba[i] >> (8 * c)) & 255) / 255.0, y = ((ref.rgba[i] >> (8 * c)) & 255) / 255.0;
      se += (x - y) * (x - y);
      d.max = std::max(d.max, std::fabs(x - y));
      off = off || std::fabs(x - y) > 2.0 / 255;
    }
    d.off += off;
    d.covered += (ref.rgba[i] >> 24) != 0;
  }
  const double rms = std::sqrt(se / (4.0 * std::max<size_t>(1, a.rgba.size())));
  if (rms > 0) d.psnr = 20 * std::log10(1 / rms);
  return d;
}

// A random rotation (uniform quaternion).
void Rotation(Rng* g, double R[9]) {
  double q[4], l = 0;
  for (double& x : q) {
    x = g->N();
    l += x * x;
  }
  for (double& x : q) x /= std::sqrt(l);
  const double w = q[0], x = q[1], y = q[2], z = q[3];
  const double M[9] = {1 - 2 * (y * y + z * z), 2 * (x * y - z * w),     2 * (x * z + y * w),
                       2 * (x * y + z * w),     1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                       2 * (x * z - y * w),     2 * (y * z + x * w),     1 - 2 * (x * x + y * y)};
  std::memcpy(R, M, sizeof M);
}

struct Totals {
  int views = 0, failed = 0;
};

// One seed: a volume and `views` random views of it, each compared with the reference.
void RunSeed(uint32_t seed, int views, Totals* tot) {
  Rng g(seed);
  const uint32_t brick = std::vector<uint32_t>{8, 16, 16, 32}[g.I(0, 3)];
  PhantomOptions po;
  for (int a = 0; a < 3; ++a) po.dims[a] = brick == 32 ? g.I(33, 80) : g.I(17, 45);
  const DType dtypes[] = {DType::kUInt16, DType::kInt16, DType::kUInt8, DType::kFloat32};
  po.dtype = dtypes[g.I(0, 3)];
  po.fov_mm = 300;
  po.seed = seed;
  const double spacings[] = {0.5, 1.0, 2.5};
  double sp[3];
  for (double& s : sp) s = spacings[g.I(0, 2)];
  // Orientation: axis-aligned, flipped axes, a rotation, a rotation with one axis negated.
  double R[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  const int orient = g.I(0, 3);
  if (orient == 1) {
    R[0] = -1;
    if (g.I(0, 1)) R[4] = -1;
    if (g.I(0, 1)) R[8] = -1;
  } else if (orient >= 2) {
    Rotation(&g, R);
    if (orient == 3) {
      const int a = g.I(0, 2);
      for (int r = 0; r < 3; ++r) R[r * 3 + a] = -R[r * 3 + a];
    }
  }
  double m[16] = {0};
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) m[r * 4 + c] = R[r * 3 + c] * sp[c];
    m[r * 4 + 3] = g.U(-100, 100);
  }
  m[15] = 1;
  const bool smooth = g.I(0, 1) != 0;
  ReorientedPhantom phantom(po, m);
  SmoothBlobs blobs(po.dims, m, &g);
  SlabSource& slabs = smooth ? static_cast<SlabSource&>(blobs) : phantom;
  const std::string path =
      ::testing::TempDir() + "/gvx_diff_" + std::to_string(getpid()) + "_" + std::to_string(seed) + ".gvx";
  PrefilterOptions pf;
  pf.brick_size = brick;
  ASSERT_TRUE(Prefilter(slabs, path, pf, nullptr).ok());
  std::unique_ptr<StoreBrickSource> store;
  ASSERT_TRUE(StoreBrickSource::Open(path, &store).ok());
  std::remove(path.c_str());  // the reader keeps the file open
  const VolumeInfo& info = store->info();
  DenseVolume dense;
  ASSERT_TRUE(LoadDense(store.get(), &dense).ok());
  RendererOptions ro;
  ro.device = "cpu";
  ro.cache_gb = 0.25;
  std::unique_ptr<Renderer> r;
  ASSERT_TRUE(Renderer::Create(store.get(), ro, &r).ok());
  double c[3], rad;
  VolumeBounds(info, c, &rad);
  const double span = info.value_max - info.value_min;
  const char* presets[] = {"ct-bone", "ct-soft-tissue", "ct-vessels", "ct-lung", "grayscale", "mr-default"};
  const char* kinds[] = {"dvr", "dvr", "mip", "minip", "iso", "slice", "slab", "aligned"};
  for (int vi = 0; vi < views; ++vi) {
    ViewParams v;
    v.width = g.I(24, 56);
    v.height = g.I(24, 56);
    int kind = g.I(0, 7);
    // Aligned: orthographic along voxel axis a, pixels on the voxel centres of axes b and c
    // (which need equal spacings for square pixels).
    int a = g.I(0, 2), b = (a + 1) % 3, cc = (a + 2) % 3;
    if (kind == 7 && sp[b] != sp[cc]) {
      if (sp[a] == sp[b]) std::swap(a, cc);
      else if (sp[a] == sp[cc]) std::swap(a, b);
      b = (a + 1) % 3;
      cc = (a + 2) % 3;
      if (sp[b] != sp[cc]) kind = 2;
    }
    v.mode = kind <= 1 ? RenderMode::kDvr
             : kind == 2 ? RenderMode::kMip
             : kind == 3 ? RenderMode::kMinIp
             : kind == 4 ? RenderMode::kIso
             : kind <= 6 ? RenderMode::kSlice
                         : (g.I(0, 1) ? RenderMode::kMip : RenderMode::kMinIp);
    if (kind == 6) {
      v.slab_mm = g.U(1, 20);
      v.slab_mode = SlabMode(g.I(0, 2));
    }
    const char* preset = presets[g.I(0, 5)];
    ASSERT_TRUE(GetPreset(preset, info, &v.tf));
    v.shading = g.I(0, 3) != 0;
    v.step_factor = std::vector<double>{0.5, 0.5, 0.3, 0.7, 1.0}[g.I(0, 4)];
    v.quality = 1e4;  // level 0 everywhere: the converged image is the reference's
    v.iso_value = g.U(-300, 800);
    if (g.I(0, 1)) {
      v.has_window = true;
      v.window_center = g.U(-500, 800);
      v.window_width = g.U(100, 2000);
    }
    Camera& cam = v.camera;
    cam.ortho = g.I(0, 2) == 0;
    double dir[3], l = 0;
    for (double& x : dir) {
      x = g.N();
      l += x * x;
    }
    for (double& x : dir) x /= std::sqrt(l);
    const int place = g.I(0, 2);  // far, close, inside
    const double dist = place == 0 ? g.U(1.5, 4) * rad : place == 1 ? g.U(1.0, 1.5) * rad : g.U(0.05, 0.7) * rad;
    for (int k = 0; k < 3; ++k) {
      cam.center[k] = c[k] + g.U(-0.3, 0.3) * rad;
      cam.eye[k] = cam.center[k] + dir[k] * dist;
    }
    for (double& x : cam.up) x = g.N();
    cam.fov_deg = g.U(10, 90);
    if (cam.ortho) cam.ortho_height = g.I(0, 3) == 0 ? 0 : g.U(0.3, 2.2) * rad;
    if (g.I(0, 3) == 0) {
      const double n = g.U(0, dist), f = n + g.U(0.1, 2) * rad;
      cam.near_mm = g.I(0, 1) ? n : 0;
      cam.far_mm = g.I(0, 1) ? f : 0;
    }
    if (g.I(0, 3) == 0)
      for (int k = 0; k < 3; ++k) {
        v.clip_lo[k] = g.U(0, 0.5);
        v.clip_hi[k] = g.U(v.clip_lo[k] + 0.1, 1.0);
      }
    if (g.I(0, 3) == 0) {
      const double n[3] = {g.N(), g.N(), g.N()};
      ASSERT_TRUE(SetPatientClipPlane(n, n[0] * c[0] + n[1] * c[1] + n[2] * c[2] + g.U(-0.5, 0.5) * rad, &v).ok());
    }
    if (kind == 7) {
      cam = Camera();
      cam.ortho = true;
      const int sa = g.I(0, 1) ? 1 : -1, sc = g.I(0, 1) ? 1 : -1;
      const double back = g.U(1.2, 3) * rad;
      for (int k = 0; k < 3; ++k) {
        cam.center[k] = c[k];
        cam.eye[k] = c[k] - sa * R[k * 3 + a] * back;
        cam.up[k] = sc * R[k * 3 + cc];
      }
      v.width = info.dims[b];
      v.height = info.dims[cc];
      cam.ortho_height = info.dims[cc] * sp[cc];
      v.clip_plane = false;
      for (int k = 0; k < 3; ++k) {
        v.clip_lo[k] = 0;
        v.clip_hi[k] = 1;
      }
      // gvx-render-check's window: the 8-bit weights along the ray stay within 1/255 of it.
      v.has_window = true;
      v.window_width = g.U(1600, 3000);
      v.window_center = g.U(-300, 600);
    }
    if (!CheckView(v).ok()) continue;  // (an up vector along the view: rare)
    v.want_value = v.mode == RenderMode::kMip || v.mode == RenderMode::kMinIp || v.mode == RenderMode::kSlice;
    Image img, ref;
    FrameStats st;
    ASSERT_TRUE(r->RenderConverged(v, &img, &st).ok());
    RenderReference(*r, dense, v, &ref);
    const Diff d = Compare(img, ref);
    double value_err = 0;
    size_t worst = 0;
    for (size_t i = 0; i < img.value.size(); ++i)
      if ((img.rgba[i] >> 24) && (ref.rgba[i] >> 24) && std::fabs(img.value[i] - ref.value[i]) > value_err) {
        value_err = std::fabs(img.value[i] - ref.value[i]);
        worst = i;
      }
    bool ok = st.converged && value_err <= span / 255;
    if (kind == 7) ok = ok && d.max <= 1.0 / 255 + 1e-9;
    else if (v.mode == RenderMode::kIso)  // the noisy phantom has many more grazing rays
      ok = ok && d.off <= 2 + d.covered / (smooth ? 50 : 10);
    else ok = ok && d.psnr >= 40;
    ++tot->views;
    if (!ok) ++tot->failed;
    EXPECT_TRUE(ok) << "seed " << seed << " view " << vi << ": " << kinds[kind] << " " << preset
                    << ", brick " << brick << ", dims " << info.dims[0] << "x" << info.dims[1] << "x"
                    << info.dims[2] << ", spacing " << sp[0] << "/" << sp[1] << "/" << sp[2]
                    << ", orientation " << orient << (smooth ? ", smooth" : ", phantom") << ", "
                    << v.width << "x" << v.height << (cam.ortho ? " ortho" : " persp") << ", PSNR "
                    << d.psnr << " dB, max " << d.max << ", " << d.off << " pixels off of "
                    << d.covered << " covered, value error " << value_err << " (pixel " << worst << ": "
                    << (img.value.empty() ? 0.0f : img.value[worst]) << " against "
                    << (ref.value.empty() ? 0.0f : ref.value[worst]) << " of span " << span
                    << ", slab mode " << int(v.slab_mode) << "), converged "
                    << st.converged;
  }
}

// The fixed seeds: the first 60 (720 views, about 3 s in Release on two cores). Each fix this
// test came with fails some of them when undone: the upper-face sample 3 views, the brick-face
// sample of negative rays 3, the constant-node stride 1, the iso gradient 1, the reference's
// float clipping and grid 2 (aligned views).
TEST(Differential, ConvergedCpuMatchesTheReferenceOnRandomViews) {
  std::vector<uint32_t> seeds;
  for (uint32_t s = 1; s <= 60; ++s) seeds.push_back(s);
  int views = 12;
  if (const char* e = std::getenv("GVX_DIFF_SEEDS")) {
    unsigned first = 0, count = 0;
    if (std::sscanf(e, "%u:%u", &first, &count) == 2) {
      seeds.clear();
      for (uint32_t s = first; s < first + count; ++s) seeds.push_back(s);
    }
  }
  Totals tot;
  for (uint32_t s : seeds) {
    RunSeed(s, views, &tot);
    if (::testing::Test::HasFatalFailure()) return;
  }
  std::printf("  differential: %d views of %zu volumes, %d off the reference\n", tot.views, seeds.size(),
              tot.failed);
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
  const std::string path = ::testing::TempDir() + "/gvx_diff_" + std::to_string(getpid()) + "_" + tag + ".gvx";
  PrefilterOptions pf;
  pf.brick_size = brick;
  EXPECT_TRUE(Prefilter(slabs, path, pf, nullptr).ok());
  std::unique_ptr<StoreBrickSource> s;
  EXPECT_TRUE(StoreBrickSource::Open(path, &s).ok());
  std::remove(path.c_str());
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
    const Diff d = Compare(img, ref);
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
