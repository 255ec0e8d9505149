// Pre-filter engine. Each level keeps a window of z-slices; a new slice at level l (1) pairs
// with its even neighbour to make the next slice of level l+1 (2x2x2 mean) and (2) completes
// brick rows of level l, which are cut into bricks with aprons, summarised (min, max,
// constant), compressed and appended to the store in parallel. Ranges are closed over
// subtrees at the end, bottom-up, so that every brick bounds all finer data below it.
#include "brickstore/core/prefilter.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <limits>
#include <map>
#include <memory>
#include <condition_variable>
#include <deque>
#include <mutex>
#include <thread>
#include <vector>

#include "brickstore/core/codec.h"
#include "brickstore/core/json_writer.h"
#include "brickstore/core/progress.h"
#include "brickstore/core/store_writer.h"
#include "brickstore/core/thread_pool.h"

namespace gvx {
namespace {

constexpr uint32_t kReadAheadSlices = 8;

template <typename T>
struct Mean {
  // Mean of n values whose sum is s, rounded half away from zero.
  static T Of(int64_t s, int n) {
    if (s >= 0) return T((2 * s + n) / (2 * n));
    return T(-((-2 * s + n) / (2 * n)));
  }
};
template <>
struct Mean<float> {
  static float Of(double s, int n) { return float(s / n); }
};

// Slice buffers are filled completely right after allocation: skip vector's zero-fill.
template <typename T>
struct NoInitAllocator : std::allocator<T> {
  template <typename U>
  struct rebind {
    using other = NoInitAllocator<U>;
  };
  NoInitAllocator() = default;
  template <typename U>
  NoInitAllocator(const NoInitAllocator<U>&) {}
  template <typename U>
  void construct(U* p) noexcept {
    ::new (static_cast<void*>(p)) U;
  }
  template <typename U, typename... Args>
  void construct(U* p, Args&&... args) {
    ::new (static_cast<void*>(p)) U(std::forward<Args>(args)...);
  }
};
template <typename T>
using Plane = std::vector<T, NoInitAllocator<T>>;

template <typename T>
using Acc = typename std::conditional<std::is_same<T, float>::value, double, int64_t>::type;

// Min and max of a contiguous buffer: one long loop the compiler vectorises; built twice, for
// the baseline ISA and for AVX2 (unsigned 16-bit min/max need SSE4.1 or later), picked once at
// run time.
template <typename T>
inline void MinMaxLoop(const T* p, size_t n, T* lo, T* hi) {
  T a = *lo, b = *hi;
  for (size_t i = 0; i < n; ++i) {
    a = p[i] < a ? p[i] : a;
    b = p[i] > b ? p[i] : b;
  }
  *lo = a;
  *hi = b;
}
#if defined(__x86_64__) && defined(__GNUC__)
template <typename T>
__attribute__((target("avx2"))) void MinMaxAvx2(const T* p, size_t n, T* lo, T* hi) {
  MinMaxLoop(p, n, lo, hi);
}
#endif
// Copies one stored row; the common stored sides get a fixed-size copy the compiler inlines
// (a libc call per 68-byte row was the largest single cost).
template <typename T>
inline void CopyRow(T* dst, const T* src, int64_t n) {
  switch (n) {
    case 18: std::memcpy(dst, src, 18 * sizeof(T)); break;
    case 34: std::memcpy(dst, src, 34 * sizeof(T)); break;
    case 66: std::memcpy(dst, src, 66 * sizeof(T)); break;
    default: std::memcpy(dst, src, size_t(n) * sizeof(T)); break;
  }
}

template <typename T>
void MinMax(const T* p, size_t n, T* lo, T* hi) {
#if defined(__x86_64__) && defined(__GNUC__)
  static const bool avx2 = __builtin_cpu_supports("avx2");
  if (avx2) return MinMaxAvx2(p, n, lo, hi);
#endif
  MinMaxLoop(p, n, lo, hi);
}

template <typename T>
class Pyramid {
 public:
  Pyramid(const PyramidGeometry& pyr, const PrefilterOptions& opt, StoreWriter* writer,
          DType dtype)
      : pyr_(pyr), opt_(opt), writer_(writer), dtype_(dtype) {
    for (uint32_t v = 0; v < pyr.variants; ++v) {
      levels_[v].resize(pyr.num_levels);
      for (uint32_t l = 0; l < pyr.num_levels; ++l) levels_[v][l].geo = &pyr.levels[l];
    }
    const uint64_t budget = uint64_t(opt.memory_gb * (1ull << 30));
    const uint64_t per_brick = pyr.stored_voxels() * sizeof(T) * 3;
    batch_ = std::max<uint64_t>(4, std::min<uint64_t>(4096, budget / 4 / per_brick));
  }

  // Slice z of `level` in pyramid `v` (level 0: the input, pushed as the mean; it feeds level 1
  // of every variant).
  Status Push(BrickVariant v, uint32_t level, uint32_t z, std::shared_ptr<Plane<T>> slice) {
    Level& L = levels_[uint32_t(v)][level];
    const LevelGeometry& g = *L.geo;
    // (1) the next level's slice, from the pair (z-1, z) or the last, odd one alone.
    if (level + 1 < pyr_.num_levels) {
      if (z % 2 == 0 && z + 1 < g.dims[2]) {
        L.pending = slice;
      } else {
        const bool pair = z % 2 == 1;
        const Plane<T>* a = pair ? L.pending.get() : slice.get();
        L.pending.reset();
        // Level 0 is every variant's: its pairs make level 1 of each pyramid.
        const uint32_t v0 = level == 0 ? 0 : uint32_t(v);
        const uint32_t v1 = level == 0 ? pyr_.variants : uint32_t(v) + 1;
        for (uint32_t w = v0; w < v1; ++w) {
          std::shared_ptr<Plane<T>> up;
          switch (BrickVariant(w)) {
            case BrickVariant::kMean: up = Reduce(g, *a, *slice, pair); break;
            case BrickVariant::kMax: up = ReduceExtreme<true>(g, *a, *slice, pair); break;
            case BrickVariant::kMin: up = ReduceExtreme<false>(g, *a, *slice, pair); break;
          }
          GVX_RETURN_IF_ERROR(Push(BrickVariant(w), level + 1, z / 2, std::move(up)));
        }
      }
    }
    // (2) brick rows of this level that are now complete.
    L.slices[z] = std::move(slice);
    const uint32_t N = pyr_.brick_size, A = pyr_.apron;
    while (L.next_row < g.bricks[2]) {
      uint32_t need = std::min<uint32_t>((L.next_row + 1) * N + A - 1, g.dims[2] - 1);
      if (z < need) break;
      GVX_RETURN_IF_ERROR(EmitRow(v, level, L.next_row));
      ++L.next_row;
      int64_t keep_from = int64_t(L.next_row) * N - A;
      while (!L.slices.empty() && int64_t(L.slices.begin()->first) < keep_from)
        L.slices.erase(L.slices.begin());
    }
    return Status::Ok();
  }

  bool Complete() const {
    for (uint32_t v = 0; v < pyr_.variants; ++v)
      for (uint32_t l = v == 0 ? 0 : 1; l < pyr_.num_levels; ++l)
        if (levels_[v][l].next_row != levels_[v][l].geo->bricks[2]) return false;
    return true;
  }

  // Bricks written as constant and payload bytes, per variant (level 0 counts as the mean's).
  uint64_t constant_bricks(BrickVariant v) const { return constant_[uint32_t(v)].load(); }
  uint64_t stored_bytes(BrickVariant v) const { return stored_[uint32_t(v)].load(); }

 private:
  struct Level {
    const LevelGeometry* geo;
    std::map<uint32_t, std::shared_ptr<Plane<T>>> slices;
    std::shared_ptr<Plane<T>> pending;
    uint32_t next_row = 0;
  };

  std::shared_ptr<Plane<T>> Reduce(const LevelGeometry& g, const Plane<T>& a,
                                         const Plane<T>& b, bool pair) {
    const uint32_t dx = g.dims[0], dy = g.dims[1];
    const uint32_t ux = (dx + 1) / 2, uy = (dy + 1) / 2;
    auto out = std::make_shared<Plane<T>>(size_t(ux) * uy);
    ParallelFor(0, uy, [&](int64_t y) {
      const uint32_t y0 = uint32_t(2 * y), y1 = std::min<uint32_t>(y0 + 1, dy - 1);
      const int ny = (y1 != y0) ? 2 : 1;
      uint32_t x = 0;
      if constexpr (std::is_unsigned<T>::value) {
        if (pair && ny == 2) {
        // All eight voxels exist for x < dx / 2: a branch-free loop the compiler vectorises.
        // For s >= 0 and n = 8 the rounding rule (2s + n) / (2n) is (s + 4) / 8.
        const T *a0 = a.data() + size_t(y0) * dx, *a1 = a.data() + size_t(y1) * dx;
        const T *b0 = b.data() + size_t(y0) * dx, *b1 = b.data() + size_t(y1) * dx;
        T* o = out->data() + size_t(y) * ux;
        const uint32_t full = dx / 2;
        for (; x < full; ++x) {
          const uint32_t s = uint32_t(a0[2 * x]) + a0[2 * x + 1] + a1[2 * x] + a1[2 * x + 1] +
                             b0[2 * x] + b0[2 * x + 1] + b1[2 * x] + b1[2 * x + 1];
          o[x] = T((s + 4) >> 3);
        }
        }
      }
      for (; x < ux; ++x) {
        const uint32_t x0 = 2 * x, x1 = std::min<uint32_t>(x0 + 1, dx - 1);
        const int nx = (x1 != x0) ? 2 : 1;
        Acc<T> s = 0;
        const Plane<T>* planes[2] = {&a, &b};
        const int nz = pair ? 2 : 1;
        for (int p = 0; p < nz; ++p) {
          const Plane<T>& v = *planes[pair ? p : 1];
          s += Acc<T>(v[size_t(y0) * dx + x0]);
          if (nx == 2) s += Acc<T>(v[size_t(y0) * dx + x1]);
          if (ny == 2) {
            s += Acc<T>(v[size_t(y1) * dx + x0]);
            if (nx == 2) s += Acc<T>(v[size_t(y1) * dx + x1]);
          }
        }
        (*out)[size_t(y) * ux + x] = Mean<T>::Of(s, nx * ny * nz);
      }
    }, 8);
    return out;
  }

  // The max (kMax) or min of the existing voxels among 2v, 2v+1 on each axis. Repeating an
  // edge voxel where 2v+1 lies outside the level leaves a max or min unchanged, so the edge
  // indices are clamped instead of counted, and one branch-free loop serves every row.
  template <bool kMax>
  std::shared_ptr<Plane<T>> ReduceExtreme(const LevelGeometry& g, const Plane<T>& a,
                                          const Plane<T>& b, bool pair) {
    const uint32_t dx = g.dims[0], dy = g.dims[1];
    const uint32_t ux = (dx + 1) / 2, uy = (dy + 1) / 2;
    auto out = std::make_shared<Plane<T>>(size_t(ux) * uy);
    const Plane<T>& first = pair ? a : b;  // the last, odd slice alone: b twice
    ParallelFor(0, uy, [&](int64_t y) {
      const uint32_t y0 = uint32_t(2 * y), y1 = std::min<uint32_t>(y0 + 1, dy - 1);
      const T *a0 = first.data() + size_t(y0) * dx, *a1 = first.data() + size_t(y1) * dx;
      const T *b0 = b.data() + size_t(y0) * dx, *b1 = b.data() + size_t(y1) * dx;
      T* o = out->data() + size_t(y) * ux;
      auto e = [](T p, T q) { return kMax ? (p > q ? p : q) : (p < q ? p : q); };
      const uint32_t full = dx / 2;
      for (uint32_t x = 0; x < full; ++x)
        o[x] = e(e(e(a0[2 * x], a0[2 * x + 1]), e(a1[2 * x], a1[2 * x + 1])),
                 e(e(b0[2 * x], b0[2 * x + 1]), e(b1[2 * x], b1[2 * x + 1])));
      if (full < ux) {  // odd dx: the last column alone
        const uint32_t x0 = dx - 1;
        o[full] = e(e(a0[x0], a1[x0]), e(b0[x0], b1[x0]));
      }
    }, 8);
    return out;
  }

  Status EmitRow(BrickVariant v, uint32_t level, uint32_t bz) {
    Level& L = levels_[uint32_t(v)][level];
    const LevelGeometry& g = *L.geo;
    const int64_t N = pyr_.brick_size, A = pyr_.apron, S = pyr_.stored_side();
    // Slice pointers for stored z = 0..S-1 (clamped to the level).
    std::vector<const T*> zs(static_cast<size_t>(S));
    for (int64_t k = 0; k < S; ++k) {
      int64_t z = std::clamp<int64_t>(int64_t(bz) * N - A + k, 0, int64_t(g.dims[2]) - 1);
      auto it = L.slices.find(uint32_t(z));
      if (it == L.slices.end()) return Status::Error("internal: slice missing in pre-filter");
      zs[size_t(k)] = it->second->data();
    }
    const int64_t per_row = int64_t(g.bricks[0]) * g.bricks[1];
    std::mutex err_mu;
    Status err;
    for (int64_t b0 = 0; b0 < per_row; b0 += int64_t(batch_)) {
      const int64_t b1 = std::min<int64_t>(per_row, b0 + int64_t(batch_));
      ParallelFor(b0, b1, [&](int64_t b) {
        const uint32_t bx = uint32_t(b % g.bricks[0]), by = uint32_t(b / g.bricks[0]);
        Status s = EmitBrick(BrickKey{level, bx, by, bz, v}, zs);
        if (!s.ok()) {
          std::lock_guard<std::mutex> lock(err_mu);
          if (err.ok()) err = s;
        }
      });
      if (!err.ok()) return err;
    }
    return Status::Ok();
  }

  Status EmitBrick(const BrickKey& key, const std::vector<const T*>& zs) {
    const LevelGeometry& g = pyr_.levels[key.level];
    const uint32_t bx = key.x, by = key.y;
    const int64_t N = pyr_.brick_size, A = pyr_.apron, S = pyr_.stored_side();
    thread_local std::vector<T> brick;
    thread_local std::vector<uint8_t> packed;
    thread_local std::vector<uint32_t> xs;
    brick.resize(size_t(S * S * S));
    xs.resize(size_t(S));
    for (int64_t i = 0; i < S; ++i)
      xs[size_t(i)] = uint32_t(std::clamp<int64_t>(int64_t(bx) * N - A + i, 0, g.dims[0] - 1));
    const bool interior_x = int64_t(bx) * N - A >= 0 && int64_t(bx) * N - A + S <= g.dims[0];
    T lo = std::numeric_limits<T>::max(), hi = std::numeric_limits<T>::lowest();
    T* dst = brick.data();
    for (int64_t k = 0; k < S; ++k) {
      const T* plane = zs[size_t(k)];
      for (int64_t j = 0; j < S; ++j) {
        const int64_t y = std::clamp<int64_t>(int64_t(by) * N - A + j, 0, g.dims[1] - 1);
        const T* row = plane + size_t(y) * g.dims[0];
        if (interior_x) {
          CopyRow(dst, row + xs[0], S);
        } else {
          for (int64_t i = 0; i < S; ++i) dst[i] = row[xs[size_t(i)]];
        }
        dst += S;
      }
    }
    MinMax(brick.data(), brick.size(), &lo, &hi);
    const uint64_t index = pyr_.EntryIndex(key);
    const uint32_t vi = uint32_t(key.variant);
    BrickEntry& e = writer_->entry(index);
    e.min = float(lo);
    e.max = float(hi);
    if (lo == hi) {
      e.flags = kConstant;
      e.value = float(lo);
      e.codec = uint8_t(Codec::kNone);
      constant_[vi].fetch_add(1);
      return Status::Ok();
    }
    const size_t raw = brick.size() * sizeof(T);
    Codec c = opt_.codec;
    if (c != Codec::kNone) {
      if (!Compress(c, opt_.codec_level, brick.data(), raw, &packed) || packed.size() >= raw)
        c = Codec::kNone;
    }
    e.codec = uint8_t(c);
    if (c == Codec::kNone) {
      stored_[vi].fetch_add(raw);
      return writer_->PutPayload(index, reinterpret_cast<const uint8_t*>(brick.data()), raw);
    }
    stored_[vi].fetch_add(packed.size());
    return writer_->PutPayload(index, packed.data(), packed.size());
  }

  const PyramidGeometry& pyr_;
  const PrefilterOptions& opt_;
  StoreWriter* writer_;
  DType dtype_;
  std::vector<Level> levels_[kVariantsWithExtremes];  // [variant][level]; level 0: mean only
  uint64_t batch_ = 64;
  std::atomic<uint64_t> constant_[kVariantsWithExtremes] = {};
  std::atomic<uint64_t> stored_[kVariantsWithExtremes] = {};
};

// Closes ranges over subtrees, bottom-up, within each variant's pyramid (level 0, shared, is
// every pyramid's), and marks subtree-constant bricks.
// REQUIRES: level 0 shared into every variant (StoreWriter::ShareLevel0).
void CloseRanges(const PyramidGeometry& pyr, StoreWriter* w) {
  for (uint32_t v = 0; v < pyr.variants; ++v) {
    const BrickVariant var = BrickVariant(v);
    for (uint32_t l = 1; l < pyr.num_levels; ++l) {
      const LevelGeometry& g = pyr.levels[l];
      const LevelGeometry& c = pyr.levels[l - 1];
      for (uint32_t z = 0; z < g.bricks[2]; ++z)
        for (uint32_t y = 0; y < g.bricks[1]; ++y)
          for (uint32_t x = 0; x < g.bricks[0]; ++x) {
            BrickEntry& e = w->entry(pyr.EntryIndex({l, x, y, z, var}));
            for (uint32_t dz = 0; dz < 2; ++dz)
              for (uint32_t dy = 0; dy < 2; ++dy)
                for (uint32_t dx = 0; dx < 2; ++dx) {
                  uint32_t cx = 2 * x + dx, cy = 2 * y + dy, cz = 2 * z + dz;
                  if (cx >= c.bricks[0] || cy >= c.bricks[1] || cz >= c.bricks[2]) continue;
                  const BrickEntry& ce = w->entry(pyr.EntryIndex({l - 1, cx, cy, cz, var}));
                  e.min = std::min(e.min, ce.min);
                  e.max = std::max(e.max, ce.max);
                }
          }
    }
  }
  for (uint64_t i = 0; i < pyr.entry_count(); ++i) {
    BrickEntry& e = w->entry(i);
    if (e.min == e.max) e.flags |= kSubtreeConstant;
  }
}

// Slices read ahead of the pyramid by a reader thread, each into its own buffer (handed to the
// pyramid without a copy), so that input I/O overlaps brick cutting and compression.
template <typename T>
class SliceReader {
 public:
  SliceReader(SlabSource& src, uint32_t ahead) : src_(src), ahead_(ahead) {
    if (src.ReadAheadSafe()) thread_ = std::thread([this] { Loop(); });
  }
  ~SliceReader() {
    if (!thread_.joinable()) return;
    {
      std::lock_guard<std::mutex> lock(mu_);
      stop_ = true;
    }
    cv_.notify_all();
    thread_.join();
  }
  // The next slice in z order, or null with *err set when reading failed.
  std::shared_ptr<Plane<T>> Next(Status* err) {
    if (!thread_.joinable()) {  // a source that must be read on this thread
      const VolumeInfo& info = src_.info();
      auto slice = std::make_shared<Plane<T>>(size_t(info.dims[0]) * info.dims[1]);
      Status s = src_.ReadSlices(next_z_++, 1, slice->data());
      if (!s.ok()) {
        *err = s;
        return nullptr;
      }
      return slice;
    }
    std::unique_lock<std::mutex> lock(mu_);
    cv_.wait(lock, [&] { return !queue_.empty() || !err_.ok(); });
    if (queue_.empty()) {
      *err = err_;
      return nullptr;
    }
    auto s = std::move(queue_.front());
    queue_.pop_front();
    cv_.notify_all();
    return s;
  }

 private:
  void Loop() {
    const VolumeInfo& info = src_.info();
    const size_t slice_voxels = size_t(info.dims[0]) * info.dims[1];
    for (uint32_t z = 0; z < info.dims[2]; ++z) {
      {
        std::unique_lock<std::mutex> lock(mu_);
        cv_.wait(lock, [&] { return stop_ || queue_.size() < ahead_; });
        if (stop_) return;
      }
      auto slice = std::make_shared<Plane<T>>(slice_voxels);
      Status s = src_.ReadSlices(z, 1, slice->data());
      std::lock_guard<std::mutex> lock(mu_);
      if (!s.ok()) {
        err_ = s;
        cv_.notify_all();
        return;
      }
      queue_.push_back(std::move(slice));
      cv_.notify_all();
    }
  }

  SlabSource& src_;
  const uint32_t ahead_;
  std::mutex mu_;
  std::condition_variable cv_;
  std::deque<std::shared_ptr<Plane<T>>> queue_;
  Status err_;
  bool stop_ = false;
  uint32_t next_z_ = 0;
  std::thread thread_;
};

struct RunCounts {
  uint64_t constant[kVariantsWithExtremes] = {};  // constant bricks per variant
  uint64_t stored[kVariantsWithExtremes] = {};    // payload bytes per variant
};

template <typename T>
Status Run(SlabSource& src, const PyramidGeometry& pyr, const PrefilterOptions& opt,
           StoreWriter* writer, Progress* progress, RunCounts* counts) {
  const VolumeInfo& info = src.info();
  Pyramid<T> pyramid(pyr, opt, writer, info.dtype);
  const size_t slice_voxels = size_t(info.dims[0]) * info.dims[1];
  SliceReader<T> reader(src, kReadAheadSlices);
  for (uint32_t z = 0; z < info.dims[2]; ++z) {
    Status err;
    auto slice = reader.Next(&err);
    if (!slice) return err;
    if (std::is_same<T, float>::value) {
      for (size_t i = 0; i < slice_voxels; ++i)
        if (!std::isfinite(double((*slice)[i])))
          return Status::Error("input contains NaN or infinite values at slice " +
                               std::to_string(z));
    }
    GVX_RETURN_IF_ERROR(pyramid.Push(BrickVariant::kMean, 0, z, std::move(slice)));
    progress->Update(z + 1, info.dims[2]);
  }
  if (!pyramid.Complete()) return Status::Error("internal: pyramid incomplete after input");
  for (uint32_t v = 0; v < pyr.variants; ++v) {
    counts->constant[v] = pyramid.constant_bricks(BrickVariant(v));
    counts->stored[v] = pyramid.stored_bytes(BrickVariant(v));
  }
  return Status::Ok();
}

// The render core inverts the voxel-to-patient matrix. OpenInput checks it too, naming the
// input file; this catches any other source before the output is created.
Status CheckGeometry(const VolumeInfo& info) {
  const std::string why = GeometryProblem(info);
  if (!why.empty()) return Status::Error("singular input geometry: " + why);
  return Status::Ok();
}

}  // namespace

uint64_t PrefilterMemoryBytes(const VolumeInfo& info, const PrefilterOptions& opt) {
  PyramidGeometry pyr;
  if (!ComputePyramid(info.dims, opt.brick_size, opt.apron, &pyr)) return 0;
  const uint64_t bpv = DTypeSize(info.dtype);
  uint64_t total = 0;
  for (uint32_t l = 0; l < pyr.num_levels; ++l) {
    const LevelGeometry& g = pyr.levels[l];
    // window of N + 2A + 2 slices plus the pending one, per pyramid (level 0 is shared)
    const uint64_t pyramids = (l > 0 && opt.extremes) ? kVariantsWithExtremes : 1;
    total += pyramids * uint64_t(g.dims[0]) * g.dims[1] * bpv *
             (opt.brick_size + 2 * opt.apron + 3);
  }
  const uint64_t slice0 = uint64_t(info.dims[0]) * info.dims[1] * bpv;
  total += slice0 * (kReadAheadSlices + 1);  // slices read ahead
  total += uint64_t(opt.memory_gb * (1ull << 30)) / 4;  // in-flight bricks, at most
  // Each worker thread's own brick and compressed-output buffers (EmitBrick), which live as
  // long as the thread: at brick 256 and float32 about 137 MB a thread.
  total += uint64_t(ThreadPool::Default().size()) * 2 * pyr.stored_voxels() * bpv;
  // The brick index the writer holds until the commit (32 bytes an entry, every pyramid,
  // level 0 repeated in each): at brick 4 on 1024^3, 19,173,961 bricks a pyramid, 0.61 GB for
  // the mean alone and 1.84 GB with the max and min pyramids.
  pyr.variants = opt.extremes ? kVariantsWithExtremes : kVariantsMeanOnly;
  total += pyr.entry_count() * sizeof(BrickEntry);
  return total;
}

std::string BuildMetadataJson(const VolumeInfo& info, const PyramidGeometry& pyr,
                              const PrefilterOptions& opt, const PrefilterStats& stats,
                              const std::vector<std::pair<std::string, std::string>>& extra) {
  JsonWriter j;
  j.BeginObject();
  j.Key("format").String("gvx-brick-store");
  j.Key("version").UInt(pyr.variants > kVariantsMeanOnly ? kStoreVersion : kStoreVersionMeanOnly);
  j.Key("variants").BeginArray();
  for (uint32_t v = 0; v < pyr.variants; ++v) j.String(VariantName(BrickVariant(v)));
  j.EndArray();
  j.Key("dims").BeginArray().UInt(info.dims[0]).UInt(info.dims[1]).UInt(info.dims[2]).EndArray();
  j.Key("dtype").String(DTypeName(info.dtype));
  j.Key("spacing").BeginArray();
  for (int a = 0; a < 3; ++a) j.Number(info.Spacing(a));
  j.EndArray();
  j.Key("origin").BeginArray();
  for (int a = 0; a < 3; ++a) j.Number(info.Origin(a));
  j.EndArray();
  j.Key("direction").BeginArray();  // row-major 3x3, columns are the voxel axes in LPS
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) j.Number(info.Direction(r, c));
  j.EndArray();
  j.Key("patient_matrix").BeginArray();
  for (double v : info.patient_matrix) j.Number(v);
  j.EndArray();
  j.Key("coordinate_system").String("LPS");
  j.Key("brick_size").UInt(pyr.brick_size);
  j.Key("apron").UInt(pyr.apron);
  j.Key("codec").String(CodecName(opt.codec));
  j.Key("levels").BeginArray();
  for (uint32_t l = 0; l < pyr.num_levels; ++l) {
    const LevelGeometry& g = pyr.levels[l];
    j.BeginObject();
    j.Key("dims").BeginArray().UInt(g.dims[0]).UInt(g.dims[1]).UInt(g.dims[2]).EndArray();
    j.Key("bricks").BeginArray().UInt(g.bricks[0]).UInt(g.bricks[1]).UInt(g.bricks[2]).EndArray();
    j.EndObject();
  }
  j.EndArray();
  j.Key("value_range").BeginArray().Number(info.value_min).Number(info.value_max).EndArray();
  if (info.has_window) {
    j.Key("window").BeginObject();
    j.Key("center").Number(info.window_center);
    j.Key("width").Number(info.window_width);
    j.EndObject();
  }
  j.Key("rescale").BeginObject();
  j.Key("slope").Number(info.rescale_slope);
  j.Key("intercept").Number(info.rescale_intercept);
  j.EndObject();
  j.Key("modality").String(info.modality);
  j.Key("description").String(info.description);
  j.Key("source_format").String(info.source_format);
  if (!info.notes.empty()) {
    j.Key("notes").BeginArray();
    for (const std::string& n : info.notes) j.String(n);
    j.EndArray();
  }
  j.Key("brick_counts").BeginObject();
  j.Key("total").UInt(stats.total_bricks);
  j.Key("constant").UInt(stats.constant_bricks);
  j.Key("stored").UInt(stats.total_bricks - stats.constant_bricks);
  j.Key("stored_bytes").UInt(stats.stored_bytes - stats.extreme_stored_bytes);
  j.EndObject();
  if (pyr.variants > kVariantsMeanOnly) {
    // The max and min bricks of levels >= 1 (level 0 is the mean's, counted above).
    j.Key("extreme_brick_counts").BeginObject();
    j.Key("total").UInt(stats.extreme_bricks);
    j.Key("constant").UInt(stats.extreme_constant_bricks);
    j.Key("stored").UInt(stats.extreme_bricks - stats.extreme_constant_bricks);
    j.Key("stored_bytes").UInt(stats.extreme_stored_bytes);
    j.EndObject();
  }
  if (!extra.empty()) {
    j.Key("extra").BeginObject();
    for (const auto& kv : extra) j.Key(kv.first).String(kv.second);
    j.EndObject();
  }
  j.EndObject();
  return j.str();
}

Status Prefilter(SlabSource& source, const std::string& out_path, const PrefilterOptions& opt,
                 PrefilterStats* stats_out) {
  auto t0 = std::chrono::steady_clock::now();
  VolumeInfo info = source.info();
  if (!CodecAvailable(opt.codec))
    return Status::Error(std::string("codec '") + CodecName(opt.codec) +
                         "' is not available in this build");
  if (!BrickGeometryInBounds(opt.brick_size, opt.apron))
    return Status::Error(BrickGeometryBoundsText());
  GVX_RETURN_IF_ERROR(CheckGeometry(info));
  PrefilterStats stats;
  stats.planned_memory_bytes = PrefilterMemoryBytes(info, opt);
  const uint64_t budget = uint64_t(opt.memory_gb * (1ull << 30));
  if (stats.planned_memory_bytes > budget + budget / 4 + (64ull << 20)) {
    // Where the brick index (32 bytes a brick) is most of the plan, small bricks are the cause
    // and a larger --brick the cure; elsewhere the threads' bricks and slabs are.
    PyramidGeometry pyr;
    uint64_t index_bytes = 0;
    if (ComputePyramid(info.dims, opt.brick_size, opt.apron, &pyr)) {
      pyr.variants = opt.extremes ? kVariantsWithExtremes : kVariantsMeanOnly;
      index_bytes = pyr.entry_count() * sizeof(BrickEntry);
    }
    char hint[200];
    if (index_bytes * 2 > stats.planned_memory_bytes)
      std::snprintf(hint, sizeof hint,
                    "a larger --memory-gb, or a larger --brick: the brick index of --brick %u, "
                    "32 bytes a brick, is %.2f GiB of it",
                    opt.brick_size, double(index_bytes) / (1ull << 30));
    else
      std::snprintf(hint, sizeof hint,
                    "a larger --memory-gb, or fewer --threads or a smaller --brick, which each "
                    "thread holds two of");
    char buf[400];
    std::snprintf(buf, sizeof buf,
                  "pre-filtering this input needs about %.2f GiB, more than --memory-gb %g (%s)",
                  double(stats.planned_memory_bytes) / (1ull << 30), opt.memory_gb, hint);
    return Status::Error(buf);
  }
  std::unique_ptr<StoreWriter> writer;
  GVX_RETURN_IF_ERROR(StoreWriter::Create(
      out_path, info, opt.brick_size, opt.apron, opt.alignment, &writer,
      opt.extremes ? kVariantsWithExtremes : kVariantsMeanOnly));
  const PyramidGeometry pyr = writer->pyramid();
  Progress progress(opt.progress, "gvx-prefilter", "pre-filter");
  Status s;
  RunCounts n;
  switch (info.dtype) {
    case DType::kUInt8: s = Run<uint8_t>(source, pyr, opt, writer.get(), &progress, &n); break;
    case DType::kInt16: s = Run<int16_t>(source, pyr, opt, writer.get(), &progress, &n); break;
    case DType::kUInt16: s = Run<uint16_t>(source, pyr, opt, writer.get(), &progress, &n); break;
    case DType::kFloat32: s = Run<float>(source, pyr, opt, writer.get(), &progress, &n); break;
  }
  if (!s.ok()) return s;  // writer's destructor removes the temporary file, progress's ends the bar
  // The index, the fsync and the rename take seconds on a large store, after the last slice.
  progress.Stage("writing the index and syncing");
  writer->ShareLevel0();
  CloseRanges(pyr, writer.get());
  const BrickEntry& root = writer->entry(pyr.total_bricks - 1);  // the mean root
  info.value_min = root.min;
  info.value_max = root.max;
  stats.input_bytes = info.VoxelCount() * DTypeSize(info.dtype);
  stats.total_bricks = pyr.total_bricks;
  stats.constant_bricks = n.constant[0];
  stats.stored_bytes = writer->payload_bytes();
  stats.variants = pyr.variants;
  if (pyr.variants > kVariantsMeanOnly) {
    stats.extreme_bricks = (pyr.variants - 1) * (pyr.total_bricks - pyr.levels[0].count());
    for (uint32_t v = 1; v < pyr.variants; ++v) {
      stats.extreme_constant_bricks += n.constant[v];
      stats.extreme_stored_bytes += n.stored[v];
    }
  }
  std::string meta = BuildMetadataJson(info, pyr, opt, stats, source.ExtraMetadata());
  GVX_RETURN_IF_ERROR(writer->Commit(info, meta));
  progress.Done();
  stats.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  stats.file_bytes = 0;
  if (FILE* f = std::fopen(out_path.c_str(), "rb")) {
    std::fseek(f, 0, SEEK_END);
    stats.file_bytes = uint64_t(std::ftell(f));
    std::fclose(f);
  }
  if (stats_out) *stats_out = stats;
  return Status::Ok();
}

}  // namespace gvx
