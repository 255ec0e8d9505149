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
#include <string>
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
  virtual const PyramidGeometry& pyramid() const = 0;
  // Range, flags and constant value of a brick: what the node pool needs to build the tree.
  virtual const BrickEntry& entry(uint64_t index) const = 0;
  size_t brick_bytes() const { return size_t(pyramid().stored_voxels()) * DTypeSize(info().dtype); }

  // Host producers: decodes bricks keys[i] into out + i * brick_bytes(); ok[i] tells which
  // arrived. Returns an error only when nothing could be fetched (e.g. the server is down).
  virtual Status Fetch(const std::vector<BrickKey>& keys, uint8_t* out, std::vector<bool>* ok) = 0;

  // Device producers write bricks for keys[i] into pool slot slots[i] on `stream`.
  virtual bool IsDeviceProducer() const { return false; }
  virtual Status ProduceOnDevice(const BrickKey* keys, const uint32_t* slots, uint32_t n,
                                 const BrickPoolView& pool, void* stream) {
    return Status::Error("not a device producer");
  }
};

// Bricks from a local .gvx store, decoded in parallel on the CPU thread pool.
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

}  // namespace gvx
