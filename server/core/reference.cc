// Reference renderer implementation (double precision throughout).
#include "server/core/reference.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <string>

#include "brickstore/core/thread_pool.h"
#include "server/core/ray_marcher.h"

namespace gvx {

double DenseVolume::At(int64_t x, int64_t y, int64_t z) const {
  x = std::clamp<int64_t>(x, 0, dims[0] - 1);
  y = std::clamp<int64_t>(y, 0, dims[1] - 1);
  z = std::clamp<int64_t>(z, 0, dims[2] - 1);
  return v[(size_t(z) * dims[1] + size_t(y)) * dims[0] + size_t(x)];
}

double DenseVolume::Sample(double x, double y, double z) const {
  if (snap_last[0] && x >= dims[0] - 1.0) x = dims[0] - 0.5;
  if (snap_last[1] && y >= dims[1] - 1.0) y = dims[1] - 0.5;
  if (snap_last[2] && z >= dims[2] - 1.0) z = dims[2] - 0.5;
  x -= 0.5; y -= 0.5; z -= 0.5;
  const double fx = std::floor(x), fy = std::floor(y), fz = std::floor(z);
  const int64_t ix = int64_t(fx), iy = int64_t(fy), iz = int64_t(fz);
  const double ax = x - fx, ay = y - fy, az = z - fz;
  double r = 0;
  for (int c = 0; c < 8; ++c) {
    const int dx = c & 1, dy = (c >> 1) & 1, dz = c >> 2;
    const double w = (dx ? ax : 1 - ax) * (dy ? ay : 1 - ay) * (dz ? az : 1 - az);
    if (w != 0) r += w * At(ix + dx, iy + dy, iz + dz);
  }
  return r;
}

Status LoadDense(BrickSource* source, DenseVolume* out, uint32_t level, BrickVariant variant) {
  const PyramidGeometry& pyr = source->pyramid();
  const VolumeInfo& info = source->info();
  if (level >= pyr.num_levels) return Status::Error("reference: no level " + std::to_string(level));
  const LevelGeometry& g = pyr.levels[level];
  for (int a = 0; a < 3; ++a) out->dims[a] = g.dims[a];
  out->v.assign(size_t(g.dims[0]) * g.dims[1] * g.dims[2], 0.0);
  const uint32_t N = pyr.brick_size, A = pyr.apron, S = pyr.stored_side();
  std::vector<BrickKey> keys;
  for (uint32_t z = 0; z < g.bricks[2]; ++z)
    for (uint32_t y = 0; y < g.bricks[1]; ++y)
      for (uint32_t x = 0; x < g.bricks[0]; ++x) keys.push_back(BrickKey{level, x, y, z, variant}.Canonical());
  const size_t bb = source->brick_bytes();
  const size_t batch = 256;
  std::vector<uint8_t> buf(batch * bb);
  for (size_t b0 = 0; b0 < keys.size(); b0 += batch) {
    std::vector<BrickKey> part(keys.begin() + b0, keys.begin() + std::min(keys.size(), b0 + batch));
    std::vector<bool> ok;
    GVX_RETURN_IF_ERROR(source->Fetch(part, buf.data(), &ok));
    for (size_t i = 0; i < part.size(); ++i) {
      if (!ok[i]) return Status::Error("reference: a level-" + std::to_string(level) + " brick could not be read");
      const BrickKey& k = part[i];
      const uint8_t* src = buf.data() + i * bb;
      for (uint32_t kz = 0; kz < N && k.z * N + kz < g.dims[2]; ++kz)
        for (uint32_t ky = 0; ky < N && k.y * N + ky < g.dims[1]; ++ky)
          for (uint32_t kx = 0; kx < N && k.x * N + kx < g.dims[0]; ++kx) {
            const size_t si = (size_t(kz + A) * S + (ky + A)) * S + (kx + A);
            double v = 0;
            switch (info.dtype) {
              case DType::kUInt8: v = src[si]; break;
              case DType::kInt16: { int16_t t; std::memcpy(&t, src + 2 * si, 2); v = t; break; }
              case DType::kUInt16: { uint16_t t; std::memcpy(&t, src + 2 * si, 2); v = t; break; }
              case DType::kFloat32: { float t; std::memcpy(&t, src + 4 * si, 4); v = t; break; }
            }
            out->v[(size_t(k.z * N + kz) * g.dims[1] + (k.y * N + ky)) * g.dims[0] + (k.x * N + kx)] = v;
          }
    }
  }
  return Status::Ok();
}

namespace {

struct D3 { double x, y, z; };
D3 Add(D3 a, D3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
D3 Mul(D3 a, double s) { return {a.x * s, a.y * s, a.z * s}; }

uint32_t Pack(double r, double g, double b, double a) {
  auto q = [](double x) -> uint32_t {
    x = std::clamp(x, 0.0, 1.0);
    return uint32_t(x * 255.0 + 0.5);
  };
  return q(r) | (q(g) << 8) | (q(b) << 16) | (q(a) << 24);
}

}  // namespace

void RenderReference(const Renderer& renderer, const DenseVolume& vol, const ViewParams& view,
                     Image* out) {
  const RenderParams P = renderer.BuildParams(view);
  const VolumeInfo& info = renderer.source()->info();
  const double slope = info.rescale_slope, icpt = info.rescale_intercept;
  out->width = view.width;
  out->height = view.height;
  out->rgba.assign(size_t(view.width) * view.height, 0);
  out->depth.assign(view.want_depth ? out->rgba.size() : 0, std::numeric_limits<float>::infinity());
  out->value.assign(view.want_value ? out->rgba.size() : 0, 0.0f);
  // Double-precision world -> voxel map from the patient matrix.
  Mat4d m, inv;
  std::memcpy(m.m, info.patient_matrix, sizeof m.m);
  m.InverseAffine(&inv);
  const double dt = P.step_factor * P.min_spacing;
  const double alpha_scale = dt;  // opacity is per millimetre
  // An eye that BuildParams moved (the marcher's rays start on a plane near the volume): here
  // the rays come from the camera's own eye, in double, each sample as far from that eye as the
  // marcher's sample is plus the part of the ray before the plane; an orthographic ray from the
  // point of the camera's own image plane, along forward.
  const bool far_eye = P.eye_shift_mm > 0;
  const bool ortho = P.ortho_half_height > 0;
  const Camera& cam = view.camera;
  double fw[3], rw[3], uw[3];
  const double fl = CameraBasis(cam, fw, rw, uw);
  const double tan_half = std::tan(cam.fov_deg * M_PI / 360.0);
  const double aspect = double(view.width) / double(view.height);
  ParallelFor(0, int64_t(view.width) * view.height, [&](int64_t pix) {
    const uint32_t x = uint32_t(pix % view.width), y = uint32_t(pix / view.width);
    const Ray ray = GenerateRay(P, float(x) + 0.5f, float(y) + 0.5f);
    double ow[3] = {ray.origin.x, ray.origin.y, ray.origin.z}, dw[3] = {ray.dir.x, ray.dir.y, ray.dir.z};
    double before = 0;  // far_eye: mm from the camera's eye to the marcher's ray start
    double len = 1;     // far_eye: |direction| with a forward component of 1
    if (far_eye) {
      // The pixel's offset in the image plane: mm at the camera's own eye (orthographic), or per
      // mm along forward (perspective).
      const double scale = ortho ? double(P.ortho_half_height) : tan_half;
      const double sx = (2.0 * (x + 0.5) / view.width - 1.0) * scale * aspect;
      const double sy = (1.0 - 2.0 * (y + 0.5) / view.height) * scale;
      if (ortho) {
        for (int i = 0; i < 3; ++i) {
          ow[i] = cam.eye[i] + sx * rw[i] + sy * uw[i];
          dw[i] = fw[i];
        }
        before = P.eye_shift_mm;
      } else {
        double dd[3];
        for (int i = 0; i < 3; ++i) dd[i] = fw[i] + sx * rw[i] + sy * uw[i];
        len = std::sqrt(dd[0] * dd[0] + dd[1] * dd[1] + dd[2] * dd[2]);
        for (int i = 0; i < 3; ++i) {
          ow[i] = cam.eye[i];
          dw[i] = dd[i] / len;
        }
        before = P.eye_shift_mm * len;
      }
    }
    double oc[3], dc[3];
    inv.Apply(ow, oc);
    inv.ApplyVector(dw, dc);
    for (double& c : oc) c += 0.5;
    const D3 o{oc[0], oc[1], oc[2]}, d{dc[0], dc[1], dc[2]};
    float t0f, t1f;
    // The same clipping as the marcher, of the marcher's own float ray (decides which samples
    // exist; the double ray rounded to float can differ in the last bit, and a ray grazing an
    // edge then has one sample on one side and none on the other).
    const Vec3 of = P.world_to_voxel.Point(ray.origin), df = P.world_to_voxel.Vector(ray.dir);
    if (!ClipRay(P, of, df, &t0f, &t1f)) return;
    // Slice: which samples exist is the marcher's decision too (SliceSpan, on the float ray): a
    // slab's last sample can lie on its end. A thin slice's one sample is taken at the plane,
    // slice_t / cos(angle to the view direction) from the eye (world, double).
    double tp = 0;
    if (P.mode == RenderMode::kSlice) {
      float tpf;
      if (!SliceSpan(P, of, df, &t0f, &t1f, &tpf)) return;
      const double cos_a = double(P.forward.x) * ray.dir.x + double(P.forward.y) * ray.dir.y +
                           double(P.forward.z) * ray.dir.z;
      if (!(cos_a > 0)) return;
      tp = far_eye ? fl * len : P.slice_t / cos_a;
    }
    double t0 = t0f + before, t1 = t1f + before;
    if (P.mode == RenderMode::kSlice && P.slab_half_mm <= 0) {
      t0 = tp;
      t1 = tp + 1e-3;
    }
    const D3 view_dir = {-dw[0], -dw[1], -dw[2]};
    auto value = [&](double t) {
      const D3 p = Add(o, Mul(d, t));
      return vol.Sample(p.x, p.y, p.z);
    };
    auto shade = [&](double t) {
      const D3 p = Add(o, Mul(d, t));
      const double e = 0.5;
      D3 g{(vol.Sample(p.x + e, p.y, p.z) - vol.Sample(p.x - e, p.y, p.z)) / (2 * e),
           (vol.Sample(p.x, p.y + e, p.z) - vol.Sample(p.x, p.y - e, p.z)) / (2 * e),
           (vol.Sample(p.x, p.y, p.z + e) - vol.Sample(p.x, p.y, p.z - e)) / (2 * e)};
      // n = (M^-1)^T g
      D3 n{inv.m[0] * g.x + inv.m[4] * g.y + inv.m[8] * g.z, inv.m[1] * g.x + inv.m[5] * g.y + inv.m[9] * g.z,
           inv.m[2] * g.x + inv.m[6] * g.y + inv.m[10] * g.z};
      const double len = std::sqrt(n.x * n.x + n.y * n.y + n.z * n.z);
      if (len < 1e-12) return 1.0;
      const double ndl = std::fabs((n.x * view_dir.x + n.y * view_dir.y + n.z * view_dir.z) / len);
      return 0.25 + 0.65 * ndl + 0.35 * std::pow(ndl, 32.0);
    };
    double cr = 0, cg = 0, cb = 0, ca = 0, extreme = 0, sum = 0, depth = std::numeric_limits<double>::infinity();
    bool any = false;
    double prev = 0;
    bool have_prev = false;
    uint32_t count = 0;
    const uint32_t n = uint32_t(std::ceil((t1 - t0) / dt));
    const float dtf = P.step_factor * P.min_spacing;  // the marcher's level-0 step
    for (uint32_t k = 0; k < n + 2; ++k) {
      const double t = t0 + k * dt;
      // Whether sample k exists is decided on the marcher's float grid, as the clipping is: a
      // view aligned with the voxels puts a sample on the exit face (a slab's end), and the
      // double sum can fall on the other side of t1 than the float one.
      if (P.mode != RenderMode::kSlice || P.slab_half_mm > 0 ? t0f + float(k) * dtf >= t1f : t >= t1) break;
      const double v = value(t);
      if (P.mode == RenderMode::kSlice) {
        if (!any) extreme = v;
        if (P.slab_mode == SlabMode::kMip) extreme = std::max(extreme, v);
        if (P.slab_mode == SlabMode::kMinIp) extreme = std::min(extreme, v);
        sum += v;
        ++count;
        any = true;
        if (P.slab_half_mm <= 0) break;
        continue;
      }
      if (P.mode == RenderMode::kMip || P.mode == RenderMode::kMinIp) {
        const bool better = !any || (P.mode == RenderMode::kMip ? v > extreme : v < extreme);
        if (better) { extreme = v; depth = t; }
        any = true;
        continue;
      }
      if (P.mode == RenderMode::kIso) {
        if (v >= P.iso_value) {
          double th = t;
          if (have_prev && v != prev) th = t - dt * (v - P.iso_value) / (v - prev);
          const double lit = view.shading ? shade(std::max(th, t - dt)) : 1.0;
          cr = P.iso_color.x * lit; cg = P.iso_color.y * lit; cb = P.iso_color.z * lit; ca = 1;
          depth = th;
          break;
        }
        prev = v;
        have_prev = true;
        continue;
      }
      double rgba[4];
      view.tf.Eval(v * slope + icpt, rgba);
      if (rgba[3] > 1e-6) {
        const double a = 1 - std::pow(1 - std::min(rgba[3], 0.9999), alpha_scale);
        const double lit = view.shading ? shade(t) : 1.0;
        const double w = (1 - ca) * a;
        cr += w * rgba[0] * lit; cg += w * rgba[1] * lit; cb += w * rgba[2] * lit;
        ca += w;
        if (!std::isfinite(depth) && ca >= P.depth_alpha) depth = t;
        if (ca >= 0.99) break;
      }
    }
    uint32_t c = 0;
    double value_out = 0;
    auto window = [&](double v) { return std::clamp((v - P.window_lo) / (double(P.window_hi) - P.window_lo), 0.0, 1.0); };
    if (P.mode == RenderMode::kSlice) {
      if (any) {
        value_out = P.slab_mode == SlabMode::kAverage ? sum / std::max(1u, count) : extreme;
        const double g = window(value_out);
        c = Pack(g, g, g, 1);
        depth = tp;
      }
    } else if (P.mode == RenderMode::kMip || P.mode == RenderMode::kMinIp) {
      if (any) {
        const double g = window(extreme);
        c = Pack(g, g, g, 1);
        value_out = extreme;
      }
    } else {
      c = Pack(cr, cg, cb, ca);
    }
    out->rgba[size_t(pix)] = c;
    if (view.want_depth) out->depth[size_t(pix)] = float(depth);
    if (view.want_value) out->value[size_t(pix)] = float(value_out);
  });
}

}  // namespace gvx
