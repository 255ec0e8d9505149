// SlabSource: an input volume streamed to the pre-filter in z-slabs, so that no reader ever
// has to hold a whole scan. Readers (raw, NIfTI, DICOM, VDB, the phantom generator) implement
// it. Calls come from one thread, in increasing z, but a source must tolerate re-reads.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "brickstore/core/status.h"
#include "brickstore/core/volume_info.h"

namespace gvx {

class SlabSource {
 public:
  virtual ~SlabSource() = default;
  // dims, dtype, patient matrix, window and descriptors of the input.
  virtual const VolumeInfo& info() const = 0;
  // Reads slices [z0, z0 + count) into dst: dims[0] * dims[1] * count voxels of info().dtype,
  // x fastest, host byte order. Errors name the file and the problem.
  virtual Status ReadSlices(uint32_t z0, uint32_t count, void* dst) = 0;
  // Extra metadata key/value strings for the store's JSON (never patient identifiers unless
  // the user asked for them with --keep-phi).
  virtual std::vector<std::pair<std::string, std::string>> ExtraMetadata() const { return {}; }
  // True if ReadSlices may be called from a thread other than the one that opened the source
  // (the pre-filter then reads ahead on a thread of its own). Library-backed readers (VTK)
  // keep the default.
  virtual bool ReadAheadSafe() const { return false; }
};

// A raw file of dims[0]*dims[1]*dims[2] voxels, x fastest, starting at `header_bytes`.
class RawSlabSource : public SlabSource {
 public:
  // Fails (naming the file) if it cannot be opened or its size disagrees with dims and dtype.
  static Status Open(const std::string& path, const VolumeInfo& info, bool big_endian,
                     uint64_t header_bytes, std::unique_ptr<RawSlabSource>* out);
  ~RawSlabSource() override;
  const VolumeInfo& info() const override { return info_; }
  Status ReadSlices(uint32_t z0, uint32_t count, void* dst) override;
  bool ReadAheadSafe() const override { return true; }

 private:
  RawSlabSource() = default;
  std::string path_;
  int fd_ = -1;
  VolumeInfo info_;
  bool swap_ = false;
  uint64_t header_bytes_ = 0;
};

}  // namespace gvx
