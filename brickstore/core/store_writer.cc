// StoreWriter implementation: pwrite-based appends, one fsync at commit, rename for atomicity.
#include "brickstore/core/store_writer.h"

#include <fcntl.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstdio>
#include <cstring>

#include "brickstore/core/atomic_file.h"
#include "brickstore/core/crc32c.h"

namespace gvx {
namespace {

constexpr uint64_t kWritebackChunk = 64ull << 20;

// `path` is the output's own name: a failure removes the temporary, so a message naming it
// (".NAME.gvx.tmp-PID-RANDOM") would point at a file that is not there.
Status WriteAll(int fd, const void* data, size_t n, uint64_t offset, const std::string& path) {
  const uint8_t* p = static_cast<const uint8_t*>(data);
  while (n > 0) {
    ssize_t w = pwrite(fd, p, n, off_t(offset));
    if (w < 0) {
      if (errno == EINTR) continue;
      return Status::Error(path + ": write failed: " + std::strerror(errno));
    }
    p += w;
    n -= size_t(w);
    offset += uint64_t(w);
  }
  return Status::Ok();
}

}  // namespace

Status StoreWriter::Create(const std::string& path, const VolumeInfo& info, uint32_t brick_size,
                           uint32_t apron, uint32_t alignment, std::unique_ptr<StoreWriter>* out,
                           uint32_t variants) {
  if (alignment < 8 || (alignment & (alignment - 1)) != 0)
    return Status::Error("alignment must be a power of two >= 8");
  if (variants != kVariantsMeanOnly && variants != kVariantsWithExtremes)
    return Status::Error("a store has 1 (mean) or 3 (mean, max, min) variants");
  if (!BrickGeometryInBounds(brick_size, apron)) return Status::Error(BrickGeometryBoundsText());
  GVX_RETURN_IF_ERROR(CheckReplaceable(path));
  std::unique_ptr<StoreWriter> w(new StoreWriter());
  if (!ComputePyramid(info.dims, brick_size, apron, &w->pyramid_))
    return Status::Error(path + ": cannot build a pyramid for these dims and brick size");
  w->pyramid_.variants = variants;
  w->path_ = path;
  w->alignment_ = alignment;
  w->entries_.assign(w->pyramid_.entry_count(), BrickEntry{});
  w->fd_ = CreateTemporaryFile(path, 0644, &w->tmp_path_, &w->cleanup_slot_);
  if (w->fd_ < 0) return Status::Error(path + ": cannot create output: " + std::strerror(errno));
  w->end_ = kHeaderBytes;
  *out = std::move(w);
  return Status::Ok();
}

StoreWriter::~StoreWriter() {
  if (!committed_) Abort();
}

void StoreWriter::Abort() {
  if (fd_ >= 0) {
    close(fd_);
    fd_ = -1;
  }
  if (!committed_ && !tmp_path_.empty()) unlink(tmp_path_.c_str());
  UnregisterTemporaryFile(cleanup_slot_);
  cleanup_slot_ = -1;
}

Status StoreWriter::PutPayload(uint64_t index, const uint8_t* data, size_t n) {
  uint32_t crc = Crc32c(data, n);
  uint64_t offset;
  {
    std::lock_guard<std::mutex> lock(mu_);
    offset = (end_ + alignment_ - 1) & ~uint64_t(alignment_ - 1);
    end_ = offset + n;
    payload_bytes_ += n;
  }
  GVX_RETURN_IF_ERROR(WriteAll(fd_, data, n, offset, path_));
  // Start write-back of what is behind us in large chunks, so the final fsync has little left
  // to do (and dirty pages do not pile up). Asynchronous: SYNC_FILE_RANGE_WRITE only queues.
  uint64_t from = 0, to = 0;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (offset > flushed_ + kWritebackChunk) {
      from = flushed_;
      to = offset;
      flushed_ = offset;
    }
  }
  if (to > from) sync_file_range(fd_, off_t(from), off_t(to - from), SYNC_FILE_RANGE_WRITE);
  BrickEntry& e = entries_[index];
  e.offset = offset;
  e.stored_bytes = uint32_t(n);
  e.crc32c = crc;
  return Status::Ok();
}

void StoreWriter::ShareLevel0() {
  const uint64_t n0 = pyramid_.levels[0].count();
  for (uint32_t v = 1; v < pyramid_.variants; ++v)
    std::copy(entries_.begin(), entries_.begin() + int64_t(n0),
              entries_.begin() + int64_t(v * pyramid_.total_bricks));
}

Status StoreWriter::Commit(const VolumeInfo& info, const std::string& meta_json) {
  if (fd_ < 0) return Status::Error(path_ + ": writer is closed");
  StoreHeader h;
  std::memset(&h, 0, sizeof h);
  std::memcpy(h.magic, kStoreMagic, 8);
  // A mean-only store stays version 1 (its `variants` field reserved zero), so that every
  // version-1 reader still opens it.
  const bool extremes = pyramid_.variants > kVariantsMeanOnly;
  h.version = extremes ? kStoreVersion : kStoreVersionMeanOnly;
  h.variants = extremes ? pyramid_.variants : 0;
  h.header_bytes = kHeaderBytes;
  h.dtype = uint32_t(info.dtype);
  h.brick_size = pyramid_.brick_size;
  h.apron = pyramid_.apron;
  h.num_levels = pyramid_.num_levels;
  for (int a = 0; a < 3; ++a) h.dims[a] = info.dims[a];
  h.alignment = alignment_;
  std::memcpy(h.patient_matrix, info.patient_matrix, sizeof h.patient_matrix);
  h.value_min = info.value_min;
  h.value_max = info.value_max;
  h.window_center = info.window_center;
  h.window_width = info.has_window ? info.window_width : 0.0;
  h.rescale_slope = info.rescale_slope;
  h.rescale_intercept = info.rescale_intercept;
  h.index_offset = (end_ + 7) & ~uint64_t(7);
  h.index_count = entries_.size();
  const size_t index_bytes = entries_.size() * sizeof(BrickEntry);
  h.meta_offset = h.index_offset + index_bytes;
  h.meta_bytes = meta_json.size();
  h.index_crc32c = Crc32c(entries_.data(), index_bytes);
  h.meta_crc32c = Crc32c(meta_json.data(), meta_json.size());
  h.header_crc32c = Crc32c(&h, offsetof(StoreHeader, header_crc32c));

  Status s = WriteAll(fd_, entries_.data(), index_bytes, h.index_offset, path_);
  if (s.ok()) s = WriteAll(fd_, meta_json.data(), meta_json.size(), h.meta_offset, path_);
  if (s.ok()) s = WriteAll(fd_, &h, sizeof h, 0, path_);
  if (s.ok() && fsync(fd_) != 0)
    s = Status::Error(path_ + ": fsync failed: " + std::strerror(errno));
  if (!s.ok()) {
    Abort();
    return s;
  }
  close(fd_);
  fd_ = -1;
  if (rename(tmp_path_.c_str(), path_.c_str()) != 0) {
    s = Status::Error(path_ + ": rename failed: " + std::strerror(errno));
    Abort();
    return s;
  }
  committed_ = true;
  UnregisterTemporaryFile(cleanup_slot_);
  cleanup_slot_ = -1;
  SyncParentDirectory(path_);  // makes the rename durable too
  return Status::Ok();
}

}  // namespace gvx
