// The randomized differential check (differential.h).
#include "server/core/differential.h"

#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <map>
#include <memory>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "brickstore/core/dtype.h"
#include "brickstore/core/phantom.h"
#include "brickstore/core/prefilter.h"
#include "server/core/reference.h"
#include "server/tools/image_io.h"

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

// A uniformly random unit vector.
void RandomDirection(Rng* g, double dir[3]) {
  double l = 0;
  for (int k = 0; k < 3; ++k) {
    dir[k] = g->N();
    l += dir[k] * dir[k];
  }
  for (int k = 0; k < 3; ++k) dir[k] /= std::sqrt(l);
}

// One time in four a clip box (lower faces up to lo_max of the volume, at least min_width wide),
// one time in four a clip plane through the centre c, moved by up to plane_shift x rad.
Status RandomClip(Rng* g, double lo_max, double min_width, double plane_shift, const double c[3], double rad,
                  ViewParams* v) {
  if (g->I(0, 3) == 0)
    for (int k = 0; k < 3; ++k) {
      v->clip_lo[k] = g->U(0, lo_max);
      v->clip_hi[k] = g->U(v->clip_lo[k] + min_width, 1.0);
    }
  if (g->I(0, 3) == 0) {
    const double n[3] = {g->N(), g->N(), g->N()};
    return SetPatientClipPlane(n, n[0] * c[0] + n[1] * c[1] + n[2] * c[2] + g->U(-plane_shift, plane_shift) * rad, v);
  }
  return Status::Ok();
}

// How far away a far view's eye is: log-uniform from 6 radii (BuildParams moves an eye more
// than 8 radii off, so a few lie either side of that) to 1e9 mm.
double FarDistance(Rng* g, double rad) {
  const double lo = std::log(6 * rad), hi = std::max(lo, std::log(1e9));
  return std::exp(g->U(lo, hi));
}

// `cam` seen from `dist` mm away on its line of sight (the centre plus `dir` times dist); a
// perspective camera's field of view then frames `height` mm at its centre, as an orthographic
// camera's height does.
void PutEyeAt(double dist, const double dir[3], double height, Camera* cam) {
  for (int k = 0; k < 3; ++k) cam->eye[k] = cam->center[k] + dir[k] * dist;
  if (!cam->ortho) cam->fov_deg = 2 * std::atan(height / (2 * dist)) * 180 / M_PI;
}

// mm from the camera's eye to its centre.
double EyeDistance(const Camera& cam) {
  double l = 0;
  for (int k = 0; k < 3; ++k) l += (cam.center[k] - cam.eye[k]) * (cam.center[k] - cam.eye[k]);
  return std::sqrt(l);
}

// One level of a store's pyramid (one variant) as a volume of its own: level l's voxel j has its
// centre at level-0 index 2^l (j + 1/2) - 1/2, so its patient matrix is the store's with axes
// 2^l times as long and the origin moved by 2^(l-1) - 1/2 voxels.
class LevelVolume : public SlabSource {
 public:
  LevelVolume(const VolumeInfo& base, uint32_t level, const DenseVolume* data) : data_(data), info_(base) {
    for (int a = 0; a < 3; ++a) info_.dims[a] = data->dims[a];
    const double s = double(1u << level), h = 0.5 * s - 0.5;
    const double* m = base.patient_matrix;
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) info_.patient_matrix[r * 4 + c] = m[r * 4 + c] * s;
      info_.patient_matrix[r * 4 + 3] = m[r * 4 + 3] + h * (m[r * 4 + 0] + m[r * 4 + 1] + m[r * 4 + 2]);
    }
  }
  const VolumeInfo& info() const override { return info_; }
  Status ReadSlices(uint32_t z0, uint32_t n, void* dst) override {
    const size_t plane = size_t(info_.dims[0]) * info_.dims[1];
    for (size_t i = 0; i < plane * n; ++i)
      StoreVoxel(info_.dtype, dst, i, data_->v[size_t(z0) * plane + i]);
    return Status::Ok();
  }

 private:
  const DenseVolume* data_;
  VolumeInfo info_;
};

// A level of the store as a reference volume, with a renderer of its own for the camera set-up.
struct LevelReference {
  DenseVolume dense;
  std::unique_ptr<StoreBrickSource> store;
  std::unique_ptr<Renderer> renderer;
};

// The checks of one rendered view against the reference (and the first device's image).
struct ViewCheck {
  bool aligned = false;  // voxel-aligned MIP/MinIP: max error
  bool iso = false;
  bool smooth = false;
  double value_tolerance = 0;
};

bool Passes(const ViewCheck& c, const FrameStats& st, const ImageDiff& d, double value_err) {
  bool ok = st.converged && value_err <= c.value_tolerance;
  if (c.aligned) return ok && d.max <= 1.0 / 255 + 1e-9;
  if (c.iso) return ok && d.off <= 2 + d.covered / (c.smooth ? 50 : 10);  // the noisy phantom grazes more
  return ok && d.psnr >= 40;
}

// The largest value difference where both images show something, and its pixel.
double ValueError(const Image& img, const Image& ref, size_t* worst) {
  double e = 0;
  *worst = 0;
  for (size_t i = 0; i < img.value.size(); ++i)
    if ((img.rgba[i] >> 24) && (ref.rgba[i] >> 24) && std::fabs(img.value[i] - ref.value[i]) > e) {
      e = std::fabs(img.value[i] - ref.value[i]);
      *worst = i;
    }
  return e;
}

}  // namespace

Status TemporaryStore(SlabSource& slabs, uint32_t brick, const std::string& tag,
                      std::unique_ptr<StoreBrickSource>* out, uint32_t apron) {
  const char* dir = std::getenv("TMPDIR");
  const std::string path =
      std::string(dir && *dir ? dir : "/tmp") + "/gvx_" + tag + "_" + std::to_string(getpid()) + ".gvx";
  PrefilterOptions pf;
  pf.brick_size = brick;
  pf.apron = apron;
  Status s = Prefilter(slabs, path, pf, nullptr);
  if (!s.ok()) s = Status::Error("prefilter: " + s.message());
  else s = StoreBrickSource::Open(path, out);
  std::remove(path.c_str());  // the reader keeps the file open
  return s;
}

ImageDiff CompareImages(const Image& a, const Image& ref) {
  ImageDiff d;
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
  d.rms = std::sqrt(se / (4.0 * std::max<size_t>(1, a.rgba.size())));
  if (d.rms > 0) d.psnr = 20 * std::log10(1 / d.rms);
  return d;
}

// With GVX_DIFF_DUMP=DIR set, a failed view's images (the reference and each device's) are
// written to DIR as PAM files (RGBA, netpbm P7) named by seed, view and device, for a look at
// where they differ. The volumes are generated, so nothing in them identifies anybody.
void DumpImage(const std::string& name, const Image& img) {
  const char* dir = std::getenv("GVX_DIFF_DUMP");
  if (!dir || !*dir || img.rgba.empty()) return;
  const Status s = WriteImage(img, std::string(dir) + "/" + name + ".pam");
  if (!s.ok()) std::fprintf(stderr, "GVX_DIFF_DUMP: %s\n", s.message().c_str());
}

Status RunDifferentialSeed(uint32_t seed, const DifferentialOptions& opt, DifferentialTally* tally) {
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
  std::unique_ptr<StoreBrickSource> store;
  GVX_RETURN_IF_ERROR(TemporaryStore(slabs, brick, "diff_" + std::to_string(seed), &store));
  const VolumeInfo& info = store->info();
  DenseVolume dense;
  GVX_RETURN_IF_ERROR(LoadDense(store.get(), &dense));
  std::vector<std::unique_ptr<Renderer>> rs;
  for (const std::string& dev : opt.devices) {
    RendererOptions ro;
    ro.device = dev;
    ro.cache_gb = 0.25;
    rs.emplace_back();
    GVX_RETURN_IF_ERROR(Renderer::Create(store.get(), ro, &rs.back()));
  }
  for (DifferentialFigures* fig : {&tally->near, &tally->far}) {
    fig->worst_value_share.resize(rs.size(), 0.0);
    fig->lowest_dvr_psnr.resize(rs.size(), 99.0);
  }
  double c[3], rad;
  VolumeBounds(info, c, &rad);
  const double span = info.value_max - info.value_min;
  const char* presets[] = {"ct-bone", "ct-soft-tissue", "ct-vessels", "ct-lung", "grayscale", "mr-default"};
  const char* kinds[] = {"dvr", "dvr", "mip", "minip", "iso", "slice", "slab", "aligned"};
  char where[160];
  std::snprintf(where, sizeof where, "%s, brick %u, dims %ux%ux%u, spacing %g/%g/%g, orientation %d, %s",
                DTypeName(info.dtype), brick, info.dims[0], info.dims[1], info.dims[2], sp[0], sp[1], sp[2],
                orient, smooth ? "smooth" : "phantom");

  // A far view's eye in the tally: whether BuildParams moved it, and how far away it is.
  auto count_far_eye = [&](const ViewParams& v) {
    if (rs[0]->BuildParams(v).eye_shift_mm > 0)
      ++(v.camera.ortho ? tally->far_moved_orthographic : tally->far_moved_perspective);
    tally->farthest_eye_mm = std::max(tally->farthest_eye_mm, EyeDistance(v.camera));
  };

  // Renders `v` on every device, compares each with `ref` and with the first device's image,
  // and tallies the view in `fig` (a level-0 view, or a coarse one); `what` names it in a failure.
  auto run_view = [&](const ViewParams& v, const Image& ref, const ViewCheck& check, const std::string& what,
                      bool coarse, DifferentialFigures* fig) -> Status {
    bool ok = true;
    std::string detail;
    std::vector<Image> imgs(rs.size());  // imgs[0]: the first device's, the others' comparison
    for (size_t k = 0; k < rs.size(); ++k) {
      Image& img = imgs[k];
      FrameStats st;
      const Status rendered = rs[k]->RenderConverged(v, &img, &st);
      if (!rendered.ok())
        return Status::Error(opt.devices[k] + ", " + what + ", " + where + ": " + rendered.message());
      const ImageDiff d = CompareImages(img, ref);
      size_t worst = 0;
      const double value_err = ValueError(img, ref, &worst);
      if (coarse) fig->worst_coarse_psnr = std::min(fig->worst_coarse_psnr, d.psnr);
      if (span > 0) fig->worst_value_share[k] = std::max(fig->worst_value_share[k], value_err / span);
      if (!coarse && v.mode == RenderMode::kDvr)
        fig->lowest_dvr_psnr[k] = std::min(fig->lowest_dvr_psnr[k], d.psnr);
      // CUDA's texture unit rounds each texel's weight (a product of the 8-bit weights) to
      // 1/256, which moves a value by up to 1/512 of the cell's range: about 1.5/255 of the span
      // on the noisy phantom (1.67/255 measured; the CPU's software filter stays under 0.8/255):
      // twice the CPU's tolerance for the values.
      ViewCheck dev_check = check;
      if (opt.devices[k] == "cuda") dev_check.value_tolerance *= 2;
      bool pass = Passes(dev_check, st, d, value_err);
      char buf[512];
      std::snprintf(buf, sizeof buf,
                    " [%s: PSNR %.2f dB, max %.4f, %zu pixels off of %zu covered, value error %.4g (pixel %zu: "
                    "%.6g against %.6g of span %.6g), converged %d",
                    opt.devices[k].c_str(), d.psnr, d.max, d.off, d.covered, value_err, worst,
                    img.value.empty() ? 0.0 : double(img.value[worst]),
                    ref.value.empty() ? 0.0 : double(ref.value[worst]), span, int(st.converged));
      detail += buf;
      if (k > 0) {
        const ImageDiff p = CompareImages(img, imgs[0]);
        const bool par = check.iso ? p.off <= 2 + p.covered / 50 : p.rms <= 1.0 / 255;
        if (!check.iso) fig->worst_parity_rms = std::max(fig->worst_parity_rms, p.rms);
        std::snprintf(buf, sizeof buf, ", against %s RMS %.5f, %zu pixels off", opt.devices[0].c_str(), p.rms, p.off);
        detail += buf;
        pass = pass && par;
      }
      detail += "]";
      ok = ok && pass;
    }
    if (!ok) {
      ++fig->failed;
      tally->failures.push_back("seed " + std::to_string(seed) + " " + what + ", " + where + detail);
      std::string tag = "seed" + std::to_string(seed) + "_" + what.substr(0, what.find(':'));
      std::replace(tag.begin(), tag.end(), ' ', '_');
      DumpImage(tag + "_reference", ref);
      for (size_t k = 0; k < rs.size(); ++k) DumpImage(tag + "_" + opt.devices[k], imgs[k]);
    }
    return Status::Ok();
  };

  // Far views come after the others, from a generator of their own (so the views before stay
  // those of the seed): drawn as those are, then seen from far away.
  Rng gf(seed * 2246822519u + 0x165667B1u);
  for (int vi = 0; vi < opt.views + opt.far_views; ++vi) {
    const bool far = vi >= opt.views;
    Rng& r = far ? gf : g;
    ViewParams v;
    v.width = r.I(24, 56);
    v.height = r.I(24, 56);
    int kind = r.I(0, 7);
    // Aligned: orthographic along voxel axis a, pixels on the voxel centres of axes b and c
    // (which need equal spacings for square pixels).
    int a = r.I(0, 2), b = (a + 1) % 3, cc = (a + 2) % 3;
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
                         : (r.I(0, 1) ? RenderMode::kMip : RenderMode::kMinIp);
    if (kind == 6) {
      v.slab_mm = r.U(1, 20);
      v.slab_mode = SlabMode(r.I(0, 2));
    }
    const char* preset = presets[r.I(0, 5)];
    if (!GetPreset(preset, info, &v.tf)) return Status::Error(std::string("no preset ") + preset);
    v.shading = r.I(0, 3) != 0;
    v.step_factor = std::vector<double>{0.5, 0.5, 0.3, 0.7, 1.0}[r.I(0, 4)];
    v.quality = 1e4;  // level 0 everywhere: the converged image is the reference's
    v.iso_value = r.U(-300, 800);
    if (r.I(0, 1)) {
      v.has_window = true;
      v.window_center = r.U(-500, 800);
      v.window_width = r.U(100, 2000);
    }
    Camera& cam = v.camera;
    cam.ortho = r.I(0, 2) == 0;
    double dir[3];
    RandomDirection(&r, dir);
    const int place = r.I(0, 2);  // far, close, inside
    const double dist = place == 0 ? r.U(1.5, 4) * rad : place == 1 ? r.U(1.0, 1.5) * rad : r.U(0.05, 0.7) * rad;
    for (int k = 0; k < 3; ++k) {
      cam.center[k] = c[k] + r.U(-0.3, 0.3) * rad;
      cam.eye[k] = cam.center[k] + dir[k] * dist;
    }
    for (double& x : cam.up) x = r.N();
    cam.fov_deg = r.U(10, 90);
    if (cam.ortho) cam.ortho_height = r.I(0, 3) == 0 ? 0 : r.U(0.3, 2.2) * rad;
    if (r.I(0, 3) == 0) {
      const double n = r.U(0, dist), f = n + r.U(0.1, 2) * rad;
      cam.near_mm = r.I(0, 1) ? n : 0;
      cam.far_mm = r.I(0, 1) ? f : 0;
    }
    if (far) {  // the same line of sight from far away, near and far planes about the volume
      const double d = FarDistance(&r, rad);
      PutEyeAt(d, dir, r.U(0.3, 2.2) * rad, &cam);
      const double n = d - r.U(-0.5, 1.5) * rad, f = n + r.U(0.1, 2) * rad;
      if (cam.near_mm > 0) cam.near_mm = n;
      if (cam.far_mm > 0) cam.far_mm = f;
    }
    GVX_RETURN_IF_ERROR(RandomClip(&r, 0.5, 0.1, 0.5, c, rad, &v));
    if (kind == 7) {
      cam = Camera();
      cam.ortho = true;
      const int sa = r.I(0, 1) ? 1 : -1, sc = r.I(0, 1) ? 1 : -1;
      const double back = far ? FarDistance(&r, rad) : r.U(1.2, 3) * rad;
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
      v.window_width = r.U(1600, 3000);
      v.window_center = r.U(-300, 600);
    }
    if (!CheckView(v).ok()) continue;  // (an up vector along the view: rare)
    v.want_value = v.mode == RenderMode::kMip || v.mode == RenderMode::kMinIp || v.mode == RenderMode::kSlice;
    Image ref;
    RenderReference(*rs[0], dense, v, &ref);
    ViewCheck check;
    check.aligned = kind == 7;
    check.iso = v.mode == RenderMode::kIso;
    check.smooth = smooth;
    check.value_tolerance = span / 255;
    char what[256];
    std::snprintf(what, sizeof what, "%sview %d: %s %s, %ux%u %s, slab mode %d", far ? "far " : "", vi, kinds[kind],
                  preset, v.width, v.height, cam.ortho ? "ortho" : "persp", int(v.slab_mode));
    if (far) {
      count_far_eye(v);
      const size_t n = std::strlen(what);
      std::snprintf(what + n, sizeof what - n, ", eye %.4g mm away", EyeDistance(cam));
    }
    GVX_RETURN_IF_ERROR(run_view(v, ref, check, what, false, far ? &tally->far : &tally->near));
    ++(far ? tally->far : tally->near).views;
  }

  // Coarse views, from a generator of their own (so the level-0 views above stay those of the
  // seed): orthographic (or perspective from far away), so that the footprint asks for one
  // level along the whole ray.
  const uint32_t top = store->pyramid().num_levels - 1;
  if (top < 1 || opt.coarse_views + opt.far_coarse_views <= 0) return Status::Ok();
  Rng gc(seed * 2654435761u + 0x7F4A7C15u), gcf(seed * 3266489917u + 0x27D4EB2Fu);
  std::map<std::pair<uint32_t, int>, LevelReference> levels;
  const double min_sp = std::min({sp[0], sp[1], sp[2]});
  const char* coarse_kinds[] = {"dvr", "mip", "minip", "slab", "slice"};
  for (int vi = 0; vi < opt.coarse_views + opt.far_coarse_views; ++vi) {
    const bool far = vi >= opt.coarse_views;
    Rng& r = far ? gcf : gc;  // far views after the others, as above
    const uint32_t level = uint32_t(r.I(1, int(std::min(2u, top))));
    const int kind = r.I(0, 4);
    ViewParams v;
    v.width = r.I(24, 56);
    v.height = r.I(24, 56);
    v.mode = kind == 0 ? RenderMode::kDvr : kind == 1 ? RenderMode::kMip : kind == 2 ? RenderMode::kMinIp
                                                                                     : RenderMode::kSlice;
    if (kind == 3) {
      v.slab_mm = r.U(2, 12) * double(1u << level) * min_sp;
      v.slab_mode = SlabMode(r.I(0, 2));
    }
    const char* preset = presets[r.I(0, 5)];
    if (!GetPreset(preset, info, &v.tf)) return Status::Error(std::string("no preset ") + preset);
    v.shading = r.I(0, 3) != 0;
    v.step_factor = std::vector<double>{0.5, 0.7, 1.0}[r.I(0, 2)];
    v.has_window = true;
    v.window_center = r.U(-300, 600);
    v.window_width = r.U(600, 3000);
    Camera& cam = v.camera;
    cam.ortho = true;
    double dir[3];
    RandomDirection(&r, dir);
    const double dist = r.U(1.5, 3) * rad;
    for (int k = 0; k < 3; ++k) {
      cam.center[k] = c[k] + r.U(-0.2, 0.2) * rad;
      cam.eye[k] = cam.center[k] + dir[k] * dist;
    }
    for (double& x : cam.up) x = r.N();
    cam.ortho_height = r.U(0.6, 2.2) * rad;
    // Far away, half of them perspective: the field of view frames ortho_height at the centre,
    // where the footprint is then the orthographic one (and within 1.35 radii of 6 radii or
    // more, at most a quarter larger or smaller: the same level).
    if (far) {
      cam.ortho = r.I(0, 1) != 0;
      PutEyeAt(FarDistance(&r, rad), dir, cam.ortho_height, &cam);
    }
    // The pixel is 1.5 x 2^level times the smallest spacing at this quality: level `level`.
    v.quality = cam.ortho_height / v.height / (min_sp * double(1u << level) * 1.5);
    GVX_RETURN_IF_ERROR(RandomClip(&r, 0.4, 0.3, 0.3, c, rad, &v));
    if (!CheckView(v).ok()) continue;
    v.want_value = v.mode != RenderMode::kDvr;
    const BrickVariant variant = rs[0]->VariantFor(v);
    LevelReference& lr = levels[{level, int(variant)}];
    if (!lr.renderer) {
      GVX_RETURN_IF_ERROR(LoadDense(store.get(), &lr.dense, level, variant));
      for (int a = 0; a < 3; ++a)
        lr.dense.snap_last[a] = variant != BrickVariant::kMean && info.dims[a] % (1u << level) != 0;
      LevelVolume lv(info, level, &lr.dense);
      GVX_RETURN_IF_ERROR(
          TemporaryStore(lv, brick, "diff_" + std::to_string(seed) + "_l" + std::to_string(level), &lr.store));
      RendererOptions ro;
      ro.device = "cpu";
      GVX_RETURN_IF_ERROR(Renderer::Create(lr.store.get(), ro, &lr.renderer));
    }
    // The level's box reaches past the volume's where the level-0 size is not a multiple of
    // 2^level: clip it to the volume's.
    ViewParams lv_view = v;
    for (int a = 0; a < 3; ++a) {
      const double f = double(info.dims[a]) / (double(lr.dense.dims[a]) * double(1u << level));
      lv_view.clip_lo[a] = v.clip_lo[a] * f;
      lv_view.clip_hi[a] = v.clip_hi[a] * f;
    }
    Image ref;
    RenderReference(*lr.renderer, lr.dense, lv_view, &ref);
    ViewCheck check;
    check.value_tolerance = span / 255;
    char what[256];
    std::snprintf(what, sizeof what, "%scoarse view %d: level %u, %s %s, %ux%u, slab mode %d", far ? "far " : "", vi,
                  level, coarse_kinds[kind], preset, v.width, v.height, int(v.slab_mode));
    if (far) {
      count_far_eye(v);
      const size_t n = std::strlen(what);
      std::snprintf(what + n, sizeof what - n, ", %s, eye %.4g mm away", cam.ortho ? "ortho" : "persp",
                    EyeDistance(cam));
    }
    GVX_RETURN_IF_ERROR(run_view(v, ref, check, what, true, far ? &tally->far : &tally->near));
    ++(far ? tally->far : tally->near).coarse_views;
  }
  return Status::Ok();
}

}  // namespace gvx
