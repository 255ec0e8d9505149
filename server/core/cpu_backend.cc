// The CPU back end: pools in host memory, the ray marcher and the LRU steps run on the CPU
// thread pool over the same GVX_HOSTDEV functions as the CUDA kernels. The brick pool keeps
// each slot's texels contiguous (see sampler.h), in memory the kernel is asked to back with
// huge pages, so that a ray's samples touch few pages.
#include <sys/mman.h>

#include <chrono>
#include <cstdlib>
#include <cstring>
#include <numeric>

#include "brickstore/core/thread_pool.h"
#include "server/core/backend.h"
#include "server/core/lru.h"
#include "server/core/ray_marcher.h"
#include "server/core/sub_blocks.h"

namespace gvx {
namespace {


double Ms(std::chrono::steady_clock::time_point a) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - a).count();
}

class CpuBackend : public Backend {
 public:
  std::string name() const override { return "cpu"; }

  Status Init(const PoolConfig& cfg) override {
    cfg_ = cfg;
    nodes_.assign(cfg.node_capacity, Node{kLeaf, kInfoOutside, 0, 0});
    node_brick_.assign(cfg.node_capacity, kNoBrick);
    request_.assign(cfg.node_capacity, 0);
    stamp_.assign(cfg.slot_count, 0);
    owner_.assign(cfg.slot_count, kNoBrick);
    list_.resize(cfg.slot_count);
    std::iota(list_.begin(), list_.end(), 0u);
    tmp_.resize(cfg.slot_count);
    sub_range_.assign(size_t(cfg.slot_count) * cfg.sub_k * cfg.sub_k * cfg.sub_k * 2, 0.0f);
    vis_words_ = (cfg.sub_k * cfg.sub_k * cfg.sub_k + 63) / 64;
    vis_valid_ = false;
    used_.resize(cfg.slot_count);
    scan_.resize(cfg.slot_count);
    bpv_ = PoolFormatBytes(cfg.format);
    brick_bytes_ = size_t(cfg.side) * cfg.side * cfg.side * bpv_;
    const size_t huge = size_t(2) << 20;
    // 64 bytes of padding after the last slot: the AVX2 gathers read 4 bytes per 2-byte texel.
    const size_t bytes = (size_t(cfg.slot_count) * brick_bytes_ + 64 + huge - 1) / huge * huge;
    pool_.reset(static_cast<uint8_t*>(std::aligned_alloc(huge, bytes)));
    if (!pool_)
      return Status::Error("cannot allocate a " + std::to_string(bytes >> 20) +
                           " MiB brick pool on the CPU (lower --cache-gb)");
#ifdef MADV_HUGEPAGE
    madvise(pool_.get(), bytes, MADV_HUGEPAGE);  // a hint; ignored where unsupported
#endif
    // Left untouched: a slot is read only after a brick was uploaded into it.
    return Status::Ok();
  }

  void WriteNodes(const std::vector<uint32_t>& index, const std::vector<Node>& nodes) override {
    for (size_t i = 0; i < index.size(); ++i) nodes_[index[i]] = nodes[i];
  }

  void SetTransferFunction(const TfTable& t) override {
    tf_ = t;
    corr_step_ = -1;     // the corrected opacity follows on the next Render
    vis_valid_ = false;  // and so do the sub-block visibility bits
  }

  uint32_t* HostImageBuffer(size_t px) override {
    if (scratch_.size() < px) scratch_.resize(px);
    return scratch_.data();
  }

  Status Render(RenderParams p, uint32_t* rgba, float* depth, float* value, double* ms) override {
    auto t0 = std::chrono::steady_clock::now();
    p.nodes = nodes_.data();
    p.node_brick = node_brick_.data();
    p.request = request_.data();
    p.slot_stamp = stamp_.data();
    p.sub_range = sub_range_.data();
    p.sub_k = cfg_.sub_k;
    p.sub_size = cfg_.sub_size;
    p.pool = Pool();
    if (p.mode == RenderMode::kDvr && cfg_.sub_k > 1) {
      if (!vis_valid_) {
        vis_.assign(size_t(cfg_.slot_count) * vis_words_, 0);
        ParallelFor(0, cfg_.slot_count, [&](int64_t s) { SlotVisibility(uint32_t(s)); }, 64);
        vis_valid_ = true;
      }
      p.sub_visible = vis_.data();
      p.sub_words = vis_words_;
    }
    if (p.step_factor * p.min_spacing != corr_step_) {
      corr_step_ = p.step_factor * p.min_spacing;  // the level-0 step in mm
      CorrectedAlpha(tf_, corr_step_, kCorrectedLevels, &alpha_corr_);
    }
    p.tf = tf_.View();
    p.tf.alpha_corr = alpha_corr_.data();
    p.tf.corr_levels = kCorrectedLevels;
    if (!rgba) rgba = HostImageBuffer(size_t(p.width) * p.height);  // not wanted back
    p.color = rgba;
    p.depth = depth;
    p.value = value;
    const uint32_t tile = 8;
    const uint32_t tx = (p.width + tile - 1) / tile, ty = (p.height + tile - 1) / tile;
    std::atomic<bool> stopped{false};
    WithMode(p.mode, [&](auto mode) {
      constexpr RenderMode M = decltype(mode)::kMode;
      ParallelFor(0, int64_t(tx) * ty, [&](int64_t t) {
        if (abandon_ && abandon_->load(std::memory_order_relaxed)) {
          stopped.store(true, std::memory_order_relaxed);
          return;  // the tiles left stay as they were: the caller drops this image
        }
        const uint32_t x0 = uint32_t(t % tx) * tile, y0 = uint32_t(t / tx) * tile;
        for (uint32_t y = y0; y < y0 + tile && y < p.height; ++y)
          for (uint32_t x = x0; x < x0 + tile && x < p.width; ++x) RenderPixelMode<M>(p, x, y);
      });
    });
    abandoned_ = stopped.load();
    if (ms) *ms = Ms(t0);
    return Status::Ok();
  }

  void SetAbandonFlag(const std::atomic<bool>* flag) override { abandon_ = flag; }
  bool Abandoned() const override { return abandoned_; }

  EndFrameResult EndFrame(uint32_t frame, uint32_t* misses) override {
    auto t0 = std::chrono::steady_clock::now();
    const uint32_t n = cfg_.slot_count;
    ParallelFor(0, n, [&](int64_t i) { LruFlag(list_.data(), stamp_.data(), frame, used_.data(), uint32_t(i)); }, 4096);
    uint32_t total = 0;
    for (uint32_t i = 0; i < n; ++i) {
      scan_[i] = total;
      total += used_[i];
    }
    EndFrameResult r;
    r.n_unused = n - total;
    ParallelFor(0, n, [&](int64_t i) {
      LruScatter(list_.data(), used_.data(), scan_.data(), r.n_unused, tmp_.data(), uint32_t(i));
    }, 4096);
    list_.swap(tmp_);
    uint32_t count = 0;
    for (uint32_t i = 0; i < cfg_.node_capacity; ++i) {
      if (request_[i]) {
        if (count < cfg_.max_misses) misses[count] = MissWord(i, request_[i]);
        ++count;
        request_[i] = 0;
      }
    }
    r.miss_count = count;
    r.lru_ms = Ms(t0);
    return r;
  }

  Status Upload(const uint8_t* bricks, const uint32_t* nodes, uint32_t m, uint32_t frame,
                uint32_t* evicted, double* ms) override {
    auto t0 = std::chrono::steady_clock::now();
    const uint32_t S = cfg_.side;
    const size_t brick_bytes = brick_bytes_;
    ParallelFor(0, m, [&](int64_t j) {
      const uint8_t* src = bricks + size_t(j) * brick_bytes;
      std::memcpy(pool_.get() + size_t(list_[size_t(j)]) * brick_bytes, src, brick_bytes);
      const uint32_t kk = cfg_.sub_k, nsub = kk * kk * kk;
      float* out = sub_range_.data() + size_t(list_[size_t(j)]) * nsub * 2;
      for (uint32_t b = 0; b < nsub; ++b) {
        switch (cfg_.format) {
          case PoolFormat::kU8: SubBlockRange(reinterpret_cast<const uint8_t*>(src), S, cfg_.apron, cfg_.sub_size, kk, b, out + 2 * b); break;
          case PoolFormat::kI16: SubBlockRange(reinterpret_cast<const int16_t*>(src), S, cfg_.apron, cfg_.sub_size, kk, b, out + 2 * b); break;
          case PoolFormat::kU16: SubBlockRange(reinterpret_cast<const uint16_t*>(src), S, cfg_.apron, cfg_.sub_size, kk, b, out + 2 * b); break;
          case PoolFormat::kF32: SubBlockRange(reinterpret_cast<const float*>(src), S, cfg_.apron, cfg_.sub_size, kk, b, out + 2 * b); break;
        }
      }
      if (vis_valid_) SlotVisibility(list_[size_t(j)]);
    });
    for (uint32_t j = 0; j < m; ++j)
      LruAssign(list_.data(), nodes, node_brick_.data(), owner_.data(), stamp_.data(), frame,
                evicted, j);
    RotateList(m);
    if (ms) *ms = Ms(t0);
    return Status::Ok();
  }

  Status Release(uint32_t m, uint32_t* evicted, double* ms) override {
    auto t0 = std::chrono::steady_clock::now();
    for (uint32_t j = 0; j < m; ++j) LruRelease(list_.data(), node_brick_.data(), owner_.data(), evicted, j);
    RotateList(m);
    if (ms) *ms = Ms(t0);
    return Status::Ok();
  }

 private:
  // After m uploads or releases: the head's m slots become the most recent (LruRotate).
  void RotateList(uint32_t m) {
    const uint32_t n = cfg_.slot_count;
    for (uint32_t i = 0; i < n; ++i) LruRotate(list_.data(), n, m, tmp_.data(), i);
    list_.swap(tmp_);
  }

  // The DVR visibility bits of slot s's sub-blocks under the current transfer function.
  void SlotVisibility(uint32_t s) {
    const uint32_t nsub = cfg_.sub_k * cfg_.sub_k * cfg_.sub_k;
    const float* r = sub_range_.data() + size_t(s) * nsub * 2;
    uint64_t* bits = vis_.data() + size_t(s) * vis_words_;
    const TransferFunctionView tf = tf_.View();
    for (uint32_t w = 0; w < vis_words_; ++w) bits[w] = 0;
    for (uint32_t b = 0; b < nsub; ++b)
      if (!TfInvisible(tf, r[2 * b], r[2 * b + 1])) bits[b >> 6] |= uint64_t(1) << (b & 63);
  }

  BrickPoolView Pool() const {
    BrickPoolView v{};
    v.texture = 0;
    v.host = pool_.get();
    v.side = cfg_.side;
    v.format = cfg_.format;
    v.texel_scale = 1.0f;  // texels as stored (TexelShift is the CUDA atlas's)
#if defined(GVX_HAVE_CPU_SIMD)
    v.cpu_simd = simd_ ? 1u : 0u;
#endif
    return v;
  }

  PoolConfig cfg_;
  std::vector<Node> nodes_;
  std::vector<uint32_t> node_brick_, stamp_, owner_, list_, tmp_, used_, scan_;
  std::vector<uint8_t> request_;
  struct FreeDeleter {
    void operator()(uint8_t* p) const { std::free(p); }
  };
  std::unique_ptr<uint8_t, FreeDeleter> pool_;  // slot s at s * brick_bytes_
  size_t brick_bytes_ = 0;
#if defined(GVX_HAVE_CPU_SIMD)
  // AVX2 spans unless the CPU lacks AVX2 or GVX_CPU_SIMD=0 (for comparisons).
  bool simd_ = simd::CpuHasAvx2() && !(std::getenv("GVX_CPU_SIMD") &&
                                       std::string(std::getenv("GVX_CPU_SIMD")) == "0");
#endif
  std::vector<uint32_t> scratch_;
  const std::atomic<bool>* abandon_ = nullptr;  // SetAbandonFlag
  bool abandoned_ = false;
  std::vector<float> sub_range_;
  std::vector<uint64_t> vis_;  // SlotVisibility bits, vis_words_ per slot
  uint32_t vis_words_ = 1;
  bool vis_valid_ = false;
  size_t bpv_ = 1;
  TfTable tf_;
  std::vector<float> alpha_corr_;
  float corr_step_ = -1;
};

}  // namespace

#if defined(GVX_HAVE_CPU_SIMD)
bool simd::CpuHasAvx2() { return __builtin_cpu_supports("avx2"); }
#endif

std::unique_ptr<Backend> MakeCpuBackend() { return std::unique_ptr<Backend>(new CpuBackend()); }

}  // namespace gvx
