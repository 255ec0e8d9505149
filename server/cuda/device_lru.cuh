// DeviceLru: the paper's GPU-side LRU on CUDA. After a frame: a flag pass over the usage list
// (LruFlag), an exclusive scan of the flags (CUB) and a scatter (LruScatter) — together two
// order-preserving stream compactions, unused first — and the compaction of the node request
// flags into the miss list (cub::DeviceSelect::Flagged) with its count. Only the count, the
// unused count and the list cross to the host. Uploads assign the head slots (LruAssign) and
// rotate the list (LruRotate); releases empty head slots (LruRelease); the evicted owners go
// back to the host. Device-only; one stream; not thread-safe.
#pragma once

#include <cuda_runtime.h>

#include <cstdint>
#include <cstring>
#include <cub/cub.cuh>
#include <thrust/iterator/counting_iterator.h>
#include <string>
#include <vector>

#include "brickstore/core/status.h"
#include "server/core/lru.h"

namespace gvx {
namespace cuda {

#define GVX_CUDA_CHECK(expr)                                                        \
  do {                                                                              \
    cudaError_t gvx_err_ = (expr);                                                  \
    if (gvx_err_ != cudaSuccess)                                                    \
      return ::gvx::Status::Error(std::string("CUDA: ") + cudaGetErrorString(gvx_err_) + \
                                  " at " + __FILE__ + ":" + std::to_string(__LINE__)); \
  } while (0)

static __global__ void LruFlagKernel(const uint32_t* list, const uint32_t* stamp, uint32_t frame,
                              uint32_t* used, uint32_t n) {
  const uint32_t i = blockIdx.x * blockDim.x + threadIdx.x;
  if (i < n) LruFlag(list, stamp, frame, used, i);
}

// counters[0] = n_unused, from the scan's last element.
static __global__ void LruCountKernel(const uint32_t* used, const uint32_t* scan, uint32_t n,
                               uint32_t* counters) {
  counters[0] = n - (scan[n - 1] + used[n - 1]);
}

static __global__ void LruScatterKernel(const uint32_t* list, const uint32_t* used, const uint32_t* scan,
                                 const uint32_t* counters, uint32_t* out, uint32_t n) {
  const uint32_t i = blockIdx.x * blockDim.x + threadIdx.x;
  if (i < n) LruScatter(list, used, scan, counters[0], out, i);
}

static __global__ void MissEncodeKernel(const uint32_t* idx, const uint32_t* count, const uint8_t* request,
                                 uint32_t max, uint32_t* words) {
  const uint32_t i = blockIdx.x * blockDim.x + threadIdx.x;
  const uint32_t n = count[0] < max ? count[0] : max;
  if (i < n) words[i] = MissWord(idx[i], request[idx[i]]);
}

static __global__ void LruAssignKernel(const uint32_t* list, const uint32_t* nodes, uint32_t* node_brick,
                                uint32_t* owner, uint32_t* stamp, uint32_t frame, uint32_t* evicted,
                                uint32_t m) {
  const uint32_t j = blockIdx.x * blockDim.x + threadIdx.x;
  if (j < m) LruAssign(list, nodes, node_brick, owner, stamp, frame, evicted, j);
}

static __global__ void LruReleaseKernel(const uint32_t* list, uint32_t* node_brick, uint32_t* owner,
                                        uint32_t* evicted, uint32_t m) {
  const uint32_t j = blockIdx.x * blockDim.x + threadIdx.x;
  if (j < m) LruRelease(list, node_brick, owner, evicted, j);
}

static __global__ void LruRotateKernel(const uint32_t* list, uint32_t n, uint32_t m, uint32_t* out) {
  const uint32_t i = blockIdx.x * blockDim.x + threadIdx.x;
  if (i < n) LruRotate(list, n, m, out, i);
}

inline uint32_t Blocks(uint32_t n, uint32_t t = 256) { return (n + t - 1) / t; }

struct DeviceLru {
  uint32_t n = 0, nodes = 0, max_misses = 0;
  uint32_t *list = nullptr, *tmp = nullptr, *used = nullptr, *scan = nullptr;
  uint32_t *stamp = nullptr, *owner = nullptr;
  uint32_t *counters = nullptr;   // [0] n_unused, [1] miss count
  uint32_t *miss_idx = nullptr, *miss_words = nullptr;
  void* cub_tmp = nullptr;
  size_t cub_bytes = 0;
  uint32_t* host_counters = nullptr;  // pinned
  uint32_t* host_words = nullptr;     // pinned

  Status Init(uint32_t slots, uint32_t node_capacity, uint32_t max_miss) {
    n = slots;
    nodes = node_capacity;
    max_misses = max_miss;
    GVX_CUDA_CHECK(cudaMalloc(&list, n * 4));
    GVX_CUDA_CHECK(cudaMalloc(&tmp, n * 4));
    GVX_CUDA_CHECK(cudaMalloc(&used, n * 4));
    GVX_CUDA_CHECK(cudaMalloc(&scan, n * 4));
    GVX_CUDA_CHECK(cudaMalloc(&stamp, n * 4));
    GVX_CUDA_CHECK(cudaMalloc(&owner, n * 4));
    GVX_CUDA_CHECK(cudaMalloc(&counters, 16));
    GVX_CUDA_CHECK(cudaMalloc(&miss_idx, size_t(nodes) * 4));
    GVX_CUDA_CHECK(cudaMalloc(&miss_words, size_t(max_misses) * 4));
    GVX_CUDA_CHECK(cudaMemset(stamp, 0, n * 4));
    GVX_CUDA_CHECK(cudaMemset(owner, 0xFF, n * 4));
    std::vector<uint32_t> iota(n);
    for (uint32_t i = 0; i < n; ++i) iota[i] = i;
    GVX_CUDA_CHECK(cudaMemcpy(list, iota.data(), n * 4, cudaMemcpyHostToDevice));
    size_t a = 0, b = 0;
    GVX_CUDA_CHECK(cub::DeviceScan::ExclusiveSum(nullptr, a, used, scan, int(n)));
    thrust::counting_iterator<uint32_t> it(0);
    GVX_CUDA_CHECK(cub::DeviceSelect::Flagged(nullptr, b, it, (const uint8_t*)nullptr, miss_idx,
                                              counters + 1, int(nodes)));
    cub_bytes = a > b ? a : b;
    GVX_CUDA_CHECK(cudaMalloc(&cub_tmp, cub_bytes));
    GVX_CUDA_CHECK(cudaMallocHost(&host_counters, 16));
    GVX_CUDA_CHECK(cudaMallocHost(&host_words, size_t(max_misses) * 4));
    return Status::Ok();
  }

  void Free() {
    for (void* p : {(void*)list, (void*)tmp, (void*)used, (void*)scan, (void*)stamp, (void*)owner,
                    (void*)counters, (void*)miss_idx, (void*)miss_words, cub_tmp})
      if (p) cudaFree(p);
    if (host_counters) cudaFreeHost(host_counters);
    if (host_words) cudaFreeHost(host_words);
  }

  // The LRU update: list becomes unused-then-used, both in their previous order.
  Status Update(uint32_t frame, cudaStream_t s) {
    LruFlagKernel<<<Blocks(n), 256, 0, s>>>(list, stamp, frame, used, n);
    size_t bytes = cub_bytes;
    GVX_CUDA_CHECK(cub::DeviceScan::ExclusiveSum(cub_tmp, bytes, used, scan, int(n), s));
    LruCountKernel<<<1, 1, 0, s>>>(used, scan, n, counters);
    LruScatterKernel<<<Blocks(n), 256, 0, s>>>(list, used, scan, counters, tmp, n);
    uint32_t* t = list;
    list = tmp;
    tmp = t;
    return Status::Ok();
  }

  // Compacts request flags into miss words and clears the flags.
  Status CompactMisses(uint8_t* request, cudaStream_t s) {
    size_t bytes = cub_bytes;
    thrust::counting_iterator<uint32_t> it(0);
    GVX_CUDA_CHECK(cub::DeviceSelect::Flagged(cub_tmp, bytes, it, request, miss_idx, counters + 1,
                                              int(nodes), s));
    MissEncodeKernel<<<Blocks(max_misses), 256, 0, s>>>(miss_idx, counters + 1, request, max_misses,
                                                         miss_words);
    GVX_CUDA_CHECK(cudaMemsetAsync(request, 0, nodes, s));
    return Status::Ok();
  }

  // Brings the counts and the (truncated) miss list to the host: two small copies.
  Status ReadBack(cudaStream_t s, uint32_t* n_unused, uint32_t* count, uint32_t* words_out) {
    GVX_CUDA_CHECK(cudaMemcpyAsync(host_counters, counters, 8, cudaMemcpyDeviceToHost, s));
    GVX_CUDA_CHECK(cudaStreamSynchronize(s));
    *n_unused = host_counters[0];
    *count = host_counters[1];
    const uint32_t k = *count < max_misses ? *count : max_misses;
    if (k) {
      GVX_CUDA_CHECK(cudaMemcpyAsync(host_words, miss_words, size_t(k) * 4, cudaMemcpyDeviceToHost, s));
      GVX_CUDA_CHECK(cudaStreamSynchronize(s));
      std::memcpy(words_out, host_words, size_t(k) * 4);
    }
    return Status::Ok();
  }

  // d_evicted: device array of m entries (LruAssign's evicted owners), or null.
  void Assign(const uint32_t* d_nodes, uint32_t* node_brick, uint32_t m, uint32_t frame,
              uint32_t* d_evicted, cudaStream_t s) {
    LruAssignKernel<<<Blocks(m), 256, 0, s>>>(list, d_nodes, node_brick, owner, stamp, frame,
                                              d_evicted, m);
    Rotate(m, s);
  }

  // After m uploads or releases: the head's m slots become the most recent (LruRotate).
  void Rotate(uint32_t m, cudaStream_t s) {
    LruRotateKernel<<<Blocks(n), 256, 0, s>>>(list, n, m, tmp);
    uint32_t* t = list;
    list = tmp;
    tmp = t;
  }

  // The m head slots give up their bricks (d_evicted: m entries, the nodes that lost them).
  void Release(uint32_t* node_brick, uint32_t m, uint32_t* d_evicted, cudaStream_t s) {
    LruReleaseKernel<<<Blocks(m), 256, 0, s>>>(list, node_brick, owner, d_evicted, m);
    Rotate(m, s);
  }
};

}  // namespace cuda
}  // namespace gvx
