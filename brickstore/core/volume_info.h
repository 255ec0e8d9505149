// VolumeInfo: what GVX knows about a scan apart from its voxels: size, type, the voxel-to-patient
// matrix (LPS millimetres), value range and display window, and de-identified descriptors.
// Readers fill it; the pre-filter writes it into the store; the render core reads it back.
// A plain value type; no patient identifiers ever live here.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <string>
#include <vector>

#include "brickstore/core/dtype.h"

namespace gvx {

struct VolumeInfo {
  DType dtype = DType::kUInt16;
  uint32_t dims[3] = {0, 0, 0};
  // Row-major 4x4: (i, j, k, 1) voxel index -> (L, P, S, 1) in millimetres.
  double patient_matrix[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  double value_min = 0, value_max = 0;  // filled by the pre-filter when unknown
  bool has_window = false;
  double window_center = 0, window_width = 0;
  // Stored value -> modality value (HU for CT); the window is in stored units.
  double rescale_slope = 1, rescale_intercept = 0;
  std::string modality;      // "CT", "MR", ... or empty
  std::string description;   // de-identified study/series description
  std::string source_format; // "raw", "nifti", "dicom", ...
  // What a reader assumed where the file said nothing that geometry needs (DICOM without
  // PixelSpacing: 1 mm pixels). Printed by gvx-prefilter and kept in the store's metadata
  // ("notes"), so that nobody takes an assumed spacing for a measured one.
  std::vector<std::string> notes;

  // Column norms of the matrix: the voxel spacing in mm along i, j, k.
  double Spacing(int axis) const {
    double s = 0;
    for (int r = 0; r < 3; ++r) s += patient_matrix[r * 4 + axis] * patient_matrix[r * 4 + axis];
    return std::sqrt(s);
  }
  double Origin(int axis) const { return patient_matrix[axis * 4 + 3]; }
  // Unit direction cosine of voxel axis `axis`, component `row` (L, P or S).
  double Direction(int row, int axis) const {
    double s = Spacing(axis);
    return s > 0 ? patient_matrix[row * 4 + axis] / s : 0.0;
  }
  uint64_t VoxelCount() const { return uint64_t(dims[0]) * dims[1] * dims[2]; }

  // Sets the matrix from spacing, origin and direction cosines (columns = voxel axes).
  void SetGeometry(const double spacing[3], const double origin[3], const double direction[9]) {
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) patient_matrix[r * 4 + c] = direction[r * 3 + c] * spacing[c];
      patient_matrix[r * 4 + 3] = origin[r];
    }
    patient_matrix[12] = patient_matrix[13] = patient_matrix[14] = 0;
    patient_matrix[15] = 1;
  }
};

// Why the voxel-to-patient matrix cannot be inverted (the renderers need its inverse), or "" when
// it can: it must be finite, every voxel axis must have a length (spacing), and the three axes
// must span a volume (|determinant| at least 1e-3 of the spacings' product).
inline std::string GeometryProblem(const VolumeInfo& info) {
  const double* m = info.patient_matrix;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 4; ++c)
      if (!std::isfinite(m[r * 4 + c])) return "the voxel-to-patient matrix holds a non-finite number";
  const char* kAxis = "ijk";
  double length = 1;
  for (int c = 0; c < 3; ++c) {
    if (!(info.Spacing(c) > 0))
      return std::string("voxel axis ") + kAxis[c] + " has zero length (spacing 0 or a zero direction)";
    length *= info.Spacing(c);
  }
  const double det = m[0] * (m[5] * m[10] - m[6] * m[9]) - m[1] * (m[4] * m[10] - m[6] * m[8]) +
                     m[2] * (m[4] * m[9] - m[5] * m[8]);
  if (!(std::fabs(det) >= 1e-3 * length)) {
    char b[64];
    std::snprintf(b, sizeof b, "%.3g", std::fabs(det) / length);
    return std::string("the voxel axes (nearly) lie in one plane (|determinant| / spacing product = ") +
           b + ")";
  }
  return std::string();
}

}  // namespace gvx
