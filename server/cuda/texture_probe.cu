// ProbeTexture: samples a small 3D texture with the texture unit exactly as the brick pool is
// set up (clamp addressing, linear filtering, normalised integer or float reads), so that
// gvx-render-check can compare the CPU sampler's emulation against the hardware texel by texel.
#include <cuda_runtime.h>

#include <cstring>

#include "server/core/backend.h"
#include "server/cuda/pool_texture.cuh"

namespace gvx {
namespace {

__global__ void ProbeKernel(cudaTextureObject_t tex, const float* xyz, float* out, uint32_t n) {
  const uint32_t i = blockIdx.x * blockDim.x + threadIdx.x;
  if (i < n) out[i] = tex3D<float>(tex, xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]);
}

}  // namespace

bool ProbeTexture(PoolFormat format, const uint32_t dims[3], const void* texels,
                  const std::vector<float>& xyz, std::vector<float>* out, std::string* err) {
  if (!CudaDeviceAvailable()) {
    *err = "no CUDA device";
    return false;
  }
  const cudaChannelFormatDesc desc = PoolChannelDesc(format);
  const uint32_t bpv = PoolFormatBytes(format);
  cudaArray_t array = nullptr;
  cudaTextureObject_t tex = 0;
  float *d_xyz = nullptr, *d_out = nullptr;
  const size_t n = xyz.size() / 3;
  cudaError_t e = cudaMalloc3DArray(&array, &desc, make_cudaExtent(dims[0], dims[1], dims[2]));
  if (e == cudaSuccess) {
    cudaMemcpy3DParms copy;
    std::memset(&copy, 0, sizeof copy);
    copy.srcPtr = make_cudaPitchedPtr(const_cast<void*>(texels), dims[0] * bpv, dims[0], dims[1]);
    copy.dstArray = array;
    copy.extent = make_cudaExtent(dims[0], dims[1], dims[2]);
    copy.kind = cudaMemcpyHostToDevice;
    e = cudaMemcpy3D(&copy);
  }
  if (e == cudaSuccess) {
    const cudaResourceDesc res = PoolResource(array);
    const cudaTextureDesc td = PoolTextureDesc(format, true);
    e = cudaCreateTextureObject(&tex, &res, &td, nullptr);
  }
  if (e == cudaSuccess) e = cudaMalloc(&d_xyz, xyz.size() * 4);
  if (e == cudaSuccess) e = cudaMalloc(&d_out, n * 4);
  if (e == cudaSuccess) e = cudaMemcpy(d_xyz, xyz.data(), xyz.size() * 4, cudaMemcpyHostToDevice);
  if (e == cudaSuccess) {
    ProbeKernel<<<uint32_t((n + 255) / 256), 256>>>(tex, d_xyz, d_out, uint32_t(n));
    e = cudaGetLastError();
  }
  out->resize(n);
  if (e == cudaSuccess) e = cudaMemcpy(out->data(), d_out, n * 4, cudaMemcpyDeviceToHost);
  if (tex) cudaDestroyTextureObject(tex);
  if (array) cudaFreeArray(array);
  if (d_xyz) cudaFree(d_xyz);
  if (d_out) cudaFree(d_out);
  if (e != cudaSuccess) {
    *err = cudaGetErrorString(e);
    return false;
  }
  return true;
}

}  // namespace gvx
