// ViewUpdate conversion.
#include "server/service/view_convert.h"

#include <algorithm>
#include <cmath>
#include <string>

#include "server/core/camera.h"
#include "server/core/transfer_function.h"

namespace gvx {
namespace pb = gvx::render::v1;
namespace {

grpc::Status Bad(const std::string& m) { return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, m); }

bool Finite(const pb::Vec3& v) {
  return std::isfinite(v.x()) && std::isfinite(v.y()) && std::isfinite(v.z());
}
void Set(double d[3], const pb::Vec3& v) {
  d[0] = v.x();
  d[1] = v.y();
  d[2] = v.z();
}
// Scaled (std::hypot), so that finite components as large as 1e300 give a finite length.
double Norm(const double v[3]) { return std::hypot(v[0], v[1], v[2]); }
// |a x b| of two unit vectors.
double CrossNorm(const double a[3], const double b[3]) {
  double c[3] = {a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]};
  return Norm(c);
}

}  // namespace

std::string DefaultPreset(const VolumeInfo& info) {
  return info.rescale_intercept != 0 || info.value_min < 0 ? "ct-bone" : "grayscale";
}

grpc::Status ConvertView(const pb::ViewUpdate& u, const VolumeInfo& info,
                         const ViewLimits& limits, ViewRequest* out) {
  ViewRequest r;
  ViewParams& v = r.view;
  r.sequence = u.sequence();
  // Size.
  v.width = u.width() ? u.width() : 512;
  v.height = u.height() ? u.height() : 512;
  if (v.width > limits.max_side || v.height > limits.max_side ||
      uint64_t(v.width) * v.height > limits.max_pixels)
    return Bad("image size " + std::to_string(v.width) + "x" + std::to_string(v.height) +
               " exceeds the node's limit (" + std::to_string(limits.max_pixels) + " pixels, " +
               std::to_string(limits.max_side) + " per side)");
  // Mode.
  switch (u.mode()) {
    case pb::RENDER_MODE_UNSPECIFIED:
    case pb::RENDER_MODE_DVR: v.mode = RenderMode::kDvr; break;
    case pb::RENDER_MODE_MIP: v.mode = RenderMode::kMip; break;
    case pb::RENDER_MODE_MINIP: v.mode = RenderMode::kMinIp; break;
    case pb::RENDER_MODE_ISO: v.mode = RenderMode::kIso; break;
    case pb::RENDER_MODE_SLICE: v.mode = RenderMode::kSlice; break;
    default: return Bad("unknown render mode");
  }
  // Units.
  const double slope = info.rescale_slope, icpt = info.rescale_intercept;
  auto to_modality = [&](double x) { return u.modality_units() ? x : x * slope + icpt; };
  // Camera: projection first (NamedView's distance depends on it), then placement.
  Camera& cam = v.camera;
  if (u.has_camera()) {
    const pb::Camera& c = u.camera();
    if (!std::isfinite(c.fov_y_deg()) || c.fov_y_deg() < 0 || c.fov_y_deg() >= 170)
      return Bad("camera.fov_y_deg must be in [0, 170)");
    if (!std::isfinite(c.ortho_height_mm()) || c.ortho_height_mm() < 0)
      return Bad("camera.ortho_height_mm must be >= 0");
    const Status nf = SetNearFar(c.near_mm(), c.far_mm(), &cam);
    if (!nf.ok()) return Bad("camera.near_mm/far_mm: " + nf.message());
    if (c.fov_y_deg() > 0) {
      cam.fov_deg = c.fov_y_deg();
      cam.ortho = false;
    } else {
      cam.ortho = true;
      cam.ortho_height = c.ortho_height_mm();
    }
  }
  if (!u.named_view().empty() || !u.has_camera()) {
    const std::string name = u.named_view().empty() ? "anterior" : u.named_view();
    if (!NamedView(name, info, &cam)) return Bad("unknown named_view '" + name.substr(0, 32) + "'");
  } else {
    const pb::Camera& c = u.camera();
    Set(cam.eye, c.eye());
    Set(cam.center, c.center());
    Set(cam.up, c.up());
  }
  if (const Status cs = CheckCamera(cam); !cs.ok()) return Bad(cs.message());
  // Slice / slab.
  if (u.has_slice()) {
    const pb::Slice& s = u.slice();
    if (!std::isfinite(s.slab_thickness_mm()) || s.slab_thickness_mm() < 0)
      return Bad("slice.slab_thickness_mm must be >= 0");
    v.slab_mm = s.slab_thickness_mm();
    switch (s.slab_mode()) {
      case pb::RENDER_MODE_UNSPECIFIED:
      case pb::RENDER_MODE_MIP: v.slab_mode = SlabMode::kMip; break;
      case pb::RENDER_MODE_MINIP: v.slab_mode = SlabMode::kMinIp; break;
      case pb::RENDER_MODE_DVR: v.slab_mode = SlabMode::kAverage; break;
      default: return Bad("slice.slab_mode must be MIP, MINIP or DVR (average)");
    }
    double n[3];
    Set(n, s.normal());
    if (!Finite(s.normal())) return Bad("slice.normal must be finite");
    // Only a SLICE view is placed by its plane (render.proto: the slice is used when the mode
    // is SLICE): a DVR, MIP, MinIP or ISO view that still carries a viewer's MPR plane keeps its
    // own camera. Else (normal unset) the plane through the camera's centre.
    if (v.mode == RenderMode::kSlice && Norm(n) > 1e-9) {
      // The plane through `origin`, seen along +normal from a distance that frames the volume.
      if (!Finite(s.origin()) || !Finite(s.up())) return Bad("slice vectors must be finite");
      double c[3], radius, up[3];
      VolumeBounds(info, c, &radius);
      const double dist = radius / std::sin(cam.fov_deg * M_PI / 360.0) * 1.05;
      const double nl = Norm(n);
      Set(up, s.up());
      const double ul = Norm(up);
      if (ul < 1e-9) return Bad("slice.up is zero or parallel to slice.normal");
      // Directions only: as unit vectors, so that their size (1e300 as well as 1) does not matter.
      for (int i = 0; i < 3; ++i) {
        n[i] /= nl;
        up[i] /= ul;
      }
      if (CrossNorm(n, up) < 1e-9) return Bad("slice.up is zero or parallel to slice.normal");
      for (int i = 0; i < 3; ++i) {
        cam.center[i] = (i == 0 ? s.origin().x() : i == 1 ? s.origin().y() : s.origin().z());
        cam.eye[i] = cam.center[i] - n[i] * dist;
        cam.up[i] = up[i];
      }
    }
  }
  // Transfer function.
  const pb::TransferFunction& tf = u.transfer_function();
  if (tf.points_size() > 0) {
    if (tf.points_size() > 1024) return Bad("transfer_function: at most 1024 points");
    v.tf.name = tf.preset().empty() ? "custom" : tf.preset().substr(0, 64);
    // Sorted in the units they are given in; in modality units they run the other way where
    // the rescale slope is negative, and are put back in order.
    double last = -INFINITY;
    for (const pb::TransferPoint& p : tf.points()) {
      const double val = to_modality(p.value());
      if (!std::isfinite(p.value()) || !std::isfinite(val) || p.value() < last)
        return Bad("transfer_function.points must be finite and sorted");
      for (float c : {p.r(), p.g(), p.b(), p.a()})
        if (!(c >= 0 && c <= 1)) return Bad("transfer_function colours and opacities must be in [0, 1]");
      last = p.value();
      v.tf.points.push_back(TfPoint{val, p.r(), p.g(), p.b(), p.a()});
    }
    if (!u.modality_units() && slope < 0) std::reverse(v.tf.points.begin(), v.tf.points.end());
  } else {
    const std::string name = tf.preset().empty() ? DefaultPreset(info) : tf.preset();
    if (!GetPreset(name, info, &v.tf)) return Bad("unknown preset '" + name.substr(0, 32) + "'");
  }
  // Window.
  if (u.has_window()) {
    const double c = u.window().center(), w = u.window().width();
    if (!std::isfinite(c) || !std::isfinite(w) || w < 0) return Bad("window must be finite with width >= 0");
    if (w > 0) {
      v.has_window = true;
      v.window_center = to_modality(c);
      v.window_width = u.modality_units() ? w : w * std::fabs(slope);
    }
  }
  if (!std::isfinite(u.iso_value())) return Bad("iso_value must be finite");
  v.iso_value = to_modality(u.iso_value());
  // Level of detail, shading, depth.
  if (u.lod_quality() != 0) {
    if (!std::isfinite(u.lod_quality()) || u.lod_quality() < 0.01 || u.lod_quality() > 64)
      return Bad("lod_quality must be in [0.01, 64]");
    v.quality = u.lod_quality();
  }
  v.shading = !u.no_shading();
  v.want_depth = u.want_depth();
  // Clipping.
  if (u.has_clip_box()) {
    double lo[3], hi[3];
    Set(lo, u.clip_box().min());
    Set(hi, u.clip_box().max());
    const Status s = SetPatientClipBox(info, lo, hi, &v);
    if (!s.ok()) return Bad("clip_box: " + s.message());
  }
  if (u.clip_planes_size() > 1) return Bad("this node supports one clip plane");
  if (u.clip_planes_size() == 1) {
    const pb::ClipPlane& cp = u.clip_planes(0);
    double n[3];
    Set(n, cp.normal());
    const Status s = SetPatientClipPlane(n, cp.offset_mm(), &v);
    if (!s.ok()) return Bad("clip_planes: " + s.message());
  }
  // Delivery.
  if (!pb::Quality_IsValid(u.quality())) return Bad("unknown quality");
  r.quality = u.quality();
  if (!pb::ImageEncoding_IsValid(u.encoding())) return Bad("unknown encoding");
  r.encoding = u.encoding();
  if (u.jpeg_quality() > 100) return Bad("jpeg_quality must be 1..100 (0: default)");
  if (u.jpeg_quality()) r.jpeg_quality = int(u.jpeg_quality());
  // The view as the renderer will check it: the slice block above rewrote the camera after
  // CheckCamera, and a view it would refuse must be INVALID_ARGUMENT here, not a failed render.
  if (const Status vs = CheckView(v); !vs.ok())
    return Bad("the view cannot be rendered: " + vs.message());
  *out = std::move(r);
  return grpc::Status::OK;
}

}  // namespace gvx
