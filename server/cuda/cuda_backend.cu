// The CUDA back end: node pool and stamps in device memory, the brick pool as one 3D cudaArray
// atlas read through a texture object (hardware trilinear filtering, normalised 8/16-bit or
// float texels) and written through a surface object, the ray marcher as a kernel over the
// same RenderPixelMode as the CPU, the LRU and miss compaction with CUB (device_lru.cuh).
// Uploads are batched: one pinned staging copy, one host-to-device copy, one scatter kernel.
#include <cuda_runtime.h>

#include <cmath>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include "server/core/backend.h"
#include "server/core/ray_marcher.h"
#include "server/core/sub_blocks.h"
#include "server/cuda/device_lru.cuh"
#include "server/cuda/pool_texture.cuh"

namespace gvx {
namespace {

using cuda::Blocks;

// One kernel per mode: each gets the registers its own code needs (a single kernel over every
// mode is sized by the largest, iso's, and DVR ran at that occupancy). DVR with the texel
// gradient (GVX_CUDA_GRADIENT=1) runs 4 blocks of 128 threads per SM, 128 registers without
// spills (366 fps against 336 at 6 blocks and 326 at 5, side by side on an H200); with the
// texture unit's taps 6 blocks, 80 registers (633 against 606 fps on an H100;
// docs/benchmarks.md). The other modes run 5 blocks (iso's 96 registers fit).
#if !defined(GVX_DVR_MIN_BLOCKS)
#if GVX_CUDA_GRADIENT
#define GVX_DVR_MIN_BLOCKS 4
#else
#define GVX_DVR_MIN_BLOCKS 6
#endif
#endif
constexpr uint32_t kRenderBlockX = 16, kRenderBlockY = 8;
template <RenderMode M>
__global__ void __launch_bounds__(kRenderBlockX * kRenderBlockY, M == RenderMode::kDvr ? GVX_DVR_MIN_BLOCKS : 5)
    RenderKernel(RenderParams p) {
  const uint32_t x = blockIdx.x * blockDim.x + threadIdx.x;
  const uint32_t y = blockIdx.y * blockDim.y + threadIdx.y;
  if (x < p.width && y < p.height) RenderPixelMode<M>(p, x, y);
}

__global__ void WriteNodesKernel(const uint32_t* index, const Node* nodes, uint32_t n, Node* pool) {
  const uint32_t i = blockIdx.x * blockDim.x + threadIdx.x;
  if (i < n) pool[index[i]] = nodes[i];
}

// One block per brick: voxels of staging brick j into atlas slot list[j].
template <typename T>
__global__ void ScatterBricksKernel(const T* staging, const uint32_t* list, uint32_t side,
                                    uint32_t sx, uint32_t sy, uint32_t shift, cudaSurfaceObject_t surf) {
  const uint32_t j = blockIdx.x;
  const uint32_t slot = list[j];
  const uint32_t ox = (slot % sx) * side, oy = (slot / sx % sy) * side, oz = (slot / (sx * sy)) * side;
  const uint32_t n = side * side * side;
  const T* src = staging + size_t(j) * n;
  for (uint32_t i = threadIdx.x; i < n; i += blockDim.x) {
    const uint32_t x = i % side, y = (i / side) % side, z = i / (side * side);
    surf3Dwrite(ShiftTexel(src[i], shift), surf, int((ox + x) * sizeof(T)), int(oy + y), int(oz + z));
  }
}

// One block per brick, one thread per sub-block: the brick's occupancy grid.
template <typename T>
__global__ void SubRangeKernel(const T* staging, const uint32_t* list, uint32_t side, uint32_t apron,
                               uint32_t sub, uint32_t k, float* sub_range) {
  const uint32_t j = blockIdx.x, nsub = k * k * k;
  const T* src = staging + size_t(j) * side * side * side;
  float* out = sub_range + size_t(list[j]) * nsub * 2;
  for (uint32_t b = threadIdx.x; b < nsub; b += blockDim.x) SubBlockRange(src, side, apron, sub, k, b, out + 2 * b);
}


class CudaBackend : public Backend {
 public:
  ~CudaBackend() override { Free(); }
  std::string name() const override { return "cuda"; }

  Status Init(const PoolConfig& cfg) override {
    cfg_ = cfg;
    bpv_ = PoolFormatBytes(cfg.format);
    // GVX_TEXEL_SHIFT=0 stores the texels unshifted (for comparisons).
    const char* no_shift = std::getenv("GVX_TEXEL_SHIFT");
    shift_ = no_shift && std::string(no_shift) == "0" ? 0 : TexelShift(cfg.format, cfg.value_max_abs);
    GVX_CUDA_CHECK(cudaStreamCreateWithFlags(&stream_, cudaStreamNonBlocking));
    GVX_CUDA_CHECK(cudaEventCreate(&ev0_));
    GVX_CUDA_CHECK(cudaEventCreate(&ev1_));
    GVX_CUDA_CHECK(cudaMalloc(&nodes_, size_t(cfg.node_capacity) * sizeof(Node)));
    GVX_CUDA_CHECK(cudaMalloc(&node_brick_, size_t(cfg.node_capacity) * 4));
    GVX_CUDA_CHECK(cudaMalloc(&request_, cfg.node_capacity));
    GVX_CUDA_CHECK(cudaMemset(node_brick_, 0xFF, size_t(cfg.node_capacity) * 4));
    GVX_CUDA_CHECK(cudaMemset(request_, 0, cfg.node_capacity));
    GVX_RETURN_IF_ERROR(lru_.Init(cfg.slot_count, cfg.node_capacity, cfg.max_misses));
    // The atlas.
    const cudaChannelFormatDesc desc = PoolChannelDesc(cfg.format);
    for (int a = 0; a < 3; ++a) atlas_[a] = cfg.slots[a] * cfg.side;
    cudaExtent ext = make_cudaExtent(atlas_[0], atlas_[1], atlas_[2]);
    GVX_CUDA_CHECK(cudaMalloc3DArray(&array_, &desc, ext, cudaArraySurfaceLoadStore));
    const cudaResourceDesc res = PoolResource(array_);
    cudaTextureDesc tex = PoolTextureDesc(cfg.format, true);
    GVX_CUDA_CHECK(cudaCreateTextureObject(&texture_, &res, &tex, nullptr));
    // The same array point sampled, texels as stored (the software filter of sampler.h).
    tex = PoolTextureDesc(cfg.format, false);
    GVX_CUDA_CHECK(cudaCreateTextureObject(&texture_point_, &res, &tex, nullptr));
    GVX_CUDA_CHECK(cudaCreateSurfaceObject(&surface_, &res));
    // Upload staging: pinned host and device, max_uploads bricks.
    brick_bytes_ = size_t(cfg.side) * cfg.side * cfg.side * bpv_;
    GVX_CUDA_CHECK(cudaMallocHost(&h_staging_, brick_bytes_ * cfg.max_uploads));
    GVX_CUDA_CHECK(cudaMalloc(&d_staging_, brick_bytes_ * cfg.max_uploads));
    GVX_CUDA_CHECK(cudaMalloc(&d_upload_nodes_, size_t(cfg.max_uploads) * 4));
    // The evicted owners of each upload (LruAssign), m x 4 bytes back to the host per Upload.
    GVX_CUDA_CHECK(cudaMalloc(&d_evicted_, size_t(cfg.max_uploads) * 4));
    GVX_CUDA_CHECK(cudaMallocHost(&h_evicted_, size_t(cfg.max_uploads) * 4));
    GVX_CUDA_CHECK(cudaMalloc(&d_sub_range_, size_t(cfg.slot_count) * cfg.sub_k * cfg.sub_k * cfg.sub_k * 8));
    return Status::Ok();
  }

  void WriteNodes(const std::vector<uint32_t>& index, const std::vector<Node>& nodes) override {
    if (index.empty()) return;
    const uint32_t n = uint32_t(index.size());
    if (n > write_cap_) {
      if (d_write_idx_) cudaFree(d_write_idx_);
      if (d_write_nodes_) cudaFree(d_write_nodes_);
      write_cap_ = n * 2;
      cudaMalloc(&d_write_idx_, size_t(write_cap_) * 4);
      cudaMalloc(&d_write_nodes_, size_t(write_cap_) * sizeof(Node));
    }
    cudaMemcpyAsync(d_write_idx_, index.data(), size_t(n) * 4, cudaMemcpyHostToDevice, stream_);
    cudaMemcpyAsync(d_write_nodes_, nodes.data(), size_t(n) * sizeof(Node), cudaMemcpyHostToDevice, stream_);
    WriteNodesKernel<<<Blocks(n), 256, 0, stream_>>>(d_write_idx_, d_write_nodes_, n, nodes_);
    cudaStreamSynchronize(stream_);  // the host vectors may go away
  }

  void SetTransferFunction(const TfTable& t) override {
    if (d_tf_) cudaFree(d_tf_);
    if (d_tf_sum_) cudaFree(d_tf_sum_);
    cudaMalloc(&d_tf_, t.rgba.size() * 4);
    cudaMalloc(&d_tf_sum_, t.alpha_sum.size() * 4);
    cudaMemcpy(d_tf_, t.rgba.data(), t.rgba.size() * 4, cudaMemcpyHostToDevice);
    cudaMemcpy(d_tf_sum_, t.alpha_sum.data(), t.alpha_sum.size() * 4, cudaMemcpyHostToDevice);
    tf_ = t.View();
    tf_.rgba = d_tf_;
    tf_.alpha_sum = d_tf_sum_;
    tf_host_ = t;
    corr_step_ = -1;  // the corrected opacity follows on the next Render
  }

  // Device and pinned host buffers for images of px pixels.
  Status EnsurePixels(size_t px) {
    if (px <= pixels_) return Status::Ok();
    // Each buffer freed once (a second cudaFreeHost of h_value_ failed with "invalid argument",
    // which the kernel launch's check then reported: every larger image after the first size
    // failed on CUDA), and forgotten, so that a failed allocation leaves nothing to free twice.
    for (void** d : {reinterpret_cast<void**>(&d_color_), reinterpret_cast<void**>(&d_depth_),
                     reinterpret_cast<void**>(&d_value_)}) {
      if (*d) cudaFree(*d);
      *d = nullptr;
    }
    for (void** h : {reinterpret_cast<void**>(&h_color_), reinterpret_cast<void**>(&h_depth_),
                     reinterpret_cast<void**>(&h_value_)}) {
      if (*h) cudaFreeHost(*h);
      *h = nullptr;
    }
    pixels_ = 0;
    GVX_CUDA_CHECK(cudaMalloc(&d_color_, px * 4));
    GVX_CUDA_CHECK(cudaMalloc(&d_value_, px * 4));
    GVX_CUDA_CHECK(cudaMallocHost(&h_value_, px * 4));
    GVX_CUDA_CHECK(cudaMalloc(&d_depth_, px * 4));
    GVX_CUDA_CHECK(cudaMallocHost(&h_color_, px * 4));
    GVX_CUDA_CHECK(cudaMallocHost(&h_depth_, px * 4));
    pixels_ = px;
    return Status::Ok();
  }

  uint32_t* HostImageBuffer(size_t px) override { return EnsurePixels(px).ok() ? h_color_ : nullptr; }

  Status Render(RenderParams p, uint32_t* rgba, float* depth, float* value, double* ms) override {
    const size_t px = size_t(p.width) * p.height;
    GVX_RETURN_IF_ERROR(EnsurePixels(px));
    p.nodes = nodes_;
    p.node_brick = node_brick_;
    p.request = request_;
    p.slot_stamp = lru_.stamp;
    p.sub_range = d_sub_range_;
    p.sub_k = cfg_.sub_k;
    p.sub_size = cfg_.sub_size;
    p.pool = Pool();
    if (p.step_factor * p.min_spacing != corr_step_) {
      std::vector<float> corr;
      CorrectedAlpha(tf_host_, p.step_factor * p.min_spacing, kCorrectedLevels, &corr);
      if (d_alpha_corr_) cudaFree(d_alpha_corr_);
      GVX_CUDA_CHECK(cudaMalloc(&d_alpha_corr_, corr.size() * 4));
      GVX_CUDA_CHECK(cudaMemcpy(d_alpha_corr_, corr.data(), corr.size() * 4, cudaMemcpyHostToDevice));
      corr_step_ = p.step_factor * p.min_spacing;
    }
    p.tf = tf_;
    p.tf.alpha_corr = d_alpha_corr_;
    p.tf.corr_levels = kCorrectedLevels;
    p.color = d_color_;
    p.depth = depth ? d_depth_ : nullptr;
    p.value = value ? d_value_ : nullptr;
    dim3 block(kRenderBlockX, kRenderBlockY),
        grid((p.width + kRenderBlockX - 1) / kRenderBlockX, (p.height + kRenderBlockY - 1) / kRenderBlockY);
    GVX_CUDA_CHECK(cudaEventRecord(ev0_, stream_));
    WithMode(p.mode, [&](auto mode) { RenderKernel<decltype(mode)::kMode><<<grid, block, 0, stream_>>>(p); });
    GVX_CUDA_CHECK(cudaGetLastError());
    GVX_CUDA_CHECK(cudaEventRecord(ev1_, stream_));
    if (rgba) GVX_CUDA_CHECK(cudaMemcpyAsync(h_color_, d_color_, px * 4, cudaMemcpyDeviceToHost, stream_));
    if (depth) GVX_CUDA_CHECK(cudaMemcpyAsync(h_depth_, d_depth_, px * 4, cudaMemcpyDeviceToHost, stream_));
    if (value) GVX_CUDA_CHECK(cudaMemcpyAsync(h_value_, d_value_, px * 4, cudaMemcpyDeviceToHost, stream_));
    GVX_CUDA_CHECK(cudaStreamSynchronize(stream_));
    float t = 0;
    cudaEventElapsedTime(&t, ev0_, ev1_);
    if (ms) *ms = t;
    if (rgba && rgba != h_color_) std::memcpy(rgba, h_color_, px * 4);
    if (depth) std::memcpy(depth, h_depth_, px * 4);
    if (value) std::memcpy(value, h_value_, px * 4);
    return Status::Ok();
  }

  EndFrameResult EndFrame(uint32_t frame, uint32_t* misses) override {
    EndFrameResult r;
    cudaEventRecord(ev0_, stream_);
    Status s = lru_.Update(frame, stream_);
    if (s.ok()) s = lru_.CompactMisses(request_, stream_);
    cudaEventRecord(ev1_, stream_);
    if (s.ok()) s = lru_.ReadBack(stream_, &r.n_unused, &r.miss_count, misses);
    float t = 0;
    cudaEventElapsedTime(&t, ev0_, ev1_);
    r.lru_ms = t;
    last_error_ = s;
    return r;
  }

  uint8_t* StagingBuffer(size_t* bytes) override {
    *bytes = brick_bytes_ * cfg_.max_uploads;
    return h_staging_;
  }

  Status Upload(const uint8_t* bricks, const uint32_t* nodes, uint32_t m, uint32_t frame,
                uint32_t* evicted, double* ms) override {
    if (m == 0) return Status::Ok();
    if (m > cfg_.max_uploads) return Status::Error("upload batch larger than max_uploads");
    GVX_CUDA_CHECK(cudaEventRecord(ev0_, stream_));
    if (bricks != h_staging_) std::memcpy(h_staging_, bricks, brick_bytes_ * m);
    GVX_CUDA_CHECK(cudaMemcpyAsync(d_staging_, h_staging_, brick_bytes_ * m, cudaMemcpyHostToDevice, stream_));
    GVX_CUDA_CHECK(cudaMemcpyAsync(d_upload_nodes_, nodes, size_t(m) * 4, cudaMemcpyHostToDevice, stream_));
    switch (cfg_.format) {
      case PoolFormat::kU8: LaunchUploadKernels<uint8_t>(m); break;
      case PoolFormat::kI16: LaunchUploadKernels<int16_t>(m); break;
      case PoolFormat::kU16: LaunchUploadKernels<uint16_t>(m); break;
      case PoolFormat::kF32: LaunchUploadKernels<float>(m); break;
    }
    GVX_CUDA_CHECK(cudaGetLastError());
    lru_.Assign(d_upload_nodes_, node_brick_, m, frame, evicted ? d_evicted_ : nullptr, stream_);
    if (evicted)
      GVX_CUDA_CHECK(cudaMemcpyAsync(h_evicted_, d_evicted_, size_t(m) * 4, cudaMemcpyDeviceToHost,
                                     stream_));
    GVX_CUDA_CHECK(cudaEventRecord(ev1_, stream_));
    GVX_CUDA_CHECK(cudaStreamSynchronize(stream_));
    if (evicted) std::memcpy(evicted, h_evicted_, size_t(m) * 4);
    float t = 0;
    cudaEventElapsedTime(&t, ev0_, ev1_);
    if (ms) *ms = t;
    return Status::Ok();
  }

  Status Release(uint32_t m, uint32_t* evicted, double* ms) override {
    if (m == 0) return Status::Ok();
    if (m > cfg_.max_uploads) return Status::Error("release batch larger than max_uploads");
    GVX_CUDA_CHECK(cudaEventRecord(ev0_, stream_));
    lru_.Release(node_brick_, m, d_evicted_, stream_);
    GVX_CUDA_CHECK(cudaGetLastError());
    GVX_CUDA_CHECK(cudaMemcpyAsync(h_evicted_, d_evicted_, size_t(m) * 4, cudaMemcpyDeviceToHost, stream_));
    GVX_CUDA_CHECK(cudaEventRecord(ev1_, stream_));
    GVX_CUDA_CHECK(cudaStreamSynchronize(stream_));
    std::memcpy(evicted, h_evicted_, size_t(m) * 4);
    float t = 0;
    cudaEventElapsedTime(&t, ev0_, ev1_);
    if (ms) *ms = t;
    return Status::Ok();
  }

 private:
  // The occupancy grids and the scatter into the atlas of the m staged bricks (texel type T).
  template <typename T>
  void LaunchUploadKernels(uint32_t m) {
    const T* staged = static_cast<const T*>(static_cast<const void*>(d_staging_));
    const uint32_t nsub = cfg_.sub_k * cfg_.sub_k * cfg_.sub_k, sub_threads = nsub < 256 ? nsub : 256;
    SubRangeKernel<T><<<m, sub_threads, 0, stream_>>>(staged, lru_.list, cfg_.side, cfg_.apron, cfg_.sub_size,
                                                      cfg_.sub_k, d_sub_range_);
    ScatterBricksKernel<T><<<m, 256, 0, stream_>>>(staged, lru_.list, cfg_.side, cfg_.slots[0], cfg_.slots[1],
                                                   shift_, surface_);
  }

  BrickPoolView Pool() const {
    BrickPoolView v{};
    v.texture = uint64_t(texture_);
    v.texture_point = uint64_t(texture_point_);
    v.host = nullptr;
    for (int a = 0; a < 3; ++a) {
      v.atlas[a] = atlas_[a];
      v.slots[a] = cfg_.slots[a];
    }
    v.side = cfg_.side;
    v.format = cfg_.format;
    v.texel_scale = std::ldexp(1.0f, -int(shift_));
    return v;
  }

  void Free() {
    if (texture_) cudaDestroyTextureObject(texture_);
    if (texture_point_) cudaDestroyTextureObject(texture_point_);
    if (surface_) cudaDestroySurfaceObject(surface_);
    if (array_) cudaFreeArray(array_);
    for (void* p : {(void*)nodes_, (void*)node_brick_, (void*)request_, (void*)d_staging_,
                    (void*)d_upload_nodes_, (void*)d_evicted_, (void*)d_sub_range_, (void*)d_color_, (void*)d_depth_, (void*)d_value_, (void*)d_tf_,
                    (void*)d_tf_sum_, (void*)d_alpha_corr_, (void*)d_write_idx_, (void*)d_write_nodes_})
      if (p) cudaFree(p);
    if (h_staging_) cudaFreeHost(h_staging_);
    if (h_evicted_) cudaFreeHost(h_evicted_);
    if (h_color_) cudaFreeHost(h_color_);
    if (h_depth_) cudaFreeHost(h_depth_);
    if (h_value_) cudaFreeHost(h_value_);
    lru_.Free();
    if (stream_) cudaStreamDestroy(stream_);
  }

  PoolConfig cfg_;
  uint32_t shift_ = 0;  // TexelShift of the atlas's integer texels
  size_t bpv_ = 1, brick_bytes_ = 0, pixels_ = 0;
  uint32_t atlas_[3] = {0, 0, 0};
  cudaStream_t stream_ = nullptr;
  cudaEvent_t ev0_ = nullptr, ev1_ = nullptr;
  Node* nodes_ = nullptr;
  uint32_t* node_brick_ = nullptr;
  uint8_t* request_ = nullptr;
  cuda::DeviceLru lru_;
  cudaArray_t array_ = nullptr;
  cudaTextureObject_t texture_ = 0;
  cudaTextureObject_t texture_point_ = 0;
  cudaSurfaceObject_t surface_ = 0;
  uint8_t* h_staging_ = nullptr;
  uint8_t* d_staging_ = nullptr;
  uint32_t* d_upload_nodes_ = nullptr;
  uint32_t* d_evicted_ = nullptr;  // max_uploads entries (LruAssign's evicted owners)
  uint32_t* h_evicted_ = nullptr;  // pinned, the same
  float* d_sub_range_ = nullptr;
  uint32_t* d_color_ = nullptr;
  float* d_depth_ = nullptr;
  uint32_t* h_color_ = nullptr;
  float* h_depth_ = nullptr;
  float* d_value_ = nullptr;
  float* h_value_ = nullptr;
  float* d_tf_ = nullptr;
  float* d_tf_sum_ = nullptr;
  float* d_alpha_corr_ = nullptr;  // kCorrectedLevels * table size
  TfTable tf_host_;
  float corr_step_ = -1;
  uint32_t* d_write_idx_ = nullptr;
  Node* d_write_nodes_ = nullptr;
  uint32_t write_cap_ = 0;
  TransferFunctionView tf_{};
  Status last_error_;
};

}  // namespace

bool CudaDeviceAvailable() {
  int n = 0;
  return cudaGetDeviceCount(&n) == cudaSuccess && n > 0;
}

std::unique_ptr<Backend> MakeCudaBackend() {
  if (!CudaDeviceAvailable()) return nullptr;
  return std::unique_ptr<Backend>(new CudaBackend());
}

}  // namespace gvx
