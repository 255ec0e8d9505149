// Phantom generator. Work per row: analytic spans for the ellipses and ellipsoids, one lerp per
// noise octave per voxel (the lattice is interpolated in y and z once per row), one hash per
// voxel for scanner noise. Roughly 10-20 ns a voxel on one core.
#include "brickstore/core/phantom.h"

#include <algorithm>
#include <cmath>
#include <cstring>

#include "brickstore/core/thread_pool.h"

namespace gvx {
namespace {

uint32_t Hash(uint32_t x) {
  x ^= x >> 16;
  x *= 0x7feb352dU;
  x ^= x >> 15;
  x *= 0x846ca68bU;
  x ^= x >> 16;
  return x;
}

inline float Unit(uint32_t h) { return float(h >> 8) * (1.0f / 16777216.0f); }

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
  auto make = [&](Noise* g, uint32_t n, double freq, uint32_t salt) {
    g->n = n;
    g->freq = freq;
    g->grid.resize(size_t(n) * n * n);
    for (size_t i = 0; i < g->grid.size(); ++i)
      g->grid[i] = Unit(Hash(uint32_t(i) * 2654435761u ^ (opt.seed + salt))) * 2.0f - 1.0f;
  };
  make(&tex_[0], 8, 4, 11);
  make(&tex_[1], 16, 16, 23);
  make(&tex_[2], 32, 64, 37);
  make(&tex_[3], 64, 256, 41);
  make(&vessel_a_, 16, 6, 101);
  make(&vessel_b_, 16, 6, 131);
  make(&vessel_c_, 32, 24, 151);
  make(&vessel_d_, 32, 24, 181);
}

float PhantomSource::Lattice(const Noise& g, int x, int y, int z) const {
  const int n = int(g.n);
  x = ((x % n) + n) % n;
  y = ((y % n) + n) % n;
  z = ((z % n) + n) % n;
  return g.grid[(size_t(z) * n + y) * n + x];
}

void PhantomSource::NoiseRow(const Noise& g, double v, double w, float* out) const {
  // v, w in [0, 1]: position of the row; the row runs along x over [0, 1).
  const double fy = v * g.freq, fz = w * g.freq;
  const int y0 = int(std::floor(fy)), z0 = int(std::floor(fz));
  const float ty = float(fy - y0), tz = float(fz - z0);
  const uint32_t dx = info_.dims[0];
  const int cells = int(std::ceil(g.freq)) + 1;
  float col[2048 + 2];
  float* c = cells + 1 <= 2050 ? col : nullptr;
  std::vector<float> heap;
  if (!c) {
    heap.resize(size_t(cells) + 1);
    c = heap.data();
  }
  for (int i = 0; i <= cells; ++i) {
    float a = Lattice(g, i, y0, z0) * (1 - ty) + Lattice(g, i, y0 + 1, z0) * ty;
    float b = Lattice(g, i, y0, z0 + 1) * (1 - ty) + Lattice(g, i, y0 + 1, z0 + 1) * ty;
    c[i] = a * (1 - tz) + b * tz;
  }
  const double step = g.freq / dx;
  for (uint32_t x = 0; x < dx; ++x) {
    double fx = (x + 0.5) * step;
    int i = int(fx);
    float t = float(fx - i);
    // smooth the interpolation weight for less grid-like texture
    t = t * t * (3 - 2 * t);
    out[x] = c[i] * (1 - t) + c[i + 1] * t;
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

  std::vector<float> n0(dx), n1(dx), n2(dx), n3(dx), va(dx), vb(dx), vc(dx), vd(dx);
  NoiseRow(tex_[0], v01, w01, n0.data());
  NoiseRow(tex_[1], v01, w01, n1.data());
  NoiseRow(tex_[2], v01, w01, n2.data());
  NoiseRow(tex_[3], v01, w01, n3.data());
  NoiseRow(vessel_a_, v01, w01, va.data());
  NoiseRow(vessel_b_, v01 + 0.37, w01 + 0.11, vb.data());
  NoiseRow(vessel_c_, v01, w01, vc.data());
  NoiseRow(vessel_d_, v01 + 0.19, w01 + 0.53, vd.data());

  // Body cross-section: an ellipse whose size breathes slowly along z.
  const double bw = 0.86 + 0.04 * std::sin(w * 3.1), bh = 0.58 + 0.03 * std::cos(w * 2.3);
  const double sternum_v = -bh;  // anterior surface
  const double lung_zone = 1.0 / (1.0 + std::exp(-(w - 0.05) * 14));  // thorax above mid
  for (uint32_t x = 0; x < dx; ++x) {
    const double u = (x + 0.5) / dx * 2 - 1;
    const double tex = 0.45 * n0[x] + 0.3 * n1[x] + 0.17 * n2[x] + 0.08 * n3[x];
    double h = -1000;  // air
    // Outside the scanner's circular field of view the image is padding, without noise.
    if (u * u + v * v > 1.0) {
      hu[x] = -3024.0f;
      continue;
    }
    const double body = (u * u) / (bw * bw) + (v * v) / (bh * bh);
    if (body < 1.0) {
      const double depth = 1.0 - std::sqrt(body);  // 0 at the skin
      h = depth < 0.012 ? 20 : (depth < 0.08 + 0.03 * n1[x] ? -100 + 20 * tex : 40 + 25 * tex);
      // Lungs: two ellipsoids in the thorax, air with parenchyma texture.
      for (int side = -1; side <= 1; side += 2) {
        const double lu = (u - side * 0.34) / 0.27, lv = (v + 0.02) / 0.36;
        const double lw = (w - 0.55 * az) / (0.55 * az + 1e-9);
        const double q = lu * lu + lv * lv + lw * lw * (lw > 0 ? 1.0 : 4.0);
        if (q < 1.0 && lung_zone > 0.5) h = -850 + 60 * tex;
      }
      // Liver (patient right = -x), below the right lung.
      {
        const double lu = (u + 0.3) / 0.38, lv = (v + 0.05) / 0.34,
                     lw = (w + 0.05 * az) / (0.28 * az + 1e-9);
        if (lu * lu + lv * lv + lw * lw < 1.0) h = 60 + 12 * tex;
      }
      // Kidneys, posterior.
      for (int side = -1; side <= 1; side += 2) {
        const double ku = (u - side * 0.28) / 0.09, kv = (v - 0.25) / 0.07,
                     kw = (w + 0.35 * az) / (0.14 * az + 1e-9);
        const double q = ku * ku + kv * kv + kw * kw;
        if (q < 1.0) h = q < 0.35 ? 20 + 10 * tex : 150 + 20 * tex;  // cortex enhances
      }
      // Vessels: intersections of two thin noise sheets make curved tubes, at two calibres.
      const double big = std::fabs(va[x]) + std::fabs(vb[x]);
      const double small = std::fabs(vc[x]) + std::fabs(vd[x]);
      if (big < 0.06) h = 250 + 80 * (0.06 - big) / 0.06;
      else if (small < 0.035 && depth > 0.06) h = std::max(h, 180 + 60 * (0.035 - small) / 0.035);
      // Aorta: anterior to the spine, slightly left.
      {
        const double au = (u - 0.06) / 0.055, av = (v - 0.18) / 0.055;
        if (au * au + av * av < 1.0) h = 320 + 15 * tex;
      }
      // Spine: a vertebral body per level (periodic in z) with cortical shell, and discs.
      {
        const double su = u / 0.09, sv = (v - 0.34) / 0.085;
        const double r = su * su + sv * sv;
        const double period = 0.11, ph = std::fmod(std::fabs(w) + 10 * period, period) / period;
        if (r < 1.0) {
          if (ph < 0.16) h = 80 + 10 * tex;  // disc
          else h = r > 0.72 ? 1100 + 150 * tex : 280 + 120 * tex;  // cortex / trabecular
        }
        // Spinous process.
        const double pu = u / 0.025, pv = (v - 0.49) / 0.07;
        if (pu * pu + pv * pv < 1.0 && ph > 0.25) h = 900 + 100 * tex;
      }
      // Ribs: arcs in the thorax, periodic in z, hollow (cortical shell).
      if (lung_zone > 0.3) {
        const double period = 0.11;
        const double ph = std::fmod(w + 10 * period + 0.02 * u, period) / period;
        const double rib_r = std::sqrt((u * u) / ((bw - 0.07) * (bw - 0.07)) +
                                       (v * v) / ((bh - 0.06) * (bh - 0.06)));
        const double radial = std::fabs(rib_r - 1.0) / 0.045, along = std::fabs(ph - 0.5) / 0.2;
        const double q = radial * radial + along * along;
        if (q < 1.0 && v > sternum_v + 0.1) h = q > 0.5 ? 1200 + 100 * tex : 350 + 80 * tex;
      }
    }
    // Scanner noise (approximately Gaussian, sigma ~ 12 HU), everywhere including air.
    const uint32_t hh = Hash(x * 73856093u ^ y * 19349663u ^ z * 83492791u ^ opt_.seed);
    const float g = Unit(hh) + Unit(Hash(hh)) + Unit(Hash(hh ^ 0x9e3779b9u)) - 1.5f;
    hu[x] = float(h) + 20.0f * g;
  }
}

Status PhantomSource::ReadSlices(uint32_t z0, uint32_t count, void* dst) {
  const uint32_t dx = info_.dims[0], dy = info_.dims[1];
  const size_t bpv = DTypeSize(info_.dtype);
  ParallelFor(0, int64_t(count) * dy, [&](int64_t r) {
    const uint32_t z = z0 + uint32_t(r / dy), y = uint32_t(r % dy);
    std::vector<float> hu(dx);
    RowHU(y, z, hu.data());
    uint8_t* row = static_cast<uint8_t*>(dst) + size_t(r) * dx * bpv;
    for (uint32_t x = 0; x < dx; ++x) {
      const float h = std::clamp(hu[x], -1024.0f, 3071.0f);
      switch (info_.dtype) {
        case DType::kUInt8:
          row[x] = uint8_t(std::lround(std::clamp((h + 1024.0f) / 8.0f, 0.0f, 255.0f)));
          break;
        case DType::kInt16: {
          int16_t s = int16_t(std::lround(h));
          std::memcpy(row + 2 * x, &s, 2);
          break;
        }
        case DType::kUInt16: {
          uint16_t s = uint16_t(std::lround(h + 1024.0f));
          std::memcpy(row + 2 * x, &s, 2);
          break;
        }
        case DType::kFloat32:
          std::memcpy(row + 4 * x, &h, 4);
          break;
      }
    }
  }, 4);
  return Status::Ok();
}

}  // namespace gvx
