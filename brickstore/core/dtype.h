// Voxel data types of GVX stores and their properties. Header-only, host and device safe.
#pragma once

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <string>

namespace gvx {

enum class DType : uint32_t { kUInt8 = 1, kInt16 = 2, kUInt16 = 3, kFloat32 = 4 };

inline size_t DTypeSize(DType t) {
  switch (t) {
    case DType::kUInt8: return 1;
    case DType::kInt16:
    case DType::kUInt16: return 2;
    case DType::kFloat32: return 4;
  }
  return 0;
}

inline const char* DTypeName(DType t) {
  switch (t) {
    case DType::kUInt8: return "uint8";
    case DType::kInt16: return "int16";
    case DType::kUInt16: return "uint16";
    case DType::kFloat32: return "float32";
  }
  return "invalid";
}

// Parses "uint8", "int16", "uint16", "float32" (also "u8", "i16", "u16", "f32"). Returns false
// for anything else.
inline bool ParseDType(const std::string& s, DType* out) {
  if (s == "uint8" || s == "u8") { *out = DType::kUInt8; return true; }
  if (s == "int16" || s == "i16") { *out = DType::kInt16; return true; }
  if (s == "uint16" || s == "u16") { *out = DType::kUInt16; return true; }
  if (s == "float32" || s == "f32" || s == "float") { *out = DType::kFloat32; return true; }
  return false;
}

inline bool IsValidDType(uint32_t v) { return v >= 1 && v <= 4; }

// Whether an integer dtype T holds `v` exactly: a whole number within T's range.
template <typename T>
inline bool IsWholeValueOf(float v) {
  return v >= float(std::numeric_limits<T>::lowest()) &&
         v <= float(std::numeric_limits<T>::max()) && v == std::trunc(v);
}

// Whether every voxel of a brick of `dtype` can equal `value` (a constant index entry's):
// FillConstant converts it to the dtype, and a NaN, an infinity or a value outside an integer
// type's range makes that conversion undefined behaviour. The writer takes it from a voxel, so
// it always is; a damaged store, or an index from a server that is not a GVX brick store, need
// not be.
inline bool IsVoxelValue(DType dtype, float value) {
  if (!std::isfinite(value)) return false;
  switch (dtype) {
    case DType::kUInt8: return IsWholeValueOf<uint8_t>(value);
    case DType::kInt16: return IsWholeValueOf<int16_t>(value);
    case DType::kUInt16: return IsWholeValueOf<uint16_t>(value);
    case DType::kFloat32: return true;
  }
  return false;
}

// Writes `v`, converted to `dtype` (truncated toward zero for an integer type; REQUIRES: within
// its range), as element i of the voxel array `dst` of that dtype.
inline void StoreVoxel(DType dtype, void* dst, size_t i, double v) {
  switch (dtype) {
    case DType::kUInt8: static_cast<uint8_t*>(dst)[i] = uint8_t(v); break;
    case DType::kInt16: static_cast<int16_t*>(dst)[i] = int16_t(v); break;
    case DType::kUInt16: static_cast<uint16_t*>(dst)[i] = uint16_t(v); break;
    case DType::kFloat32: static_cast<float*>(dst)[i] = float(v); break;
  }
}

}  // namespace gvx
