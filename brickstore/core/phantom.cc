// Phantom generator. Per row: exact x-spans of the analytic shapes (ellipses and ellipsoids
// cut by the row), so each shape touches only its own voxels; noise octaves only inside the
// body span, one table lookup and one lerp per octave per voxel; scanner noise copied from a
// Gaussian table at a per-row hashed offset. Air costs one add per voxel, padding nothing.
#include "brickstore/core/phantom.h"

#include <algorithm>
#include <cmath>
#include <cstring>

#include "brickstore/core/thread_pool.h"

namespace gvx {
namespace {

constexpr int kGaussBits = 20;
constexpr float kNoiseSigmaHU = 12.0f;
constexpr float kPaddingHU = -3024.0f;

uint32_t Hash(uint32_t x) {
  x ^= x >> 16;
  x *= 0x7feb352dU;
  x ^= x >> 15;
  x *= 0x846ca68bU;
  x ^= x >> 16;
  return x;
}

inline float Unit(uint32_t h) { return float(h >> 8) * (1.0f / 16777216.0f); }

// The exact x-range [*a, *b) of voxels whose centre u satisfies ((u - cu) / ru)^2 < rem.
// A convex condition in u, so the voxels form one interval: start from the analytic bounds
// widened by a voxel and trim the ends with the exact test.
void Span(uint32_t dx, double cu, double ru, double rem, uint32_t* a, uint32_t* b) {
  *a = *b = 0;
  if (!(rem > 0)) return;
  const double half = ru * std::sqrt(rem);
  const double xa = (cu - half + 1) * 0.5 * dx - 0.5, xb = (cu + half + 1) * 0.5 * dx - 0.5;
  int64_t ia = std::max<int64_t>(0, int64_t(std::floor(xa)) - 1);
  int64_t ib = std::min<int64_t>(dx, int64_t(std::ceil(xb)) + 2);
  auto in = [&](int64_t x) {
    const double t = (((x + 0.5) / dx * 2 - 1) - cu) / ru;
    return t * t < rem;
  };
  while (ia < ib && !in(ia)) ++ia;
  while (ib > ia && !in(ib - 1)) --ib;
  *a = uint32_t(ia);
  *b = uint32_t(ib);
}

}  // namespace

PhantomSource::PhantomSource(const PhantomOptions& opt) : opt_(opt) {
  info_.dtype = opt.dtype;
  for (int a = 0; a < 3; ++a) info_.dims[a] = opt.dims[a];
  const double sp = opt.fov_mm / opt.dims[0];
  double spacing[3] = {sp, sp, sp};
  double origin[3] = {-0.5 * sp * (opt.dims[0] - 1), -0.5 * sp * (opt.dims[1] - 1),
                      -0.5 * sp * (opt.dims[2] - 1)};
  double dir[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  info_.SetGeometry(spacing, origin, dir);
  info_.modality = "CT";
  info_.description = "GVX procedural torso phantom";
  info_.source_format = "phantom";
  info_.has_window = true;
  info_.window_center = 40;
  info_.window_width = 400;
  if (opt.dtype == DType::kUInt16) {
    info_.window_center += 1024;
    info_.rescale_intercept = -1024;
  }
  if (opt.dtype == DType::kUInt8) {
    info_.window_center = (40 + 1024) / 8.0;
    info_.window_width = 400 / 8.0;
    info_.rescale_slope = 8;
    info_.rescale_intercept = -1024;
  }
  const uint32_t dx = opt.dims[0];
  u_.resize(dx);
  for (uint32_t x = 0; x < dx; ++x) u_[x] = float((x + 0.5) / dx * 2 - 1);
  auto make = [&](Noise* g, uint32_t n, double freq, uint32_t salt) {
    g->n = n;  // a power of two: lattice indices wrap with a mask
    g->freq = freq;
    g->grid.resize(size_t(n) * n * n);
    for (size_t i = 0; i < g->grid.size(); ++i)
      g->grid[i] = Unit(Hash(uint32_t(i) * 2654435761u ^ (opt.seed + salt))) * 2.0f - 1.0f;
    g->xi.resize(dx);
    g->xt.resize(dx);
    const double step = freq / dx;
    for (uint32_t x = 0; x < dx; ++x) {
      const double fx = (x + 0.5) * step;
      const int i = int(fx);
      float t = float(fx - i);
      t = t * t * (3 - 2 * t);  // smoothstep: less grid-like texture
      g->xi[x] = i;
      g->xt[x] = t;
    }
  };
  make(&tex_[0], 8, 4, 11);
  make(&tex_[1], 16, 16, 23);
  make(&tex_[2], 32, 64, 37);
  make(&tex_[3], 64, 256, 41);
  make(&vessel_a_, 16, 6, 101);
  make(&vessel_b_, 16, 6, 131);
  make(&vessel_c_, 32, 24, 151);
  make(&vessel_d_, 32, 24, 181);
  // Unit-variance noise (Irwin-Hall of four uniforms), padded by one row so that a row read
  // at any offset below 2^kGaussBits never wraps.
  gauss_.resize((size_t(1) << kGaussBits) + dx);
  for (size_t i = 0; i < gauss_.size(); ++i) {
    const uint32_t h = Hash(uint32_t(i) * 0x9e3779b1u ^ (opt.seed * 0x85ebca6bu + 7));
    const float s = Unit(h) + Unit(Hash(h)) + Unit(Hash(h ^ 0x68bc21ebu)) +
                    Unit(Hash(h + 0x02e5be93u));
    gauss_[i] = (s - 2.0f) * 1.7320508f;
  }
}

void PhantomSource::NoiseRow(const Noise& g, double v, double w, uint32_t x0, uint32_t x1,
                             float* out) const {
  if (x0 >= x1) return;
  // v, w in [0, 1]: position of the row; the row runs along x over [0, 1).
  const double fy = v * g.freq, fz = w * g.freq;
  const int y0 = int(std::floor(fy)), z0 = int(std::floor(fz));
  const float ty = float(fy - y0), tz = float(fz - z0);
  const int m = int(g.n) - 1;
  const float* r00 = &g.grid[(size_t(z0 & m) * g.n + size_t(y0 & m)) * g.n];
  const float* r01 = &g.grid[(size_t(z0 & m) * g.n + size_t((y0 + 1) & m)) * g.n];
  const float* r10 = &g.grid[(size_t((z0 + 1) & m) * g.n + size_t(y0 & m)) * g.n];
  const float* r11 = &g.grid[(size_t((z0 + 1) & m) * g.n + size_t((y0 + 1) & m)) * g.n];
  const int c0 = g.xi[x0], c1 = g.xi[x1 - 1] + 1;
  // The lattice interpolated in y and z once per row, for the cells this span needs.
  float col_stack[520];
  std::vector<float> col_heap;
  float* col = col_stack;
  if (c1 - c0 + 1 > 520) {
    col_heap.resize(size_t(c1 - c0 + 1));
    col = col_heap.data();
  }
  for (int i = c0; i <= c1; ++i) {
    const int xw = i & m;
    const float a = r00[xw] + (r01[xw] - r00[xw]) * ty;
    const float b = r10[xw] + (r11[xw] - r10[xw]) * ty;
    col[i - c0] = a + (b - a) * tz;
  }
  const int32_t* xi = g.xi.data();
  const float* xt = g.xt.data();
  for (uint32_t x = x0; x < x1; ++x) {
    const float* c = col + (xi[x] - c0);
    out[x] = c[0] + (c[1] - c[0]) * xt[x];
  }
}

void PhantomSource::RowHU(uint32_t y, uint32_t z, float* hu) const {
  const uint32_t dx = info_.dims[0], dy = info_.dims[1], dz = info_.dims[2];
  // Normalised coordinates: u in [-1, 1] across x (patient right -> left), v likewise across y
  // (anterior -> posterior), w in [-1, 1] along z (inferior -> superior). Aspect is kept by
  // scaling v and w with the physical extents relative to x.
  const double ay = double(dy) / dx, az = double(dz) / dx;
  const double v = ((y + 0.5) / dy * 2 - 1) * ay;
  const double w = ((z + 0.5) / dz * 2 - 1) * az;
  const double v01 = (y + 0.5) / dy, w01 = (z + 0.5) / dz;
  const float* u = u_.data();

  // Outside the scanner's circular field of view the image is padding, without noise.
  uint32_t f0, f1;
  Span(dx, 0, 1, 1 - v * v, &f0, &f1);
  std::fill(hu, hu + dx, kPaddingHU);
  std::fill(hu + f0, hu + f1, -1000.0f);

  // Body cross-section: an ellipse whose size breathes slowly along z.
  const double bw = 0.86 + 0.04 * std::sin(w * 3.1), bh = 0.58 + 0.03 * std::cos(w * 2.3);
  const float ibw2 = float(1 / (bw * bw)), vb2 = float(v * v / (bh * bh));
  uint32_t b0, b1;
  Span(dx, 0, bw, 1 - v * v / (bh * bh), &b0, &b1);
  b0 = std::max(b0, f0);
  b1 = std::min(b1, f1);
  if (b0 < b1) {
    thread_local std::vector<float> buf;
    buf.resize(size_t(dx) * 8);
    float* n0 = buf.data();
    float *n1 = n0 + dx, *n2 = n1 + dx, *n3 = n2 + dx;
    float *va = n3 + dx, *vb = va + dx, *vc = vb + dx, *vd = vc + dx;
    NoiseRow(tex_[0], v01, w01, b0, b1, n0);
    NoiseRow(tex_[1], v01, w01, b0, b1, n1);
    NoiseRow(tex_[2], v01, w01, b0, b1, n2);
    NoiseRow(tex_[3], v01, w01, b0, b1, n3);
    NoiseRow(vessel_a_, v01, w01, b0, b1, va);
    NoiseRow(vessel_b_, v01 + 0.37, w01 + 0.11, b0, b1, vb);
    NoiseRow(vessel_c_, v01, w01, b0, b1, vc);
    NoiseRow(vessel_d_, v01 + 0.19, w01 + 0.53, b0, b1, vd);
    auto tex = [&](uint32_t x) {
      return 0.45f * n0[x] + 0.3f * n1[x] + 0.17f * n2[x] + 0.08f * n3[x];
    };
    auto body_q = [&](uint32_t x) { return u[x] * u[x] * ibw2 + vb2; };

    // Skin, subcutaneous fat (its depth varies with noise), the muscle wall, and inside it
    // soft tissue marbled with visceral fat.
    for (uint32_t x = b0; x < b1; ++x) {
      const float q = body_q(x), t = tex(x);
      const float fat_edge = 0.92f - 0.03f * n1[x], wall = fat_edge - 0.06f;
      float h;
      if (q > 0.976f) h = 20 + 10 * t;
      else if (q > fat_edge * fat_edge) h = -100 + 20 * t;
      else if (q > wall * wall) h = 50 + 15 * t;
      else if (0.6f * n1[x] + 0.4f * n2[x] > 0.28f) h = -90 + 20 * t;
      else h = 40 + 25 * t;
      hu[x] = h;
    }
    uint32_t s0, s1;
    // Lungs: two ellipsoids in the thorax, air with parenchyma texture.
    const double lung_zone = 1.0 / (1.0 + std::exp(-(w - 0.05) * 14));  // thorax above mid
    if (lung_zone > 0.5) {
      const double lv = (v + 0.02) / 0.36, lw = (w - 0.55 * az) / (0.55 * az + 1e-9);
      for (int side = -1; side <= 1; side += 2) {
        Span(dx, side * 0.34, 0.27, 1 - lv * lv - lw * lw * (lw > 0 ? 1.0 : 4.0), &s0, &s1);
        for (uint32_t x = std::max(s0, b0); x < std::min(s1, b1); ++x)
          hu[x] = -860 + 50 * tex(x) + 40 * n3[x];
      }
    }
    // Heart, anterior between the lungs: myocardium around a contrast-filled chamber.
    {
      const double hv = (v + 0.12) / 0.2, hw = (w - 0.42 * az) / (0.17 * az + 1e-9);
      const double rem = 1 - hv * hv - hw * hw;
      Span(dx, 0.06, 0.22, rem, &s0, &s1);
      for (uint32_t x = std::max(s0, b0); x < std::min(s1, b1); ++x) {
        const float hu_ = (u[x] - 0.06f) / 0.22f, q = hu_ * hu_ + float(1 - rem);
        hu[x] = q < 0.3f ? 280 + 20 * tex(x) : 45 + 10 * tex(x);
      }
    }
    // Liver (patient right = -x), below the right lung.
    {
      const double lv = (v + 0.05) / 0.34, lw = (w + 0.05 * az) / (0.28 * az + 1e-9);
      Span(dx, -0.3, 0.38, 1 - lv * lv - lw * lw, &s0, &s1);
      for (uint32_t x = std::max(s0, b0); x < std::min(s1, b1); ++x) hu[x] = 60 + 12 * tex(x);
    }
    // Spleen, left posterior.
    {
      const double sv = (v - 0.12) / 0.12, sw = (w + 0.02 * az) / (0.14 * az + 1e-9);
      Span(dx, 0.4, 0.1, 1 - sv * sv - sw * sw, &s0, &s1);
      for (uint32_t x = std::max(s0, b0); x < std::min(s1, b1); ++x) hu[x] = 48 + 10 * tex(x);
    }
    // Kidneys, posterior: enhancing cortex around the medulla.
    for (int side = -1; side <= 1; side += 2) {
      const double kv = (v - 0.25) / 0.07, kw = (w + 0.35 * az) / (0.14 * az + 1e-9);
      const double rem = 1 - kv * kv - kw * kw;
      Span(dx, side * 0.28, 0.09, rem, &s0, &s1);
      for (uint32_t x = std::max(s0, b0); x < std::min(s1, b1); ++x) {
        const float ku = (u[x] - float(side * 0.28)) / 0.09f, q = ku * ku + float(1 - rem);
        hu[x] = q < 0.35f ? 20 + 10 * tex(x) : 150 + 20 * tex(x);
      }
    }
    // Vessels inside the muscle wall: intersections of two thin noise sheets make curved,
    // branching tubes, at two calibres (with the aorta and cava below, three).
    for (uint32_t x = b0; x < b1; ++x) {
      if (body_q(x) > 0.74f) continue;
      const float big = std::fabs(va[x]) + std::fabs(vb[x]);
      const float small = std::fabs(vc[x]) + std::fabs(vd[x]);
      if (big < 0.06f) hu[x] = 250 + 80 * (0.06f - big) / 0.06f;
      else if (small < 0.035f) hu[x] = std::max(hu[x], 180 + 60 * (0.035f - small) / 0.035f);
    }
    // Aorta, anterior to the spine and slightly left; inferior vena cava to its right.
    {
      const double av = (v - 0.18) / 0.055;
      Span(dx, 0.06, 0.055, 1 - av * av, &s0, &s1);
      for (uint32_t x = std::max(s0, b0); x < std::min(s1, b1); ++x) hu[x] = 320 + 15 * tex(x);
      const double cv = (v - 0.16) / 0.05;
      Span(dx, -0.07, 0.05, 1 - cv * cv, &s0, &s1);
      for (uint32_t x = std::max(s0, b0); x < std::min(s1, b1); ++x) hu[x] = 170 + 15 * tex(x);
    }
    // Spine: a vertebral body per level (periodic in z) with a cortical shell around a
    // trabecular core, discs between, and a spinous process behind.
    {
      const double period = 0.11, ph = std::fmod(std::fabs(w) + 10 * period, period) / period;
      const double sv = (v - 0.34) / 0.085;
      Span(dx, 0, 0.09, 1 - sv * sv, &s0, &s1);
      for (uint32_t x = std::max(s0, b0); x < std::min(s1, b1); ++x) {
        const float su = u[x] / 0.09f, r = su * su + float(sv * sv);
        if (ph < 0.16) hu[x] = 80 + 10 * tex(x);
        else if (r > 0.72f) hu[x] = 1100 + 150 * tex(x);
        else hu[x] = 260 + 160 * n3[x] + 80 * n2[x];
      }
      if (ph > 0.25) {
        const double pv = (v - 0.49) / 0.07;
        Span(dx, 0, 0.025, 1 - pv * pv, &s0, &s1);
        for (uint32_t x = std::max(s0, b0); x < std::min(s1, b1); ++x)
          hu[x] = 900 + 100 * tex(x);
      }
    }
    // Ribs: arcs in the thorax, periodic in z, hollow (cortical shell). The ring between two
    // ellipses cuts the row in up to two intervals.
    if (lung_zone > 0.3 && v > -bh + 0.1) {
      const double period = 0.11, ra = bw - 0.07, rb = bh - 0.06;
      const double vr = v * v / (rb * rb);
      uint32_t o0, o1, i0, i1;
      Span(dx, 0, ra, 1.045 * 1.045 - vr, &o0, &o1);
      Span(dx, 0, ra, 0.955 * 0.955 - vr, &i0, &i1);
      if (i0 >= i1) i0 = i1 = o1;
      const uint32_t seg[2][2] = {{o0, i0}, {i1, o1}};
      for (const auto& sg : seg) {
        for (uint32_t x = std::max(sg[0], b0); x < std::min(sg[1], b1); ++x) {
          const double ux = u[x];
          const double ph = std::fmod(w + 10 * period + 0.02 * ux, period) / period;
          const double rib_r = std::sqrt(ux * ux / (ra * ra) + vr);
          const double radial = std::fabs(rib_r - 1.0) / 0.045,
                       along = std::fabs(ph - 0.5) / 0.2;
          const double q = radial * radial + along * along;
          if (q < 1.0) hu[x] = float(q > 0.5 ? 1200 + 100 * tex(x) : 350 + 80 * tex(x));
        }
      }
    }
  }
  // Scanner noise (unit Gaussian table at a per-row offset), everywhere inside the FOV.
  const uint32_t off =
      Hash(y * 0x9e3779b1u ^ Hash(z * 0x85ebca6bu ^ opt_.seed)) & ((1u << kGaussBits) - 1);
  const float* gn = gauss_.data() + off;
  for (uint32_t x = f0; x < f1; ++x) hu[x] += kNoiseSigmaHU * gn[x];
}

Status PhantomSource::ReadSlices(uint32_t z0, uint32_t count, void* dst) {
  const uint32_t dx = info_.dims[0], dy = info_.dims[1];
  const size_t bpv = DTypeSize(info_.dtype);
  ParallelFor(0, int64_t(count) * dy, [&](int64_t r) {
    const uint32_t z = z0 + uint32_t(r / dy), y = uint32_t(r % dy);
    thread_local std::vector<float> hu;
    hu.resize(dx);
    RowHU(y, z, hu.data());
    uint8_t* row = static_cast<uint8_t*>(dst) + size_t(r) * dx * bpv;
    // Clamp to the 12-bit CT range and round half up (values are offset to be positive
    // before truncation).
    switch (info_.dtype) {
      case DType::kUInt8:
        for (uint32_t x = 0; x < dx; ++x) {
          const float h = std::clamp(hu[x], -1024.0f, 3071.0f);
          row[x] = uint8_t(std::min(255, int((h + 1024.0f) * 0.125f + 0.5f)));
        }
        break;
      case DType::kInt16: {
        int16_t* out = reinterpret_cast<int16_t*>(row);
        for (uint32_t x = 0; x < dx; ++x) {
          const float h = std::clamp(hu[x], -1024.0f, 3071.0f);
          out[x] = int16_t(int(h + 1024.5f) - 1024);
        }
        break;
      }
      case DType::kUInt16: {
        uint16_t* out = reinterpret_cast<uint16_t*>(row);
        for (uint32_t x = 0; x < dx; ++x) {
          const float h = std::clamp(hu[x], -1024.0f, 3071.0f);
          out[x] = uint16_t(int(h + 1024.5f));
        }
        break;
      }
      case DType::kFloat32:
        for (uint32_t x = 0; x < dx; ++x) {
          const float h = std::clamp(hu[x], -1024.0f, 3071.0f);
          std::memcpy(row + 4 * x, &h, 4);
        }
        break;
    }
  }, 4);
  return Status::Ok();
}

}  // namespace gvx
