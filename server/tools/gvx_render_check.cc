// gvx-render-check [--quick] [--size N] [--dtype uint16|int16|uint8|float32]
// gvx-render-check --differential FIRST:COUNT
// Correctness of the render core without a test framework (so it also runs on the GPU machine):
// renders a generated phantom store converged on every back end present and compares
//   - DVR against the double-precision reference renderer (PSNR >= 40 dB),
//   - DVR with an oblique clip plane and a clip box, and with the camera's near and far planes;
//   - MIP and MinIP on voxel-aligned orthographic views against the reference (max error
//     <= 1/255),
//   - iso and slice against the reference (PSNR),
//   - a DVR and an iso scene again on the same phantom stored with aprons of 2 voxels,
//   - CUDA against CPU on the same scenes (RMS <= 1/255), when CUDA is present,
//   - streaming under a small node pool and brick cache (tile eviction, variant switches)
//     against fresh renderers with room for everything, on every back end;
//   - one renderer through images that grow and shrink, against fresh renderers.
// Prints a table; exits 1 if any check fails.
// --differential runs the randomized differential check (server/core/differential.h) over seeds
// FIRST..FIRST+COUNT-1 instead, on every back end present (CUDA against the reference and
// against the CPU on random views): a line per failed view and a summary per run, of the views
// with the eye near and of those with it far away.

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>
#include <vector>

#include "brickstore/core/phantom.h"
#include "server/core/backend.h"
#include "server/core/differential.h"
#include "server/core/reference.h"
#include "server/core/renderer.h"
#include "server/core/sampler.h"
#include "server/core/test_views.h"

namespace {

struct Diff {
  double rms = 0, max = 0, psnr = 0;
  double far_fraction = 0;  // fraction of pixels with a channel off by more than 2/255
};

// gvx::CompareImages's figures, with the pixels off as a fraction.
Diff Compare(const gvx::Image& a, const gvx::Image& b) {
  const gvx::ImageDiff c = gvx::CompareImages(a, b);
  Diff d;
  d.rms = c.rms;
  d.max = c.max;
  d.psnr = c.psnr;
  d.far_fraction = a.rgba.empty() ? 0 : double(c.off) / a.rgba.size();
  return d;
}

struct Scene {
  std::string name;
  gvx::ViewParams view;
  double psnr_min = 40;      // against the reference
  double max_err = -1;       // if >= 0: max abs error bound against the reference
  // First-hit surfaces: a grazing ray whose largest sample is within rounding of the iso value
  // hits on one device and misses on the other, flipping that pixel whole; parity is then
  // judged by the share of such pixels (<= 0.1%), not by RMS.
  bool parity_by_pixels = false;
  // The store the scene renders and its level 0 for the reference (main's phantom when null).
  gvx::StoreBrickSource* store = nullptr;
  const gvx::DenseVolume* dense = nullptr;
};

// With GVX_PROBE_DUMP=FILE set, every texture probe is appended to FILE for analysis away from
// the GPU: per probe a 16-byte tag, the format's bytes per texel, dims[3], the point count n
// (uint32 each), the texels, then n xyz points and n results (float32).
void DumpProbe(const char* tag, gvx::PoolFormat format, const uint32_t dims[3], const void* texels,
               const std::vector<float>& xyz, const std::vector<float>& hw) {
  const char* path = std::getenv("GVX_PROBE_DUMP");
  if (!path || !*path) return;
  FILE* f = std::fopen(path, "ab");
  if (!f) {
    std::fprintf(stderr, "GVX_PROBE_DUMP: cannot write %s: %s\n", path, std::strerror(errno));
    return;
  }
  char name[16] = {};
  std::strncpy(name, tag, sizeof name - 1);
  const uint32_t head[5] = {gvx::PoolFormatBytes(format), dims[0], dims[1], dims[2], uint32_t(hw.size())};
  std::fwrite(name, 1, sizeof name, f);
  std::fwrite(head, sizeof head, 1, f);
  std::fwrite(texels, head[0], size_t(dims[0]) * dims[1] * dims[2], f);
  std::fwrite(xyz.data(), sizeof(float), xyz.size(), f);
  std::fwrite(hw.data(), sizeof(float), hw.size(), f);
  std::fclose(f);
}

// A model of the texture unit's trilinear filter for a uint16 3D texture read as normalised
// float, fitted to the probes below on an H100 and bit-exact there for every point inside the
// texture (the edges clamp). The fractions along x, y and z become 8-bit weights a, b and c
// (round half up of 256 f). The cell's total weight, 256, is split along z exactly into
// 256 - c and c. Each z plane's share V is split along x: the upper texel gets
// round-half-up(V a / 256), the lower the rest. Each of those shares v is split along y: under
// the lower x texel the lower y texel gets round-half-up(v (256 - b) / 256), under the upper x
// texel the upper y texel gets round-half-up(v b / 256), the other one the rest. The eight
// integer weights sum to 256; the result is round-half-up(sum(weight x texel) / 256), on the
// texel grid. So it is not three lerps with the 8-bit weights: each texel's weight is a product
// of them rounded to 1/256, which moves a value by up to about 1/512 of the cell's texel range
// (140/65535 on random texels), where the CPU's nested lerps move only the sample position.
// t[z][y][x] are the cell's texels; returns the filtered value in texel units.
int64_t TextureUnitModelU16(const uint16_t t[2][2][2], int64_t a, int64_t b, int64_t c) {
  auto rhu = [](int64_t num) { return (2 * num + 256) / 512; };  // round half up of num / 256
  int64_t sum = 0;
  for (int z = 0; z < 2; ++z) {
    const int64_t V = z ? c : 256 - c;
    const int64_t vx[2] = {V - rhu(V * a), rhu(V * a)};
    for (int x = 0; x < 2; ++x) {
      int64_t lo, hi;
      if (x == 0) { lo = rhu(vx[0] * (256 - b)); hi = vx[0] - lo; }
      else { hi = rhu(vx[1] * b); lo = vx[1] - hi; }
      sum += lo * t[z][0][x] + hi * t[z][1][x];
    }
  }
  return (2 * sum + 256) / 512;
}

// Texels of the cell at (i, j, k) of a uint16 texture of dims d (x fastest), for the model above.
void CellTexels(const uint16_t* tex, const uint32_t d[3], const int i[3], uint16_t t[2][2][2]) {
  for (int z = 0; z < 2; ++z)
    for (int y = 0; y < 2; ++y)
      for (int x = 0; x < 2; ++x) t[z][y][x] = tex[(size_t(i[2] + z) * d[1] + (i[1] + y)) * d[0] + (i[0] + x)];
}

// How many of the probe's points inside the texture the model gives exactly; *inside: how many
// points were inside (texel centres 0.5 .. n - 0.5 on every axis).
size_t ModelExact(const uint16_t* tex, const uint32_t d[3], const std::vector<float>& xyz,
                  const std::vector<float>& hw, size_t* inside) {
  size_t exact = 0;
  *inside = 0;
  for (size_t p = 0; p < hw.size(); ++p) {
    int i[3], w[3];
    bool in = true;
    for (int a = 0; a < 3; ++a) {
      const float f = xyz[3 * p + a] - 0.5f;
      in = in && f >= 0 && f < float(d[a] - 1);
      const int q = int(std::floor(f * 256.0f + 0.5f));
      i[a] = q >> 8;
      w[a] = q & 255;
      in = in && i[a] <= int(d[a]) - 2;
    }
    if (!in) continue;
    ++*inside;
    uint16_t t[2][2][2];
    CellTexels(tex, d, i, t);
    exact += double(TextureUnitModelU16(t, w[0], w[1], w[2])) == std::round(double(hw[p]) * 65535.0);
  }
  return exact;
}

// The texture unit against software filters, point by point on random uint16 texels: the CPU
// sampler (8-bit weights by one rounding) and variants (truncated weights, exact weights, the
// (1-w)a + wb blend instead of a + w(b-a)). Printed for diagnosis; it fails nothing.
void ProbeTextureUnit() {
  const uint32_t n = 8;
  std::vector<uint16_t> texels(n * n * n);
  uint32_t seed = 12345;
  auto rnd = [&]() { seed = seed * 1664525u + 1013904223u; return seed; };
  for (uint16_t& t : texels) t = uint16_t(rnd() >> 16);
  std::vector<float> xyz;
  for (int i = 0; i < 200000; ++i)
    for (int a = 0; a < 3; ++a) {
      // Half the points on 1/512 steps (where weight rounding decides), half anywhere.
      const float u = (rnd() >> 8) * (1.0f / 16777216.0f) * float(n);
      xyz.push_back(i % 2 ? std::floor(u * 512.0f) / 512.0f : u);
    }
  std::vector<float> hw;
  std::string err;
  const uint32_t dims[3] = {n, n, n};
  if (!gvx::ProbeTexture(gvx::PoolFormat::kU16, dims, texels.data(), xyz, &hw, &err)) {
    std::printf("texture probe: %s\n", err.c_str());
    return;
  }
  DumpProbe("unit", gvx::PoolFormat::kU16, dims, texels.data(), xyz, hw);
  auto texel = [&](int x, int y, int z) {
    auto c = [&](int v) { return v < 0 ? 0 : (v >= int(n) ? int(n) - 1 : v); };
    return texels[(size_t(c(z)) * n + c(y)) * n + c(x)] * (1.0f / 65535.0f);
  };
  struct Variant { const char* name; int weights; bool blend; };  // weights: 0 round, 1 trunc, 2 exact
  const Variant variants[] = {{"round, a+w(b-a)", 0, false}, {"round, (1-w)a+wb", 0, true},
                              {"trunc, a+w(b-a)", 1, false}, {"trunc, (1-w)a+wb", 1, true},
                              {"exact, a+w(b-a)", 2, false}};
  std::printf("\ntexture unit vs software filters (uint16, %zu points)\n", hw.size());
  std::printf("%-20s %12s %16s\n", "software filter", "bit-exact %", "max |d| x65535");
  for (const Variant& v : variants) {
    size_t exact = 0;
    double maxd = 0;
    for (size_t i = 0; i < hw.size(); ++i) {
      int c[3];
      float w[3];
      for (int a = 0; a < 3; ++a) {
        const float f = xyz[3 * i + a] - 0.5f;
        if (v.weights == 2) {
          const float fl = std::floor(f);
          c[a] = int(fl);
          w[a] = f - fl;
        } else {
          const float s = f * 256.0f;
          const int q = v.weights == 0 ? int(std::floor(s + 0.5f)) : int(std::floor(s));
          c[a] = q >> 8;  // arithmetic shift: floor for negatives
          w[a] = float(q & 255) * (1.0f / 256.0f);
        }
      }
      auto mix = [&](float a, float b, float t) { return v.blend ? (1 - t) * a + t * b : a + t * (b - a); };
      float s[2][2];
      for (int z = 0; z < 2; ++z)
        for (int y = 0; y < 2; ++y)
          s[z][y] = mix(texel(c[0], c[1] + y, c[2] + z), texel(c[0] + 1, c[1] + y, c[2] + z), w[0]);
      const float r = mix(mix(s[0][0], s[0][1], w[1]), mix(s[1][0], s[1][1], w[1]), w[2]);
      exact += r == hw[i];
      maxd = std::fmax(maxd, std::fabs(double(r) - hw[i]) * 65535.0);
    }
    std::printf("%-20s %12.3f %16.4f\n", v.name, 100.0 * exact / hw.size(), maxd);
  }
  // The CPU sampler itself (slot 0 of a one-slot pool).
  gvx::BrickPoolView pool{};
  pool.host = texels.data();
  pool.side = n;
  pool.format = gvx::PoolFormat::kU16;
  size_t exact = 0;
  double maxd = 0;
  for (size_t i = 0; i < hw.size(); ++i) {
    const float r = gvx::SampleAtlas(pool, 0, xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]);
    exact += r == hw[i];
    maxd = std::fmax(maxd, std::fabs(double(r) - hw[i]) * 65535.0);
  }
  std::printf("%-20s %12.3f %16.4f\n", "gvx CPU sampler", 100.0 * exact / hw.size(), maxd);
  size_t inside = 0;
  const size_t model = ModelExact(texels.data(), dims, xyz, hw, &inside);
  std::printf("model of the unit (TextureUnitModelU16): bit-exact at %zu of the %zu points inside (%.3f%%)\n\n",
              model, inside, inside ? 100.0 * model / inside : 0.0);
}


// Probes a row of 4096 texels of `format` along `axis` (2 texels across the others) that
// alternate between lo (even texels) and hi (odd ones), at per_cell positions of the cell that
// starts at each of `bases` (texel centres, so a whole cell from an even texel to the next);
// the other axes sit on a texel centre. *hw: the values, base by base.
bool ProbeAlternatingRow(gvx::PoolFormat format, int axis, double lo, double hi, const std::vector<float>& bases,
                         int per_cell, std::vector<float>* hw) {
  uint32_t dims[3] = {2, 2, 2};
  dims[axis] = 4096;
  const uint32_t bpv = gvx::PoolFormatBytes(format);
  std::vector<uint8_t> texels(size_t(dims[0]) * dims[1] * dims[2] * bpv);
  for (uint32_t z = 0; z < dims[2]; ++z)
    for (uint32_t y = 0; y < dims[1]; ++y)
      for (uint32_t x = 0; x < dims[0]; ++x) {
        const size_t i = (size_t(z) * dims[1] + y) * dims[0] + x;
        const double v = (axis == 0 ? x : axis == 1 ? y : z) % 2 ? hi : lo;
        if (format == gvx::PoolFormat::kU16) reinterpret_cast<uint16_t*>(texels.data())[i] = uint16_t(v);
        else if (format == gvx::PoolFormat::kU8) texels[i] = uint8_t(v);
        else reinterpret_cast<float*>(texels.data())[i] = float(v);
      }
  std::vector<float> xyz;
  for (float b : bases)
    for (int k = 0; k < per_cell; ++k)
      for (int a = 0; a < 3; ++a) xyz.push_back(a == axis ? b + float(k) / float(per_cell) : 0.5f);
  std::string err;
  if (!gvx::ProbeTexture(format, dims, texels.data(), xyz, hw, &err)) {
    std::printf("texture probe: %s\n", err.c_str());
    return false;
  }
  DumpProbe(axis == 0 ? "row x" : axis == 1 ? "row y" : "row z", format, dims, texels.data(), xyz, *hw);
  return true;
}

// The texture unit's filter along x, measured: rows alternating between 0 and the format's
// maximum give the weight it applies at each position of a cell (2048 positions per cell, at
// cells from the start to the far end of a 4096-texel row, in case a coordinate far from the
// origin kept fewer fraction bits); rows of neighbouring values (1000 and 1001, 30000 and
// 30001) show the precision of the blend itself. Printed for diagnosis; it fails nothing.
void ProbeTextureWeights() {
  const int per_cell = 2048;
  const std::vector<float> bases = {0.5f, 2.5f, 64.5f, 512.5f, 1024.5f, 2048.5f, 4000.5f};
  struct Row { gvx::PoolFormat format; uint32_t lo, hi; const char* name; };
  const Row rows[] = {{gvx::PoolFormat::kU16, 0, 65535, "u16 0/65535"},
                      {gvx::PoolFormat::kU16, 1000, 1001, "u16 1000/1001"},
                      {gvx::PoolFormat::kU16, 30000, 30001, "u16 30000/30001"},
                      {gvx::PoolFormat::kU8, 0, 255, "u8 0/255"},
                      {gvx::PoolFormat::kF32, 0, 1, "f32 0/1"}};
  std::printf("\ntexture unit weights along x (%d positions per cell; w = (value - lo) / (hi - lo))\n",
              per_cell);
  std::printf("%-16s %8s %9s %12s %12s %12s %10s %s\n", "row", "cell at", "distinct", "max|w-rnd|",
              "max|w-trunc|", "max|w-exact|", "w*256 int", "first steps (position of each new w, x256)");
  for (const Row& row : rows) {
    std::vector<float> hw;
    if (!ProbeAlternatingRow(row.format, 0, row.lo, row.hi, bases, per_cell, &hw)) return;
    const double scale = row.format == gvx::PoolFormat::kU16 ? 65535.0 : row.format == gvx::PoolFormat::kU8 ? 255.0 : 1.0;
    for (size_t bi = 0; bi < bases.size(); ++bi) {
      double mr = 0, mt = 0, me = 0;
      size_t distinct = 0, integral = 0;
      double last = -1;
      std::string steps;
      int shown = 0;
      for (int k = 0; k < per_cell; ++k) {
        const double v = hw[bi * per_cell + size_t(k)] * scale;
        const double w = (v - row.lo) / double(row.hi - row.lo);  // every base is an even texel
        const double f = double(k) / per_cell;
        mr = std::fmax(mr, std::fabs(w - std::floor(f * 256 + 0.5) / 256));
        mt = std::fmax(mt, std::fabs(w - std::floor(f * 256) / 256));
        me = std::fmax(me, std::fabs(w - f));
        const double q = w * 256;
        integral += std::fabs(q - std::round(q)) < 1e-4;
        if (w != last) {
          ++distinct;
          if (shown < 6) {
            char buf[48];
            std::snprintf(buf, sizeof buf, " %.3f->%.4f", f * 256, q);
            steps += buf;
            ++shown;
          }
          last = w;
        }
      }
      std::printf("%-16s %8.1f %9zu %12.6f %12.6f %12.6f %9.1f%% %s\n", row.name, bases[bi], distinct, mr, mt,
                  me, 100.0 * integral / per_cell, steps.c_str());
    }
  }
}

// The weights along each axis (uint16 rows alternating 0 and 65535, near the origin and at
// texel 2048), and how two or three axes combine: random texels in a 2x2x2 cell, at positions
// whose weight per axis the rows gave, against float lerps with those weights (axes not probed
// sit on a texel centre). Printed for diagnosis; it fails nothing.
void ProbeTextureAxes() {
  const int per_cell = 2048;
  std::vector<float> w[3];
  for (int axis = 0; axis < 3; ++axis) {
    std::vector<float> hw;
    if (!ProbeAlternatingRow(gvx::PoolFormat::kU16, axis, 0, 65535, {0.5f, 2048.5f}, per_cell, &hw)) return;
    double mr = 0, far = 0;
    for (int k = 0; k < per_cell; ++k) {
      const double f = double(k) / per_cell, v = hw[size_t(k)], v2 = hw[size_t(per_cell + k)];
      mr = std::fmax(mr, std::fabs(v - std::floor(f * 256 + 0.5) / 256));
      far = std::fmax(far, std::fabs(v2 - v));
      w[axis].push_back(float(v));
    }
    std::printf("texture unit weights along %c: max |w - round(256 f)/256| %.6f; at texel 2048 against 0: max %.6f\n",
                "xyz"[axis], mr, far);
  }
  std::vector<uint16_t> cube(8 * 8 * 8);
  uint32_t seed = 4242;
  auto rnd = [&]() { seed = seed * 1664525u + 1013904223u; return seed; };
  for (uint16_t& t : cube) t = uint16_t(rnd() >> 16);
  const uint32_t cd[3] = {8, 8, 8};
  auto T = [&](int x, int y, int z) { return float(cube[(size_t(z) * 8 + y) * 8 + x] / 65535.0); };
  const char* names[] = {"x+y", "x+z", "y+z", "x+y+z"};
  const int masks[] = {3, 5, 6, 7};
  for (int c = 0; c < 4; ++c) {
    std::vector<float> xyz;
    std::vector<int> ks;
    for (int i = 0; i < 50000; ++i)
      for (int a = 0; a < 3; ++a) {
        const int k = (masks[c] >> a) & 1 ? int(rnd() % uint32_t(per_cell)) : 0;
        ks.push_back(k);
        xyz.push_back(3.5f + float(k) / per_cell);
      }
    std::vector<float> hw;
    std::string err;
    if (!gvx::ProbeTexture(gvx::PoolFormat::kU16, cd, cube.data(), xyz, &hw, &err)) return;
    DumpProbe(names[c], gvx::PoolFormat::kU16, cd, cube.data(), xyz, hw);
    size_t exact = 0;
    double maxd = 0, sumd = 0;
    for (size_t i = 0; i < hw.size(); ++i) {
      const float wx = w[0][size_t(ks[3 * i])], wy = w[1][size_t(ks[3 * i + 1])], wz = w[2][size_t(ks[3 * i + 2])];
      auto lerp = [](float a, float b, float t) { return a + t * (b - a); };
      const float f = lerp(lerp(lerp(T(3, 3, 3), T(4, 3, 3), wx), lerp(T(3, 4, 3), T(4, 4, 3), wx), wy),
                           lerp(lerp(T(3, 3, 4), T(4, 3, 4), wx), lerp(T(3, 4, 4), T(4, 4, 4), wx), wy), wz);
      exact += std::fabs(f - hw[i]) * 65535.0 < 0.5;
      const double d = std::fabs(double(f) - hw[i]) * 65535.0;
      maxd = std::fmax(maxd, d);
      sumd += d;
    }
    size_t inside = 0;
    const size_t model = ModelExact(cube.data(), cd, xyz, hw, &inside);
    std::printf("combination %-6s (%zu points): within 0.5/65535 of float lerps with the measured weights %.2f%%, "
                "mean |d| %.3f, max %.3f /65535; the model bit-exact %.3f%%\n",
                names[c], hw.size(), 100.0 * exact / hw.size(), sumd / hw.size(), maxd,
                inside ? 100.0 * model / inside : 0.0);
  }
  // The same model on a texture shaped like the CUDA atlas (not a power of two on any axis) and
  // holding a smooth, low-contrast field shifted as the atlas stores it (a 12-bit CT's soft
  // tissue, 4 bits up), at random points and at their gradient taps (+-0.5 along each axis)
  // across the whole texture: the DVR gradient's case.
  const uint32_t ad[3] = {102, 68, 170};
  std::vector<uint16_t> atlas(size_t(ad[0]) * ad[1] * ad[2]);
  for (uint32_t z = 0; z < ad[2]; ++z)
    for (uint32_t y = 0; y < ad[1]; ++y)
      for (uint32_t x = 0; x < ad[0]; ++x)
        atlas[(size_t(z) * ad[1] + y) * ad[0] + x] =
            uint16_t((1064 + int(3 * std::sin(0.11 * x + 0.07 * y) + 2 * std::cos(0.05 * z))) << 4);
  std::vector<float> xyz;
  for (int i = 0; i < 50000; ++i) {
    float c[3];
    for (int a = 0; a < 3; ++a) c[a] = 1.0f + float(rnd() >> 8) * (1.0f / 16777216.0f) * float(ad[a] - 2);
    for (int t = 0; t < 7; ++t)
      for (int a = 0; a < 3; ++a) xyz.push_back(c[a] + (t > 0 && (t - 1) / 2 == a ? (t % 2 ? 0.5f : -0.5f) : 0.0f));
  }
  std::vector<float> hw;
  std::string err;
  if (!gvx::ProbeTexture(gvx::PoolFormat::kU16, ad, atlas.data(), xyz, &hw, &err)) return;
  DumpProbe("atlas", gvx::PoolFormat::kU16, ad, atlas.data(), xyz, hw);
  size_t inside = 0;
  const size_t model = ModelExact(atlas.data(), ad, xyz, hw, &inside);
  std::printf("smooth field in a %ux%ux%u texture, points and gradient taps (%zu): the model bit-exact %.3f%%\n\n",
              ad[0], ad[1], ad[2], hw.size(), inside ? 100.0 * model / inside : 0.0);
}

// The phantom pre-filtered into a store with bricks of `brick` (aprons of `apron`), opened; the
// file is removed at once (the reader keeps its descriptor).
gvx::Status PhantomStore(const gvx::PhantomOptions& po, uint32_t brick, const char* tag,
                         std::unique_ptr<gvx::StoreBrickSource>* out, uint32_t apron = 1) {
  gvx::PhantomSource phantom(po);
  return gvx::TemporaryStore(phantom, brick, std::string("render_check_") + tag, out, apron);
}

// The corner views of node_pool_test (test_views.h), 64 x 64 pixels, with a window for MIP and
// MinIP.
gvx::ViewParams Corner(const gvx::VolumeInfo& info, double side, gvx::RenderMode mode) {
  gvx::ViewParams v = gvx::CornerView(info, side, mode, 64);
  if (mode != gvx::RenderMode::kDvr) {
    v.has_window = true;
    v.window_center = mode == gvx::RenderMode::kMip ? 500 : -300;
    v.window_width = 1600;
  }
  return v;
}

struct Run {
  bool converged = false;
  gvx::Image img;
  uint32_t tiles = 0, max_tiles = 0;
  uint64_t uploaded = 0, flushed = 0;
  int frames = 0;
};

bool Converge(gvx::Renderer* r, const gvx::ViewParams& v, Run* out) {
  *out = Run();
  gvx::FrameStats st;
  for (; out->frames < 300 && !st.converged; ++out->frames) {
    if (!r->RenderFrame(v, &out->img, &st).ok()) return false;
    out->max_tiles = std::max(out->max_tiles, st.tiles_live);
    out->uploaded += st.uploaded;
    out->flushed += st.flushed;
  }
  out->converged = st.converged;
  out->tiles = st.tiles_live;
  return true;
}

std::unique_ptr<gvx::Renderer> MakeRenderer(gvx::BrickSource* src, const std::string& dev,
                                            double cache_gb, uint32_t tiles) {
  gvx::RendererOptions o;
  o.device = dev;
  o.cache_gb = cache_gb;
  o.node_capacity = tiles ? 1 + 8 * tiles : 0;
  std::unique_ptr<gvx::Renderer> r;
  if (!gvx::Renderer::Create(src, o, &r).ok()) return nullptr;
  return r;
}

// Streaming under pressure, on every back end: a node pool of a few tiles more than one view's
// tree and a brick cache of a little more than one view's bricks (the LRU takes bricks back as it
// goes), or one that holds every brick (the renderer must release the oldest slots itself,
// Backend::Release, before their tiles can go); views A, B, A, B and the modes
// DVR, MIP, DVR, MinIP (variant switches with a small pool) must each converge to the image of a
// fresh renderer with room for everything on the same device (RMS <= 1/255; "bit-equal" says
// whether it is identical), never hold more tiles than the pool has, and evict tiles on the way.
// CUDA's sequence images are compared with the CPU's (RMS <= 1/255).
bool PressureChecks(gvx::BrickSource* src, const std::vector<std::string>& devices) {
  const gvx::VolumeInfo& info = src->info();
  struct Step { double side; gvx::RenderMode mode; const char* name; };
  const Step seq[] = {{-1, gvx::RenderMode::kDvr, "A dvr"}, {+1, gvx::RenderMode::kDvr, "B dvr"},
                      {-1, gvx::RenderMode::kDvr, "A dvr"}, {+1, gvx::RenderMode::kDvr, "B dvr"},
                      {-1, gvx::RenderMode::kMip, "A mip"}, {-1, gvx::RenderMode::kDvr, "A dvr"},
                      {-1, gvx::RenderMode::kMinIp, "A minip"}, {+1, gvx::RenderMode::kMip, "B mip"}};
  const size_t n = sizeof seq / sizeof seq[0];
  bool ok = true;
  std::vector<gvx::Image> cpu_imgs(2 * n);
  std::printf("\n%-22s %-6s %8s %6s %10s %9s %7s %s\n", "pressure step", "device", "frames", "tiles",
              "vs fresh", "bit-equal", "status", "vs cpu RMS");
  for (const std::string& dev : devices) {
    std::vector<Run> fresh(n);
    uint64_t most_up = 0;
    uint32_t most_tiles = 0;
    for (size_t k = 0; k < n; ++k) {
      std::unique_ptr<gvx::Renderer> r = MakeRenderer(src, dev, 1.0, 0);
      if (!r || !Converge(r.get(), Corner(info, seq[k].side, seq[k].mode), &fresh[k]) ||
          !fresh[k].converged) {
        std::printf("%-22s %-6s fresh render failed\n", seq[k].name, dev.c_str());
        return false;
      }
      most_up = std::max(most_up, fresh[k].uploaded);
      most_tiles = std::max(most_tiles, fresh[k].tiles);
    }
    const double small_gb = (1.3 * double(most_up) + 8) * src->brick_bytes() / double(1ull << 30);
    const double all_gb = 3.0 * double(src->pyramid().total_bricks) * src->brick_bytes() / double(1ull << 30);
    for (int c = 0; c < 2; ++c) {
      const double gb = c == 0 ? small_gb : all_gb;
      std::unique_ptr<gvx::Renderer> r = MakeRenderer(src, dev, gb, most_tiles + 3);
      if (!r) return false;
      uint32_t worst_tiles = 0;
      uint64_t flushed = 0;
      for (size_t k = 0; k < n; ++k) {
        Run got;
        if (!Converge(r.get(), Corner(info, seq[k].side, seq[k].mode), &got)) return false;
        worst_tiles = std::max(worst_tiles, got.max_tiles);
        flushed += got.flushed;
        const Diff d = Compare(got.img, fresh[k].img);
        bool pass = got.converged && got.max_tiles <= r->tile_capacity() && d.rms <= 1.0 / 255;
        std::string parity = "-";
        if (dev == "cpu") cpu_imgs[c * n + k] = got.img;
        else {
          const Diff p = Compare(got.img, cpu_imgs[c * n + k]);
          const bool par = p.rms <= 1.0 / 255;
          char buf[64];
          std::snprintf(buf, sizeof buf, "%.5f (%s)", p.rms, par ? "ok" : "FAIL");
          parity = buf;
          pass = pass && par;
        }
        ok = ok && pass;
        char name[48];
        std::snprintf(name, sizeof name, "%s, %s cache", seq[k].name, c == 0 ? "view" : "all");
        std::printf("%-22s %-6s %8d %6u %10.5f %9s %7s %s\n", name, dev.c_str(), got.frames,
                    got.max_tiles, d.rms, got.img.rgba == fresh[k].img.rgba ? "yes" : "no",
                    pass ? "ok" : "FAIL", parity.c_str());
      }
      // The all-bricks cache only frees tiles by releasing slots.
      const bool evicted = r->tiles_freed() > 0 && (c == 0 || flushed > 0);
      ok = ok && evicted;
      std::printf("%-22s %-6s pool %u tiles, at most %u live, %llu freed, %llu slots released (%s)\n",
                  c == 0 ? "total, view cache" : "total, all cache", dev.c_str(), r->tile_capacity(),
                  worst_tiles, (unsigned long long)r->tiles_freed(), (unsigned long long)flushed,
                  evicted ? "ok" : "FAIL: nothing evicted");
    }
  }
  return ok;
}

// One renderer through images that grow, shrink and grow again (a client window resized), with
// depth and values read back: each image matches a fresh renderer's of that size (RMS <= 1/255;
// bit for bit on the CPU).
bool ResizeChecks(gvx::BrickSource* src, const std::vector<std::string>& devices) {
  const uint32_t sizes[][2] = {{48, 40}, {96, 80}, {64, 64}, {160, 120}};
  bool ok = true;
  // "in backend": the converged view once more with the image left in the back end's host
  // buffer (image_in_backend, pinned on CUDA) is the same image bit for bit.
  std::printf("\n%-22s %-6s %8s %9s %10s %7s\n", "resize step", "device", "frames", "bit-equal", "in backend",
              "status");
  for (const std::string& dev : devices) {
    std::unique_ptr<gvx::Renderer> r = MakeRenderer(src, dev, 0.25, 0);
    if (!r) return false;
    for (const auto& wh : sizes) {
      for (gvx::RenderMode mode : {gvx::RenderMode::kDvr, gvx::RenderMode::kMip}) {
        gvx::ViewParams v = Corner(src->info(), -1, mode);
        v.width = wh[0];
        v.height = wh[1];
        v.want_depth = true;
        v.want_value = mode == gvx::RenderMode::kMip;
        Run got, fresh;
        std::unique_ptr<gvx::Renderer> f = MakeRenderer(src, dev, 0.25, 0);
        const bool rendered = f && Converge(r.get(), v, &got) && Converge(f.get(), v, &fresh);
        const bool equal = rendered && got.img.rgba == fresh.img.rgba && got.img.depth == fresh.img.depth &&
                           got.img.value == fresh.img.value;
        bool in_backend = false;
        if (rendered) {
          gvx::ViewParams w = v;
          w.image_in_backend = true;
          gvx::Image kept;
          gvx::FrameStats st;
          in_backend = r->RenderFrame(w, &kept, &st).ok() && st.converged && kept.rgba.empty() &&
                       r->host_image() &&
                       std::equal(got.img.rgba.begin(), got.img.rgba.end(), r->host_image()) &&
                       kept.depth == got.img.depth && kept.value == got.img.value;
        }
        // Converged images of one view agree across histories (RMS, as the pressure steps).
        const bool pass = rendered && got.converged && got.img.rgba.size() == fresh.img.rgba.size() &&
                          Compare(got.img, fresh.img).rms <= 1.0 / 255 && in_backend;
        ok = ok && pass;
        char name[40];
        std::snprintf(name, sizeof name, "%ux%u %s", wh[0], wh[1], mode == gvx::RenderMode::kDvr ? "dvr" : "mip");
        std::printf("%-22s %-6s %8d %9s %10s %7s\n", name, dev.c_str(), got.frames, equal ? "yes" : "no",
                    in_backend ? "yes" : "no", pass ? "ok" : (rendered ? "FAIL" : "FAIL (render error)"));
      }
    }
  }
  return ok;
}

}  // namespace

// "FIRST:COUNT" as two whole numbers of digits only, COUNT >= 1, with the last seed
// FIRST + COUNT - 1 a uint32 seed; false otherwise. (sscanf's %u took "-1" as 4294967295, and
// the loop's FIRST + COUNT wrapped: no seed ran and the check reported that all had passed.)
bool ParseSeedRange(const char* t, uint32_t* first, uint32_t* count) {
  uint64_t v[2] = {0, 0};
  int part = 0, digits = 0;
  for (const char* c = t;; ++c) {
    if (*c >= '0' && *c <= '9') {
      if (++digits > 10) return false;
      v[part] = v[part] * 10 + uint64_t(*c - '0');
    } else if ((*c == ':' && part == 0) || (*c == '\0' && part == 1)) {
      if (digits == 0) return false;
      if (*c == '\0') break;
      part = 1;
      digits = 0;
    } else {
      return false;
    }
  }
  if (v[1] == 0 || v[0] + v[1] - 1 > UINT32_MAX) return false;
  *first = uint32_t(v[0]);
  *count = uint32_t(v[1]);
  return true;
}

// The randomized differential check over `count` seeds from `first`, on every device present.
int Differential(uint32_t first, uint32_t count) {
  gvx::DifferentialOptions opt;
  if (gvx::CudaDeviceAvailable()) opt.devices.push_back("cuda");
  gvx::DifferentialTally t;
  for (uint64_t s = first; s < uint64_t(first) + count; ++s) {
    const gvx::Status st = gvx::RunDifferentialSeed(uint32_t(s), opt, &t);
    if (!st.ok()) {
      std::fprintf(stderr, "gvx-render-check: seed %u: %s\n", uint32_t(s), st.message().c_str());
      return 1;
    }
  }
  for (const std::string& f : t.failures) std::printf("FAIL %s\n", f.c_str());
  std::string devs;
  for (const std::string& d : opt.devices) devs += (devs.empty() ? "" : "+") + d;
  // One paragraph per set of views: the eye near, then far away.
  auto print = [&](const gvx::DifferentialFigures& f) {
    std::printf("%d level-0 and %d coarse views, %d failed; lowest coarse PSNR %.2f dB", f.views, f.coarse_views,
                f.failed, f.worst_coarse_psnr);
    if (opt.devices.size() > 1)
      std::printf("; worst RMS against %s %.5f (iso by pixels)", opt.devices[0].c_str(), f.worst_parity_rms);
    std::printf("\n");
    for (size_t k = 0; k < opt.devices.size() && k < f.worst_value_share.size(); ++k)
      std::printf("  %s: worst value error %.2f/255 of the span, lowest level-0 DVR PSNR %.2f dB\n",
                  opt.devices[k].c_str(), 255.0 * f.worst_value_share[k], f.lowest_dvr_psnr[k]);
  };
  std::printf("differential, seeds %u..%u on %s: ", first, first + count - 1, devs.c_str());
  print(t.near);
  std::printf("far eyes (6 radii to 1e9 mm; %d perspective and %d orthographic moved up to the volume, the "
              "farthest %.3g mm away): ",
              t.far_moved_perspective, t.far_moved_orthographic, t.farthest_eye_mm);
  print(t.far);
  std::printf("%s\n", t.failed() == 0 ? "all differential checks passed" : "DIFFERENTIAL CHECKS FAILED");
  return t.failed() == 0 ? 0 : 1;
}

int main(int argc, char** argv) {
  uint32_t size = 64;
  gvx::DType dtype = gvx::DType::kUInt16;
  bool quick = false;
  auto usage = [](bool asked) {
    std::fprintf(asked ? stdout : stderr,
                 "usage: gvx-render-check [--quick] [--size N] [--dtype uint16|int16|uint8|float32]\n"
                 "       gvx-render-check --differential FIRST:COUNT\n"
                 "  --quick: a 40-voxel phantom (for the sanitizers); --size N: N voxels across (>= 16)\n"
                 "  --differential: the randomized differential check over COUNT seeds from FIRST\n");
    return asked ? 0 : 2;
  };
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    if (a == "--quick") { quick = true; size = 40; }
    else if (a == "--size" && i + 1 < argc) {
      char* end = nullptr;
      const unsigned long n = std::strtoul(argv[++i], &end, 10);
      if (!*argv[i] || *end || n < 16 || n > 1024) {
        std::fprintf(stderr, "gvx-render-check: --size wants a whole number from 16 to 1024\n");
        return 2;
      }
      size = uint32_t(n);
    } else if (a == "--dtype" && i + 1 < argc) {
      if (!gvx::ParseDType(argv[++i], &dtype)) {
        std::fprintf(stderr, "gvx-render-check: unsupported dtype '%s'\n", argv[i]);
        return 2;
      }
    } else if (a == "--differential" && i + 1 < argc) {
      uint32_t first = 0, count = 0;
      if (!ParseSeedRange(argv[++i], &first, &count)) {
        std::fprintf(stderr, "gvx-render-check: --differential wants FIRST:COUNT, whole numbers "
                     "with COUNT >= 1 and FIRST + COUNT - 1 <= 4294967295, e.g. 1:60, not '%s'\n",
                     argv[i]);
        return 2;
      }
      return Differential(first, count);
    } else if (a == "-h" || a == "--help") return usage(true);
    else return usage(false);
  }
  // A phantom with a non-cubic, anisotropic grid so that spacing handling is exercised.
  gvx::PhantomOptions po;
  po.dims[0] = size;
  po.dims[1] = size * 3 / 4;
  po.dims[2] = size + 8;
  po.dtype = dtype;
  po.fov_mm = 300;
  std::unique_ptr<gvx::StoreBrickSource> src;
  // Brick 16: 2x2x2 sub-blocks of 8^3 per brick, so the finer skipping is exercised.
  gvx::Status s = PhantomStore(po, 16, "main", &src);
  if (!s.ok()) { std::fprintf(stderr, "%s\n", s.message().c_str()); return 1; }
  const gvx::VolumeInfo& info = src->info();
  gvx::DenseVolume dense;
  s = gvx::LoadDense(src.get(), &dense);
  if (!s.ok()) { std::fprintf(stderr, "%s\n", s.message().c_str()); return 1; }

  std::vector<Scene> scenes;
  {
    Scene sc;
    sc.name = "dvr-bone-persp";
    gvx::NamedView("anterior", info, &sc.view.camera);
    sc.view.width = sc.view.height = quick ? 96 : 192;
    sc.view.quality = 8;
    gvx::GetPreset("ct-bone", info, &sc.view.tf);
    scenes.push_back(sc);
    {
      // Clipping: an oblique plane through the centre and a box around it (patient mm).
      Scene clip = sc;
      clip.name = "dvr-clip-plane-box";
      double c[3], rad;
      gvx::VolumeBounds(info, c, &rad);
      const double n[3] = {0.4, 1.0, -0.3};
      const double lo[3] = {c[0] - 0.4 * rad, c[1] - 0.3 * rad, c[2] - 0.35 * rad};
      const double hi[3] = {c[0] + 0.3 * rad, c[1] + 0.5 * rad, c[2] + 0.4 * rad};
      gvx::SetPatientClipPlane(n, n[0] * c[0] + n[1] * c[1] + n[2] * c[2] - 0.1 * rad, &clip.view);
      gvx::SetPatientClipBox(info, lo, hi, &clip.view);
      scenes.push_back(clip);
      // The camera's near and far planes, cutting the front and the back of the volume.
      Scene nf = sc;
      nf.name = "dvr-near-far";
      double dist = 0;
      for (int i = 0; i < 3; ++i) dist += std::pow(sc.view.camera.eye[i] - c[i], 2);
      dist = std::sqrt(dist);
      nf.view.camera.near_mm = dist - 0.3 * rad;
      nf.view.camera.far_mm = dist + 0.25 * rad;
      scenes.push_back(nf);
      // An orthographic camera 1e7 mm away on the same line of sight, with near and far planes
      // as above: the host moves its eye up to the volume (float ray origins so far away put
      // every sample a millimetre off), and both devices must still draw the volume.
      Scene far = nf;
      far.name = "dvr-ortho-far-near-far";
      far.view.camera.ortho = true;
      far.view.camera.ortho_height = 2.1 * rad;
      const double k = 1e7 / dist;
      for (int i = 0; i < 3; ++i)
        far.view.camera.eye[i] = c[i] + (sc.view.camera.eye[i] - c[i]) * k;
      far.view.camera.near_mm = 1e7 - 0.3 * rad;
      far.view.camera.far_mm = 1e7 + 0.25 * rad;
      far.psnr_min = 55;  // 63.7 dB on the CPU; 41.1 before the eye was moved
      scenes.push_back(far);
      // A perspective camera 1e9 mm away on that line of sight, its field of view framing what
      // the near camera frames at the centre, with the near and far planes: its rays start on a
      // plane near the volume (float origins at 1e9 mm are 60 mm off), and their footprints,
      // depths and the planes count from the eye.
      Scene tele = nf;
      tele.name = "dvr-persp-far-near-far";
      const double kt = 1e9 / dist;
      for (int i = 0; i < 3; ++i)
        tele.view.camera.eye[i] = c[i] + (sc.view.camera.eye[i] - c[i]) * kt;
      tele.view.camera.fov_deg =
          2 * std::atan(dist * std::tan(sc.view.camera.fov_deg * M_PI / 360) / 1e9) * 180 / M_PI;
      tele.view.camera.near_mm = 1e9 - 0.3 * rad;
      tele.view.camera.far_mm = 1e9 + 0.25 * rad;
      tele.psnr_min = 55;  // 69.8 dB on the CPU; 17.2 before the rays started near the volume
      scenes.push_back(tele);
    }
    sc.name = "dvr-soft-left";
    gvx::NamedView("left", info, &sc.view.camera);
    gvx::GetPreset("ct-soft-tissue", info, &sc.view.tf);
    scenes.push_back(sc);
  }
  // Voxel-aligned orthographic views: one pixel per voxel column.
  for (gvx::RenderMode mode : {gvx::RenderMode::kMip, gvx::RenderMode::kMinIp}) {
    Scene sc;
    sc.name = mode == gvx::RenderMode::kMip ? "mip-ortho-aligned" : "minip-ortho-aligned";
    sc.view.camera.ortho = true;
    gvx::NamedView("anterior", info, &sc.view.camera);
    sc.view.camera.ortho_height = info.dims[2] * info.Spacing(2);
    sc.view.width = info.dims[0];
    sc.view.height = info.dims[2];
    sc.view.mode = mode;
    sc.view.has_window = true;
    sc.view.window_center = mode == gvx::RenderMode::kMip ? 500 : -300;
    sc.view.window_width = 1600;
    gvx::GetPreset("ct-bone", info, &sc.view.tf);
    sc.max_err = 1.0 / 255 + 1e-9;
    scenes.push_back(sc);
  }
  {
    Scene sc;
    sc.name = "iso-300";
    gvx::NamedView("posterior", info, &sc.view.camera);
    sc.view.width = sc.view.height = quick ? 96 : 192;
    sc.view.quality = 8;
    sc.view.mode = gvx::RenderMode::kIso;
    sc.view.iso_value = 300;
    gvx::GetPreset("ct-bone", info, &sc.view.tf);
    sc.psnr_min = 30;  // first-hit surfaces: a sample either side of the edge flips a pixel
    sc.parity_by_pixels = true;
    scenes.push_back(sc);
    sc.parity_by_pixels = false;
    sc.name = "slab-mip-10mm";
    sc.view.mode = gvx::RenderMode::kSlice;
    sc.view.camera.ortho = true;
    gvx::NamedView("anterior", info, &sc.view.camera);
    sc.view.slab_mm = 10;
    sc.psnr_min = 40;
    scenes.push_back(sc);
    // A perspective slab: the plane's distance from the eye plane is the same for every pixel.
    sc.name = "slab-avg-persp-8mm";
    sc.view.camera.ortho = false;
    sc.view.slab_mm = 8;
    sc.view.slab_mode = gvx::SlabMode::kAverage;
    scenes.push_back(sc);
    // The thin MPR plane under the same perspective camera: one sample per ray, on the plane.
    sc.name = "slice-persp";
    sc.view.slab_mm = 0;
    scenes.push_back(sc);
  }

  std::vector<std::string> devices = {"cpu"};
  if (gvx::CudaDeviceAvailable()) {
    devices.push_back("cuda");
    ProbeTextureUnit();
    ProbeTextureWeights();
    ProbeTextureAxes();
  }
  bool ok = true;
  std::printf("%-22s %-6s %8s %10s %10s %7s %s\n", "scene", "device", "frames", "PSNR(dB)",
              "max err", "status", "vs cpu RMS");
  // The same phantom with aprons of 2 voxels (the marcher reads the apron from the store: slot
  // origins, the filter's and the gradient's reach, TapsInSlot), for a DVR and an iso scene.
  std::unique_ptr<gvx::StoreBrickSource> src_a2;
  gvx::DenseVolume dense_a2;
  s = PhantomStore(po, 16, "apron2", &src_a2, 2);
  if (s.ok()) s = gvx::LoadDense(src_a2.get(), &dense_a2);
  if (!s.ok()) { std::fprintf(stderr, "%s\n", s.message().c_str()); return 1; }
  for (const Scene& base : std::vector<Scene>(scenes)) {
    if (base.name != "dvr-bone-persp" && base.name != "iso-300") continue;
    Scene sc = base;
    sc.name += "-apron2";
    sc.store = src_a2.get();
    sc.dense = &dense_a2;
    scenes.push_back(sc);
  }
  for (Scene& sc : scenes) {
    if (!sc.store) sc.store = src.get();
    if (!sc.dense) sc.dense = &dense;
  }
  for (const Scene& sc : scenes) {
    gvx::Image ref;
    std::unique_ptr<gvx::Renderer> any;
    gvx::RendererOptions ro;
    ro.device = "cpu";
    ro.cache_gb = 0.25;
    gvx::Renderer::Create(sc.store, ro, &any);
    gvx::RenderReference(*any, *sc.dense, sc.view, &ref);
    // A scene that shows next to nothing would pass any comparison: at least 2% of the
    // reference's pixels must be covered.
    size_t covered = 0;
    for (uint32_t p : ref.rgba) covered += (p >> 24) != 0;
    if (covered < ref.rgba.size() / 50) {
      std::printf("%-22s reference covers %zu of %zu pixels: FAIL (scene shows nothing)\n",
                  sc.name.c_str(), covered, ref.rgba.size());
      ok = false;
      continue;
    }
    gvx::Image cpu_img;
    for (const std::string& dev : devices) {
      gvx::RendererOptions o;
      o.device = dev;
      o.cache_gb = 0.25;
      std::unique_ptr<gvx::Renderer> r;
      s = gvx::Renderer::Create(sc.store, o, &r);
      if (!s.ok()) { std::fprintf(stderr, "%s: %s\n", dev.c_str(), s.message().c_str()); return 1; }
      gvx::Image img;
      gvx::FrameStats st;
      int frames = 0;
      for (frames = 1; frames <= 400; ++frames) {
        s = r->RenderFrame(sc.view, &img, &st);
        if (!s.ok() || st.converged) break;
      }
      if (!s.ok()) { std::fprintf(stderr, "%s\n", s.message().c_str()); return 1; }
      const Diff d = Compare(img, ref);
      bool pass = st.converged && d.psnr >= sc.psnr_min && (sc.max_err < 0 || d.max <= sc.max_err);
      std::string parity = "-";
      if (dev == "cpu") cpu_img = img;
      else {
        const Diff p = Compare(img, cpu_img);
        const bool par = sc.parity_by_pixels ? p.far_fraction <= 0.001 : p.rms <= 1.0 / 255;
        char buf[96];
        if (sc.parity_by_pixels)
          std::snprintf(buf, sizeof buf, "%.5f, %.3f%% pixels off (%s)", p.rms, 100 * p.far_fraction,
                        par ? "ok" : "FAIL");
        else
          std::snprintf(buf, sizeof buf, "%.5f (%s)", p.rms, par ? "ok" : "FAIL");
        parity = buf;
        pass = pass && par;
      }
      ok = ok && pass;
      std::printf("%-22s %-6s %8d %10.2f %10.5f %7s %s\n", sc.name.c_str(), dev.c_str(), frames,
                  d.psnr, d.max, pass ? "ok" : "FAIL", parity.c_str());
    }
  }
  {
    // 64^3 in bricks of 8 (levels of 512, 64, 8 and 1 bricks): many evictable tiles.
    gvx::PhantomOptions p8;
    p8.dims[0] = p8.dims[1] = p8.dims[2] = 64;
    p8.dtype = dtype;
    p8.fov_mm = 300;
    std::unique_ptr<gvx::StoreBrickSource> src8;
    s = PhantomStore(p8, 8, "np", &src8);
    if (!s.ok()) { std::fprintf(stderr, "%s\n", s.message().c_str()); return 1; }
    ok = PressureChecks(src8.get(), devices) && ok;
    ok = ResizeChecks(src8.get(), devices) && ok;
  }
  std::printf("%s\n", ok ? "all render checks passed" : "RENDER CHECKS FAILED");
  return ok ? 0 : 1;
}
