// BrickSource: where the render node gets bricks it is missing. The node asks in batches (the
// compact miss list of a frame) and never blocks rendering on the answer. Host producers
// return decoded bricks (the local store reader, the remote brick store); device producers
// (procedural or voxelising, a later issue) write straight into the brick pool on the GPU and
// say so with IsDeviceProducer().
//
// Thread-safety: Fetch may be called from a background thread while the renderer reads
// info()/entry(); implementations keep those immutable after construction.
#pragma once

#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include <unordered_map>
#include <vector>

#include "brickstore/core/brick_format.h"
#include "brickstore/core/status.h"
#include "brickstore/core/store_reader.h"
#include "brickstore/core/volume_info.h"
#include "server/core/render_types.h"

namespace gvx {

class BrickSource {
 public:
  virtual ~BrickSource() = default;
  virtual const VolumeInfo& info() const = 0;
  // Geometry and index layout; `variants` says which pyramids a key may name (1: the mean only,
  // a version-1 store; 3: mean, max, min).
  virtual const PyramidGeometry& pyramid() const = 0;
  // Range, flags and constant value of a brick: what the node pool needs to build the tree.
  // `index` runs over the whole variant-major index (PyramidGeometry::EntryIndex).
  virtual const BrickEntry& entry(uint64_t index) const = 0;
  size_t brick_bytes() const { return size_t(pyramid().stored_voxels()) * DTypeSize(info().dtype); }

  // Host producers: decodes bricks keys[i] (each of its own variant) into out + i *
  // brick_bytes(); ok[i] tells which arrived. Returns an error only when nothing could be
  // fetched (e.g. the server is down).
  virtual Status Fetch(const std::vector<BrickKey>& keys, uint8_t* out, std::vector<bool>* ok) = 0;

  // Device producers write bricks for keys[i] into pool slot slots[i] on `stream`, integer
  // texels as the pool holds them: the stored value divided by pool.texel_scale (TexelShift,
  // sampler.h).
  virtual bool IsDeviceProducer() const { return false; }
  virtual Status ProduceOnDevice(const BrickKey* keys, const uint32_t* slots, uint32_t n,
                                 const BrickPoolView& pool, void* stream) {
    return Status::Error("not a device producer");
  }
};

// Bricks from a local .gvx store, decoded in parallel on the CPU thread pool. Keys of every
// variant the store has (pyramid().variants); a key of another variant fails that brick.
class StoreBrickSource : public BrickSource {
 public:
  static Status Open(const std::string& path, std::unique_ptr<StoreBrickSource>* out);
  explicit StoreBrickSource(std::shared_ptr<const StoreReader> reader) : reader_(std::move(reader)) {}
  const VolumeInfo& info() const override { return reader_->info(); }
  const PyramidGeometry& pyramid() const override { return reader_->pyramid(); }
  const BrickEntry& entry(uint64_t index) const override { return reader_->entry(index); }
  Status Fetch(const std::vector<BrickKey>& keys, uint8_t* out, std::vector<bool>* ok) override;
  const StoreReader& reader() const { return *reader_; }

 private:
  std::shared_ptr<const StoreReader> reader_;
};

// Test double: forwards to another source, failing (or refusing) chosen fetches.
class FaultInjectingSource : public BrickSource {
 public:
  explicit FaultInjectingSource(BrickSource* inner) : inner_(inner) {}
  const VolumeInfo& info() const override { return inner_->info(); }
  const PyramidGeometry& pyramid() const override { return inner_->pyramid(); }
  const BrickEntry& entry(uint64_t index) const override { return inner_->entry(index); }
  Status Fetch(const std::vector<BrickKey>& keys, uint8_t* out, std::vector<bool>* ok) override;
  bool down = false;          // every fetch fails
  uint32_t fail_level_below = 0;  // bricks of levels < this never arrive
  uint64_t fetched = 0;

 private:
  BrickSource* inner_;
};

// The host-memory tier between the GPU brick pool and a slower source (store file with its
// decompression, remote brick store): keeps decoded bricks of `inner` in RAM under a byte
// budget, least-recently used out first. Bricks are cached per variant (the key includes it;
// level-0 bricks, shared by every variant, once). A Fetch copies the cached bricks out and asks
// `inner` only for the others, in one batch; bricks that fail are not cached. Several renderers
// (GPU pools) may share one cache.
//
// Thread-safety: every method may be called from any thread at once. Bricks being copied in or
// out are pinned, so a concurrent Fetch never evicts them; copies run outside the lock.
class HostBrickCache : public BrickSource {
 public:
  // REQUIRES: inner outlives the cache. budget_bytes / brick_bytes() slots (0 caches nothing).
  HostBrickCache(BrickSource* inner, uint64_t budget_bytes);
  const VolumeInfo& info() const override { return inner_->info(); }
  const PyramidGeometry& pyramid() const override { return inner_->pyramid(); }
  const BrickEntry& entry(uint64_t index) const override { return inner_->entry(index); }
  Status Fetch(const std::vector<BrickKey>& keys, uint8_t* out, std::vector<bool>* ok) override;

  // Brings keys into the cache without copying them out (warming); batches of at most
  // `batch` bricks go to the inner source.
  Status Prefetch(const std::vector<BrickKey>& keys, size_t batch = 4096);
  bool Contains(const BrickKey& key) const;

  struct Stats {
    uint64_t hits = 0, misses = 0;   // bricks asked for, found / not found in the cache
    uint64_t inserted = 0, evicted = 0;
    uint64_t not_cached = 0;         // fetched but not kept (failed, or every slot pinned)
    uint64_t resident = 0;           // bricks held now
    uint64_t capacity = 0;           // slots (budget / brick_bytes)
    uint64_t resident_bytes = 0;     // resident x brick_bytes(), never above the budget
  };
  Stats stats() const;
  void ResetCounters();  // hits, misses, inserted, evicted, not_cached

 private:
  static constexpr uint32_t kNil = 0xFFFFFFFFu;
  struct Slot {
    uint64_t index = 0;                 // CacheIndex of the brick while in use
    uint32_t prev = kNil, next = kNil;  // LRU list, head = most recent
    uint32_t pins = 0;
    bool in_map = false;
  };
  static uint64_t CacheIndex(const PyramidGeometry& pyr, const BrickKey& key);
  uint8_t* SlotData(uint32_t s) { return data_.get() + size_t(s) * bb_; }
  void Unlink(uint32_t s);
  void PushFront(uint32_t s);
  uint32_t TakeSlotLocked();  // a free slot or the least-recently used unpinned one; kNil if none
  void UnpinLocked(uint32_t s);

  BrickSource* inner_;
  size_t bb_;
  uint32_t capacity_ = 0;
  std::unique_ptr<uint8_t[]> data_;  // capacity_ x bb_ bytes, touched only when used
  mutable std::mutex mu_;
  std::vector<Slot> slots_;
  std::vector<uint32_t> free_;
  std::unordered_map<uint64_t, uint32_t> map_;  // brick index -> slot
  uint32_t head_ = kNil, tail_ = kNil;
  Stats st_;
};

}  // namespace gvx
