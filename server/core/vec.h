// Small vector and affine-matrix math shared by host and device code (float), plus a double
// Mat4 for geometry set-up on the host. POD types; no dependencies.
#pragma once

#include <cmath>
#include <cstdint>

#include "server/core/hostdev.h"

namespace gvx {

struct Vec3 {
  float x, y, z;
};

GVX_HOSTDEV GVX_INLINE Vec3 V3(float x, float y, float z) { return Vec3{x, y, z}; }
GVX_HOSTDEV GVX_INLINE Vec3 operator+(Vec3 a, Vec3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
GVX_HOSTDEV GVX_INLINE Vec3 operator-(Vec3 a, Vec3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
GVX_HOSTDEV GVX_INLINE Vec3 operator*(Vec3 a, float s) { return {a.x * s, a.y * s, a.z * s}; }
GVX_HOSTDEV GVX_INLINE Vec3 operator*(float s, Vec3 a) { return {a.x * s, a.y * s, a.z * s}; }
GVX_HOSTDEV GVX_INLINE float Dot(Vec3 a, Vec3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
GVX_HOSTDEV GVX_INLINE Vec3 Cross(Vec3 a, Vec3 b) {
  return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
GVX_HOSTDEV GVX_INLINE float Length(Vec3 a) { return sqrtf(Dot(a, a)); }
GVX_HOSTDEV GVX_INLINE Vec3 Normalize(Vec3 a) {
  float l = Length(a);
  return l > 0 ? a * (1.0f / l) : a;
}
GVX_HOSTDEV GVX_INLINE float Comp(Vec3 a, int i) { return i == 0 ? a.x : (i == 1 ? a.y : a.z); }

// Affine map y = M x + t (3x3 row-major plus translation), float.
struct Affine {
  float m[9];
  float t[3];
  GVX_HOSTDEV GVX_INLINE Vec3 Point(Vec3 p) const {
    return {m[0] * p.x + m[1] * p.y + m[2] * p.z + t[0], m[3] * p.x + m[4] * p.y + m[5] * p.z + t[1],
            m[6] * p.x + m[7] * p.y + m[8] * p.z + t[2]};
  }
  GVX_HOSTDEV GVX_INLINE Vec3 Vector(Vec3 v) const {
    return {m[0] * v.x + m[1] * v.y + m[2] * v.z, m[3] * v.x + m[4] * v.y + m[5] * v.z,
            m[6] * v.x + m[7] * v.y + m[8] * v.z};
  }
  // M^T v: maps a gradient in the target space back to a normal in the source space.
  GVX_HOSTDEV GVX_INLINE Vec3 TransposeVector(Vec3 v) const {
    return {m[0] * v.x + m[3] * v.y + m[6] * v.z, m[1] * v.x + m[4] * v.y + m[7] * v.z,
            m[2] * v.x + m[5] * v.y + m[8] * v.z};
  }
};

// Double-precision 4x4 (row-major) for host-side geometry.
struct Mat4d {
  double m[16];
  static Mat4d Identity() {
    Mat4d r{};
    r.m[0] = r.m[5] = r.m[10] = r.m[15] = 1;
    return r;
  }
  void Apply(const double in[3], double out[3]) const {
    for (int r = 0; r < 3; ++r) out[r] = m[r * 4] * in[0] + m[r * 4 + 1] * in[1] + m[r * 4 + 2] * in[2] + m[r * 4 + 3];
  }
  void ApplyVector(const double in[3], double out[3]) const {
    for (int r = 0; r < 3; ++r) out[r] = m[r * 4] * in[0] + m[r * 4 + 1] * in[1] + m[r * 4 + 2] * in[2];
  }
  // Inverse of an affine matrix (last row 0 0 0 1). Returns false if singular.
  bool InverseAffine(Mat4d* out) const {
    const double* a = m;
    double det = a[0] * (a[5] * a[10] - a[6] * a[9]) - a[1] * (a[4] * a[10] - a[6] * a[8]) +
                 a[2] * (a[4] * a[9] - a[5] * a[8]);
    if (std::fabs(det) < 1e-300) return false;
    double inv[9] = {(a[5] * a[10] - a[6] * a[9]) / det, (a[2] * a[9] - a[1] * a[10]) / det,
                     (a[1] * a[6] - a[2] * a[5]) / det, (a[6] * a[8] - a[4] * a[10]) / det,
                     (a[0] * a[10] - a[2] * a[8]) / det, (a[2] * a[4] - a[0] * a[6]) / det,
                     (a[4] * a[9] - a[5] * a[8]) / det, (a[1] * a[8] - a[0] * a[9]) / det,
                     (a[0] * a[5] - a[1] * a[4]) / det};
    Mat4d r = Identity();
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) r.m[i * 4 + j] = inv[i * 3 + j];
      r.m[i * 4 + 3] = -(inv[i * 3] * a[3] + inv[i * 3 + 1] * a[7] + inv[i * 3 + 2] * a[11]);
    }
    *out = r;
    return true;
  }
  Affine ToAffine() const {
    Affine f;
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) f.m[i * 3 + j] = float(m[i * 4 + j]);
      f.t[i] = float(m[i * 4 + 3]);
    }
    return f;
  }
};

}  // namespace gvx
