// Voxel type conversion shared by the library readers (VTK, DICOM, OpenVDB): maps a file's
// scalar type (and optional linear rescale) onto one of the store's dtypes, losslessly where that
// is possible, and converts rows. Dependency-free, header-only; pure functions, thread-safe.
//
// Rules (ChooseOutputType):
//   uint8, int16, uint16, float32 with no rescale   -> kept as is
//   int8                                            -> int16 (lossless)
//   int32, uint32 (or any integer with an integer   -> the smallest of uint8 (8-bit inputs only),
//     slope/intercept)                                 int16, uint16 that holds the value range;
//                                                      float32 when |v| <= 2^24 (still exact);
//                                                      otherwise an error
//   fractional slope/intercept                      -> float32
//   float64                                         -> float32: NOT lossless (rounds to 24-bit
//                                                      mantissa); accepted because no store dtype
//                                                      holds doubles, and documented here
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <string>
#include <type_traits>

#include "brickstore/core/dtype.h"
#include "brickstore/core/status.h"

namespace gvx {

enum class InType { kInt8, kUInt8, kInt16, kUInt16, kInt32, kUInt32, kFloat32, kFloat64 };

inline const char* InTypeName(InType t) {
  switch (t) {
    case InType::kInt8: return "int8";
    case InType::kUInt8: return "uint8";
    case InType::kInt16: return "int16";
    case InType::kUInt16: return "uint16";
    case InType::kInt32: return "int32";
    case InType::kUInt32: return "uint32";
    case InType::kFloat32: return "float32";
    case InType::kFloat64: return "float64";
  }
  return "?";
}

inline size_t InTypeSize(InType t) {
  switch (t) {
    case InType::kInt8: case InType::kUInt8: return 1;
    case InType::kInt16: case InType::kUInt16: return 2;
    case InType::kInt32: case InType::kUInt32: case InType::kFloat32: return 4;
    case InType::kFloat64: return 8;
  }
  return 0;
}

inline bool IsIntegerType(InType t) { return t != InType::kFloat32 && t != InType::kFloat64; }

inline bool IsIntegral(double v) { return std::isfinite(v) && v == std::floor(v); }

// The full value range of an integer input type.
inline void TypeRange(InType t, double* lo, double* hi) {
  switch (t) {
    case InType::kInt8: *lo = -128; *hi = 127; return;
    case InType::kUInt8: *lo = 0; *hi = 255; return;
    case InType::kInt16: *lo = -32768; *hi = 32767; return;
    case InType::kUInt16: *lo = 0; *hi = 65535; return;
    case InType::kInt32: *lo = -2147483648.0; *hi = 2147483647.0; return;
    case InType::kUInt32: *lo = 0; *hi = 4294967295.0; return;
    default: *lo = -std::numeric_limits<double>::infinity();
      *hi = std::numeric_limits<double>::infinity();
  }
}

// True when converting needs the data's actual value range (a pre-scan) rather than the type's.
inline bool NeedsRangeScan(InType t, double slope, double inter) {
  if (!IsIntegerType(t)) return false;
  if (!IsIntegral(slope) || !IsIntegral(inter)) return false;
  double lo, hi;
  TypeRange(t, &lo, &hi);
  double a = lo * slope + inter, b = hi * slope + inter;
  if (a > b) std::swap(a, b);
  // The type range alone decides when it already fits one of the 16-bit types.
  if ((a >= -32768 && b <= 32767) || (a >= 0 && b <= 65535)) return false;
  return true;
}

// Picks the store dtype for input type `t` with value = raw * slope + inter, where the raw
// values lie in [raw_lo, raw_hi] (the type range when unknown). `what` names the file.
inline Status ChooseOutputType(InType t, double slope, double inter, double raw_lo,
                               double raw_hi, const std::string& what, DType* out) {
  const bool identity = slope == 1.0 && inter == 0.0;
  if (identity) {
    switch (t) {
      case InType::kUInt8: *out = DType::kUInt8; return Status::Ok();
      case InType::kInt16: *out = DType::kInt16; return Status::Ok();
      case InType::kUInt16: *out = DType::kUInt16; return Status::Ok();
      case InType::kFloat32: case InType::kFloat64: *out = DType::kFloat32; return Status::Ok();
      case InType::kInt8: *out = DType::kInt16; return Status::Ok();
      default: break;
    }
  }
  if (!IsIntegerType(t) || !IsIntegral(slope) || !IsIntegral(inter)) {
    *out = DType::kFloat32;
    return Status::Ok();
  }
  double a = raw_lo * slope + inter, b = raw_hi * slope + inter;
  if (a > b) std::swap(a, b);
  const bool eight_bit = t == InType::kUInt8 || t == InType::kInt8;
  if (eight_bit && a >= 0 && b <= 255) *out = DType::kUInt8;
  else if (a >= -32768 && b <= 32767) *out = DType::kInt16;
  else if (a >= 0 && b <= 65535) *out = DType::kUInt16;
  else if (a >= -16777216.0 && b <= 16777216.0) *out = DType::kFloat32;
  else
    return Status::Error(what + ": unsupported data type: " + InTypeName(t) + " values span [" +
                         std::to_string(a) + ", " + std::to_string(b) +
                         "], which no store type (uint8, int16, uint16, float32) holds exactly");
  return Status::Ok();
}

namespace convert_internal {
template <typename S, typename D>
inline void Run(const S* src, size_t n, double slope, double inter, D* dst) {
  const bool identity = slope == 1.0 && inter == 0.0;
  if (std::is_floating_point<D>::value) {
    for (size_t i = 0; i < n; ++i)
      dst[i] = identity ? D(src[i]) : D(double(src[i]) * slope + inter);
  } else {
    // The range was checked when the type was chosen; rounding only matters for fractional
    // scale factors, which never select an integer output.
    for (size_t i = 0; i < n; ++i)
      dst[i] = identity ? D(src[i]) : D(std::llround(double(src[i]) * slope + inter));
  }
}
template <typename S>
inline void ToOut(const S* src, size_t n, double slope, double inter, DType out, void* dst) {
  switch (out) {
    case DType::kUInt8: Run(src, n, slope, inter, static_cast<uint8_t*>(dst)); break;
    case DType::kInt16: Run(src, n, slope, inter, static_cast<int16_t*>(dst)); break;
    case DType::kUInt16: Run(src, n, slope, inter, static_cast<uint16_t*>(dst)); break;
    case DType::kFloat32: Run(src, n, slope, inter, static_cast<float*>(dst)); break;
  }
}
template <typename S>
inline void MinMax(const S* src, size_t n, double* lo, double* hi) {
  for (size_t i = 0; i < n; ++i) {
    double v = double(src[i]);
    if (v < *lo) *lo = v;
    if (v > *hi) *hi = v;
  }
}
}  // namespace convert_internal

// Converts n voxels of type `t` at src into dtype `out` at dst, applying raw * slope + inter.
inline void ConvertVoxels(InType t, const void* src, size_t n, double slope, double inter,
                          DType out, void* dst) {
  using namespace convert_internal;
  switch (t) {
    case InType::kInt8: ToOut(static_cast<const int8_t*>(src), n, slope, inter, out, dst); break;
    case InType::kUInt8: ToOut(static_cast<const uint8_t*>(src), n, slope, inter, out, dst); break;
    case InType::kInt16: ToOut(static_cast<const int16_t*>(src), n, slope, inter, out, dst); break;
    case InType::kUInt16: ToOut(static_cast<const uint16_t*>(src), n, slope, inter, out, dst); break;
    case InType::kInt32: ToOut(static_cast<const int32_t*>(src), n, slope, inter, out, dst); break;
    case InType::kUInt32: ToOut(static_cast<const uint32_t*>(src), n, slope, inter, out, dst); break;
    case InType::kFloat32: ToOut(static_cast<const float*>(src), n, slope, inter, out, dst); break;
    case InType::kFloat64: ToOut(static_cast<const double*>(src), n, slope, inter, out, dst); break;
  }
}

// Raw voxel i of type t at src, as a double.
inline double RawValue(InType t, const void* src, size_t i) {
  switch (t) {
    case InType::kInt8: return static_cast<const int8_t*>(src)[i];
    case InType::kUInt8: return static_cast<const uint8_t*>(src)[i];
    case InType::kInt16: return static_cast<const int16_t*>(src)[i];
    case InType::kUInt16: return static_cast<const uint16_t*>(src)[i];
    case InType::kInt32: return static_cast<const int32_t*>(src)[i];
    case InType::kUInt32: return static_cast<const uint32_t*>(src)[i];
    case InType::kFloat32: return static_cast<const float*>(src)[i];
    case InType::kFloat64: return static_cast<const double*>(src)[i];
  }
  return 0;
}

// Extends [*lo, *hi] over n raw voxels of type t.
inline void RawMinMax(InType t, const void* src, size_t n, double* lo, double* hi) {
  using namespace convert_internal;
  switch (t) {
    case InType::kInt8: MinMax(static_cast<const int8_t*>(src), n, lo, hi); break;
    case InType::kUInt8: MinMax(static_cast<const uint8_t*>(src), n, lo, hi); break;
    case InType::kInt16: MinMax(static_cast<const int16_t*>(src), n, lo, hi); break;
    case InType::kUInt16: MinMax(static_cast<const uint16_t*>(src), n, lo, hi); break;
    case InType::kInt32: MinMax(static_cast<const int32_t*>(src), n, lo, hi); break;
    case InType::kUInt32: MinMax(static_cast<const uint32_t*>(src), n, lo, hi); break;
    case InType::kFloat32: MinMax(static_cast<const float*>(src), n, lo, hi); break;
    case InType::kFloat64: MinMax(static_cast<const double*>(src), n, lo, hi); break;
  }
}

}  // namespace gvx
