// VtkVolumeSource: UpdateExtent-driven slab reads from a VTK image reader, with type conversion.
#include "brickstore/readers/vtk/vtk_slab_source.h"

#include <vtkImageData.h>
#include <vtkPointData.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <vector>

namespace gvx {

bool VtkToInType(int t, InType* out) {
  switch (t) {
    case VTK_CHAR:
    case VTK_SIGNED_CHAR: *out = InType::kInt8; return true;
    case VTK_UNSIGNED_CHAR: *out = InType::kUInt8; return true;
    case VTK_SHORT: *out = InType::kInt16; return true;
    case VTK_UNSIGNED_SHORT: *out = InType::kUInt16; return true;
    case VTK_INT: *out = InType::kInt32; return true;
    case VTK_UNSIGNED_INT: *out = InType::kUInt32; return true;
    case VTK_FLOAT: *out = InType::kFloat32; return true;
    case VTK_DOUBLE: *out = InType::kFloat64; return true;
    default: return false;
  }
}

Status VtkVolumeSource::Update(int k0, int k1) {
  const VolumeInfo& info = s_.info;
  int file_k0 = k0, file_k1 = k1;
  if (s_.flip_z) {
    file_k0 = int(info.dims[2]) - 1 - k1;
    file_k1 = int(info.dims[2]) - 1 - k0;
  }
  int ext[6] = {0, int(info.dims[0]) - 1, 0, int(info.dims[1]) - 1, file_k0, file_k1};
  s_.catcher->errors.clear();
  if (s_.read_whole) {
    s_.reader->UpdateWholeExtent();
  } else {
    s_.reader->UpdateExtent(ext);
  }
  if (s_.catcher->failed() || s_.reader->GetErrorCode() != 0)
    return Status::Error(s_.path + ": cannot read voxel data (truncated or damaged file?): " +
                         (s_.catcher->failed() ? s_.catcher->errors : "read error"));
  vtkImageData* img = s_.reader->GetOutput();
  if (!img || !img->GetPointData() || !img->GetPointData()->GetScalars())
    return Status::Error(s_.path + ": the reader produced no voxels");
  if (img->GetNumberOfScalarComponents() != 1)
    return Status::Error(s_.path + ": unsupported data type: " +
                         std::to_string(img->GetNumberOfScalarComponents()) +
                         " components per voxel (only scalar volumes are supported)");
  InType t;
  if (!VtkToInType(img->GetScalarType(), &t) || t != s_.in_type)
    return Status::Error(s_.path + ": unsupported data type: VTK scalar type " +
                         std::string(img->GetScalarTypeAsString()));
  int* have = img->GetExtent();
  if (have[0] > 0 || have[1] < ext[1] || have[2] > 0 || have[3] < ext[3] || have[4] > ext[4] ||
      have[5] < ext[5])
    return Status::Error(s_.path + ": the reader returned fewer slices than the header declares "
                                   "(truncated file?)");
  return Status::Ok();
}

const void* VtkVolumeSource::Slice(int k) const {
  int file_k = s_.flip_z ? int(s_.info.dims[2]) - 1 - k : k;
  return s_.reader->GetOutput()->GetScalarPointer(0, 0, file_k);
}

Status VtkVolumeSource::Open(VtkVolumeSetup setup, std::unique_ptr<SlabSource>* out) {
  std::unique_ptr<VtkVolumeSource> src(new VtkVolumeSource(std::move(setup)));
  VtkVolumeSetup& s = src->s_;
  const uint32_t nz = s.info.dims[2];
  const size_t slice_voxels = size_t(s.info.dims[0]) * s.info.dims[1];
  if (s.read_whole) GVX_RETURN_IF_ERROR(src->Update(0, int(nz) - 1));
  double lo, hi;
  TypeRange(s.in_type, &lo, &hi);
  if (NeedsRangeScan(s.in_type, s.slope, s.inter)) {
    // The type alone does not decide the store type: find the actual range, a slab at a time.
    lo = std::numeric_limits<double>::infinity();
    hi = -lo;
    const uint32_t step = uint32_t(std::max<size_t>(1, (64u << 20) / (slice_voxels * 8 + 1)));
    for (uint32_t z = 0; z < nz; z += step) {
      uint32_t n = std::min(step, nz - z);
      GVX_RETURN_IF_ERROR(src->Update(int(z), int(z + n - 1)));
      for (uint32_t k = z; k < z + n; ++k) RawMinMax(s.in_type, src->Slice(int(k)), slice_voxels, &lo, &hi);
    }
  }
  GVX_RETURN_IF_ERROR(ChooseOutputType(s.in_type, s.slope, s.inter, lo, hi, s.path, &s.info.dtype));
  *out = std::move(src);
  return Status::Ok();
}

Status VtkVolumeSource::ReadSlices(uint32_t z0, uint32_t count, void* dst) {
  if (count == 0) return Status::Ok();
  if (z0 + count > s_.info.dims[2]) return Status::Error(s_.path + ": slab beyond the volume");
  GVX_RETURN_IF_ERROR(Update(int(z0), int(z0 + count - 1)));
  const size_t slice_voxels = size_t(s_.info.dims[0]) * s_.info.dims[1];
  const size_t slice_bytes = slice_voxels * DTypeSize(s_.info.dtype);
  for (uint32_t i = 0; i < count; ++i) {
    const void* src = Slice(int(z0 + i));
    uint8_t* out = static_cast<uint8_t*>(dst) + i * slice_bytes;
    ConvertVoxels(s_.in_type, src, slice_voxels, s_.slope, s_.inter, s_.info.dtype, out);
    if (s_.info.dtype != DType::kFloat32) continue;
    const float* f = reinterpret_cast<const float*>(out);
    for (size_t v = 0; v < slice_voxels; ++v) {
      if (std::isfinite(f[v])) continue;
      // A finite value that became infinite did not fit float32 (float64 data or a scale factor).
      const double value = RawValue(s_.in_type, src, v) * s_.slope + s_.inter;
      const std::string where = " at slice " + std::to_string(z0 + i);
      if (!std::isfinite(value))
        return Status::Error(s_.path + ": input contains NaN or infinite values" + where);
      char b[32];
      std::snprintf(b, sizeof b, "%.6g", value);
      return Status::Error(s_.path + ": value " + b + where + " overflows float32, the store's "
                           "type for " + InTypeName(s_.in_type) + " data (|value| <= 3.4e+38)");
    }
  }
  return Status::Ok();
}

}  // namespace gvx
