// How the brick pool's texels are seen by the texture unit, in one place for the back end's
// atlas and for the probe that compares it with the CPU's software filter (texture_probe.cu):
// the channel format per pool format, clamp addressing, unnormalised coordinates, and either
// linear filtering with normalised integer reads (the filtered pool) or point sampling of the
// texels as stored (the software filter's input).
#pragma once

#include <cuda_runtime.h>

#include <cstring>

#include "server/core/render_types.h"

namespace gvx {

inline cudaChannelFormatDesc PoolChannelDesc(PoolFormat format) {
  switch (format) {
    case PoolFormat::kU8: return cudaCreateChannelDesc<uint8_t>();
    case PoolFormat::kI16: return cudaCreateChannelDesc<int16_t>();
    case PoolFormat::kU16: return cudaCreateChannelDesc<uint16_t>();
    case PoolFormat::kF32: break;
  }
  return cudaCreateChannelDesc<float>();
}

inline cudaResourceDesc PoolResource(cudaArray_t array) {
  cudaResourceDesc res;
  std::memset(&res, 0, sizeof res);
  res.resType = cudaResourceTypeArray;
  res.res.array.array = array;
  return res;
}

// filtered: the texture unit's trilinear filter (normalised reads for integer texels);
// otherwise point sampling, texels as stored.
inline cudaTextureDesc PoolTextureDesc(PoolFormat format, bool filtered) {
  cudaTextureDesc tex;
  std::memset(&tex, 0, sizeof tex);
  tex.addressMode[0] = tex.addressMode[1] = tex.addressMode[2] = cudaAddressModeClamp;
  tex.filterMode = filtered ? cudaFilterModeLinear : cudaFilterModePoint;
  tex.readMode = filtered && format != PoolFormat::kF32 ? cudaReadModeNormalizedFloat
                                                        : cudaReadModeElementType;
  tex.normalizedCoords = 0;
  return tex;
}

}  // namespace gvx
