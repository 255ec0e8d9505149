// Named views and volume bounds.
#include "server/core/camera.h"

#include <cmath>

namespace gvx {

void VolumeBounds(const VolumeInfo& info, double center[3], double* radius) {
  // Corners of the voxel box [-0.5, d - 0.5] (voxel centres at integers) in world space.
  double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
  for (int c = 0; c < 8; ++c) {
    double idx[3] = {(c & 1) ? info.dims[0] - 0.5 : -0.5, (c & 2) ? info.dims[1] - 0.5 : -0.5,
                     (c & 4) ? info.dims[2] - 0.5 : -0.5};
    for (int r = 0; r < 3; ++r) {
      const double* m = info.patient_matrix + r * 4;
      double w = m[0] * idx[0] + m[1] * idx[1] + m[2] * idx[2] + m[3];
      lo[r] = std::fmin(lo[r], w);
      hi[r] = std::fmax(hi[r], w);
    }
  }
  double r2 = 0;
  for (int r = 0; r < 3; ++r) {
    center[r] = 0.5 * (lo[r] + hi[r]);
    r2 += 0.25 * (hi[r] - lo[r]) * (hi[r] - lo[r]);
  }
  *radius = std::sqrt(r2);
}

Status CheckCamera(const Camera& cam) {
  double f[3], u[3], ff = 0, uu = 0;
  for (int i = 0; i < 3; ++i) {
    // Within 1e30 mm: past that the squares below overflow to inf and the camera was refused
    // as "up parallel to the view", which it was not.
    if (!(std::fabs(cam.eye[i]) <= 1e30) || !(std::fabs(cam.center[i]) <= 1e30) ||
        !(std::fabs(cam.up[i]) <= 1e30))
      return Status::Error("camera eye, center and up must be finite, within 1e30 mm");
    f[i] = cam.center[i] - cam.eye[i];
    u[i] = cam.up[i];
    ff += f[i] * f[i];
    uu += u[i] * u[i];
  }
  if (!(ff > 1e-18)) return Status::Error("camera eye equals camera center");
  const double c[3] = {f[1] * u[2] - f[2] * u[1], f[2] * u[0] - f[0] * u[2], f[0] * u[1] - f[1] * u[0]};
  const double cc = c[0] * c[0] + c[1] * c[1] + c[2] * c[2];
  if (!(uu > 1e-18) || !(cc > 1e-18 * ff * uu))
    return Status::Error("camera up is zero or parallel to the view direction");
  if (cam.ortho) {
    if (!std::isfinite(cam.ortho_height) || cam.ortho_height < 0)
      return Status::Error("orthographic height must be >= 0 mm (0: framed)");
  } else if (!std::isfinite(cam.fov_deg) || !(cam.fov_deg > 0) || !(cam.fov_deg < 170)) {
    return Status::Error("field of view must be in (0, 170) degrees");
  }
  return Status::Ok();
}

bool NamedView(const std::string& name, const VolumeInfo& info, Camera* cam) {
  // Direction from the centre to the eye, and the up vector, in LPS.
  double dir[3], up[3] = {0, 0, 1};
  if (name == "anterior") { dir[0] = 0; dir[1] = -1; dir[2] = 0; }
  else if (name == "posterior") { dir[0] = 0; dir[1] = 1; dir[2] = 0; }
  else if (name == "left") { dir[0] = 1; dir[1] = 0; dir[2] = 0; }
  else if (name == "right") { dir[0] = -1; dir[1] = 0; dir[2] = 0; }
  else if (name == "superior") { dir[0] = 0; dir[1] = 0; dir[2] = 1; up[1] = -1; up[2] = 0; }
  else if (name == "inferior") { dir[0] = 0; dir[1] = 0; dir[2] = -1; up[1] = -1; up[2] = 0; }
  else return false;
  double c[3], radius;
  VolumeBounds(info, c, &radius);
  const double dist = radius / std::sin(cam->fov_deg * M_PI / 360.0) * 1.05;
  for (int i = 0; i < 3; ++i) {
    cam->center[i] = c[i];
    cam->eye[i] = c[i] + dir[i] * dist;
    cam->up[i] = up[i];
  }
  if (cam->ortho && cam->ortho_height <= 0) cam->ortho_height = 2.1 * radius;
  return true;
}

}  // namespace gvx
