// GVX_HOSTDEV marks functions that compile for both the CPU and CUDA: `__host__ __device__`
// under nvcc, nothing otherwise. Code in headers marked with it must not use the C++ standard
// library beyond <cmath>/<cstdint> basics, nor exceptions, nor virtual calls.
#pragma once

#if defined(__CUDACC__)
#define GVX_HOSTDEV __host__ __device__
#define GVX_INLINE __forceinline__
#else
#define GVX_HOSTDEV
#define GVX_INLINE inline __attribute__((always_inline))
#endif

// GVX_UNROLL before a loop with constant bounds unrolls it fully, so that arrays indexed by its
// counter stay in registers on CUDA.
#if defined(__CUDACC__)
#define GVX_UNROLL _Pragma("unroll")
#else
#define GVX_UNROLL _Pragma("GCC unroll 27")
#endif
