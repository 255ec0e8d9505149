// StoreWriter: writes one `.gvx` store atomically. Payloads go to a temporary file beside the
// target (`.NAME.gvx.tmp-PID`); Commit() writes the index, metadata and header, fsyncs and
// renames into place. Destroying an uncommitted writer removes the temporary file, and so does
// the SIGINT/SIGTERM handler that InstallCleanupHandlers() sets up, so a failed or interrupted
// run leaves no store and no debris behind.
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
  // REQUIRES: info.dims non-zero, alignment a power of two >= 8.
  static Status Create(const std::string& path, const VolumeInfo& info, uint32_t brick_size,
                       uint32_t apron, uint32_t alignment, std::unique_ptr<StoreWriter>* out);
  ~StoreWriter();

  const PyramidGeometry& pyramid() const { return pyramid_; }
  BrickEntry& entry(uint64_t index) { return entries_[index]; }
  uint64_t payload_bytes() const { return payload_bytes_; }

  // Appends a stored payload for brick `index` and records its offset, size and CRC in the
  // entry; the caller fills codec, flags, min, max and value.
  Status PutPayload(uint64_t index, const uint8_t* data, size_t n);

  // `meta_json` is the complete metadata object. Writes index + metadata + header, fsyncs,
  // renames. After a failure the temporary file is gone and nothing exists at `path`.
  Status Commit(const VolumeInfo& info, const std::string& meta_json);

  // Removes the temporary file if any (also on signals, see InstallCleanupHandlers).
  void Abort();

  // Installs SIGINT/SIGTERM handlers that unlink in-progress temporary files, then exit(130).
  static void InstallCleanupHandlers();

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
