// StoreWriter: writes one `.gvx` store atomically. Payloads go to a temporary file beside the
// target (`.NAME.gvx.tmp-PID-RANDOM`, created exclusively: atomic_file.h); Commit() writes the
// index, metadata and header, fsyncs and renames into place. Destroying an uncommitted writer
// removes the temporary file, and so does the signal handler that
// InstallTemporaryCleanupHandlers() (atomic_file.h) sets up (interrupts and crashes alike), so
// a failed, interrupted or crashed run leaves no store and no debris behind.
//
// With `variants` = 3 the store is written as version 2 with a mean, max and min pyramid
// (brick_format.h); the caller fills every variant's entries (EntryIndex) and points the max
// and min entries of level 0 at the mean payloads (ShareLevel0). With 1 it is a version-1
// store, byte for byte what a version-1 writer produced.
//
// Thread-safety: PutPayload may be called from many threads (appends are serialized inside);
// entry() and Commit() must not race with PutPayload.
#pragma once

#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "brickstore/core/brick_format.h"
#include "brickstore/core/status.h"
#include "brickstore/core/volume_info.h"

namespace gvx {

class StoreWriter {
 public:
  // REQUIRES: info.dims non-zero, alignment a power of two >= 8, variants 1 or 3.
  static Status Create(const std::string& path, const VolumeInfo& info, uint32_t brick_size,
                       uint32_t apron, uint32_t alignment, std::unique_ptr<StoreWriter>* out,
                       uint32_t variants = kVariantsMeanOnly);
  ~StoreWriter();

  const PyramidGeometry& pyramid() const { return pyramid_; }
  // Entry `index` of the whole index (PyramidGeometry::EntryIndex; mean entries first).
  BrickEntry& entry(uint64_t index) { return entries_[index]; }
  // Copies the mean entries of level 0 into the other variants (call after level 0 is written):
  // level-0 bricks are one set of payloads for every variant.
  void ShareLevel0();
  uint64_t payload_bytes() const { return payload_bytes_; }

  // Appends a stored payload for brick `index` and records its offset, size and CRC in the
  // entry; the caller fills codec, flags, min, max and value.
  Status PutPayload(uint64_t index, const uint8_t* data, size_t n);

  // `meta_json` is the complete metadata object. Writes index + metadata + header, fsyncs,
  // renames. After a failure the temporary file is gone and nothing exists at `path`.
  Status Commit(const VolumeInfo& info, const std::string& meta_json);

  // Removes the temporary file if any (also on signals: InstallTemporaryCleanupHandlers in
  // atomic_file.h).
  void Abort();

 private:
  StoreWriter() = default;
  std::string path_, tmp_path_;
  int fd_ = -1;
  uint32_t alignment_ = 4096;
  PyramidGeometry pyramid_;
  std::vector<BrickEntry> entries_;
  uint64_t end_ = 0;
  uint64_t payload_bytes_ = 0;
  uint64_t flushed_ = 0;  // payload bytes handed to write-back so far
  std::mutex mu_;
  int cleanup_slot_ = -1;
  bool committed_ = false;
};

}  // namespace gvx
