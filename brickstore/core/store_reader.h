// StoreReader: random access to the bricks of one `.gvx` store by (variant, level, x, y, z).
// Open() validates the header, the index and the metadata (magic, version, CRCs, offsets inside
// the file) so that a damaged store is refused up front; ReadBrick() verifies each payload's CRC.
// Only a regular file (or a symlink to one) opens; anything else is refused without blocking.
// Version-1 stores have the mean variant only (pyramid().variants == 1); a key of another
// variant is then invalid, and callers that want extremes fall back to the mean themselves.
//
// Thread-safety: after Open(), every const method may be called from any number of threads
// (reads use pread on one descriptor; no shared mutable state).
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "brickstore/core/brick_format.h"
#include "brickstore/core/status.h"
#include "brickstore/core/volume_info.h"

namespace gvx {

class StoreReader {
 public:
  static Status Open(const std::string& path, std::unique_ptr<StoreReader>* out);
  ~StoreReader();

  const std::string& path() const { return path_; }
  const StoreHeader& header() const { return header_; }
  const PyramidGeometry& pyramid() const { return pyramid_; }
  // Geometry, dtype, range and window from the header (descriptors live in metadata_json()).
  const VolumeInfo& info() const { return info_; }
  const std::string& metadata_json() const { return meta_; }
  uint64_t file_bytes() const { return file_bytes_; }
  // The identity of the file opened (fstat of the descriptor, so of a symlink's target): lets a
  // caller that stat-ed a name check that it opened that file and not one renamed over it since.
  uint64_t file_device() const { return file_device_; }
  uint64_t file_inode() const { return file_inode_; }

  // 1 (mean) or 3 (mean, max, min).
  uint32_t variants() const { return pyramid_.variants; }
  // Entry `index` of the whole, variant-major index (PyramidGeometry::EntryIndex).
  const BrickEntry& entry(uint64_t index) const { return entries_[index]; }
  // REQUIRES: pyramid().IsValid(k).
  const BrickEntry& entry(const BrickKey& k) const { return entries_[pyramid_.EntryIndex(k)]; }
  const std::vector<BrickEntry>& entries() const { return entries_; }
  // CRC-32C of the mean variant's entries alone (the first total_bricks; for a version-1 store
  // the whole index): what a client that knows no variants checks.
  uint32_t mean_index_crc32c() const { return mean_index_crc32c_; }

  // Bytes of one decoded brick: (N+2A)^3 voxels of dtype.
  size_t brick_bytes() const { return size_t(pyramid_.stored_voxels()) * bytes_per_voxel_; }

  // The payload as stored (possibly compressed), CRC verified. Empty for constant bricks.
  Status ReadStored(const BrickKey& k, std::vector<uint8_t>* bytes) const;
  // The decoded brick into dst (brick_bytes()); constant bricks are filled with their value.
  Status ReadBrick(const BrickKey& k, void* dst) const;
  // Decodes a stored payload (as returned by ReadStored, e.g. received over the network).
  Status DecodeStored(const BrickEntry& e, const uint8_t* stored, size_t n, void* dst) const;

 private:
  StoreReader() = default;
  std::string path_;
  int fd_ = -1;
  uint64_t file_bytes_ = 0;
  uint64_t file_device_ = 0;
  uint64_t file_inode_ = 0;
  StoreHeader header_{};
  PyramidGeometry pyramid_;
  VolumeInfo info_;
  std::string meta_;
  std::vector<BrickEntry> entries_;
  uint32_t mean_index_crc32c_ = 0;
  size_t bytes_per_voxel_ = 0;
};

// True when `s` is well-formed UTF-8 (no overlong forms, surrogates or code points past
// U+10FFFF). The brick store checks a store's metadata with it before serving the store: the
// metadata travels as a protobuf string, and anything else reaches a client as an undecodable
// GetVolume response.
bool IsValidUtf8(const std::string& s);

// What the renderers read of a store beyond its CRCs, checked by every reader of an index (the
// store reader, the render node's remote source): they build the transfer function's table and
// the window from the header's values, and skip space and stop refining by an entry's range and
// flags alone, so a NaN or a reversed range draws a wrong image without a word. The writer's
// are finite (it refuses NaN and infinite voxels). Each returns "" when all is well, else what
// is wrong, to follow the entry's or the header's name in a message.
//   ValueRangeProblem: value range, window and rescale finite, the range not reversed.
//   EntryProblem: a finite range with min <= max; subtree-constant only with constant and
//   min == max; a constant brick's value one of the dtype (it becomes every voxel of the brick,
//   through a conversion undefined for a NaN or a value outside an integer dtype) and in range.
std::string ValueRangeProblem(double value_min, double value_max, double window_center,
                              double window_width, double rescale_slope, double rescale_intercept);
std::string EntryProblem(const BrickEntry& e, DType dtype);

// Fills `n` voxels of dtype at dst with `value` (converted to the dtype).
void FillConstant(DType dtype, float value, void* dst, size_t n);

}  // namespace gvx
