// RawSlabSource: pread-based slab reads with optional byte swapping.
#include "brickstore/core/slab_source.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

namespace gvx {

Status RawSlabSource::Open(const std::string& path, const VolumeInfo& info, bool big_endian,
                           uint64_t header_bytes, std::unique_ptr<RawSlabSource>* out) {
  std::unique_ptr<RawSlabSource> s(new RawSlabSource());
  s->path_ = path;
  s->info_ = info;
  s->header_bytes_ = header_bytes;
  s->swap_ = big_endian && DTypeSize(info.dtype) > 1;
  if (info.dims[0] == 0 || info.dims[1] == 0 || info.dims[2] == 0)
    return Status::Error(path + ": dims must be positive");
  s->fd_ = open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (s->fd_ < 0) return Status::Error(path + ": cannot open: " + std::strerror(errno));
  struct stat st;
  if (fstat(s->fd_, &st) != 0) return Status::Error(path + ": cannot stat");
  uint64_t voxel_bytes = 0, want = 0;
  const bool wraps = __builtin_mul_overflow(uint64_t(info.dims[0]) * info.dims[1], info.dims[2],
                                            &voxel_bytes) ||
                     __builtin_mul_overflow(voxel_bytes, uint64_t(DTypeSize(info.dtype)),
                                            &voxel_bytes) ||
                     __builtin_add_overflow(header_bytes, voxel_bytes, &want);
  if (wraps)
    return Status::Error(path + ": header_bytes " + std::to_string(header_bytes) + " plus dims " +
                         std::to_string(info.dims[0]) + "x" + std::to_string(info.dims[1]) + "x" +
                         std::to_string(info.dims[2]) + " of " + DTypeName(info.dtype) +
                         " is more bytes than any file holds");
  if (uint64_t(st.st_size) != want) {
    return Status::Error(path + ": file size " + std::to_string(st.st_size) +
                         " bytes disagrees with dims " + std::to_string(info.dims[0]) + "x" +
                         std::to_string(info.dims[1]) + "x" + std::to_string(info.dims[2]) +
                         " of " + DTypeName(info.dtype) + " (expected " + std::to_string(want) +
                         " bytes)");
  }
  posix_fadvise(s->fd_, 0, 0, POSIX_FADV_SEQUENTIAL);
  *out = std::move(s);
  return Status::Ok();
}

RawSlabSource::~RawSlabSource() {
  if (fd_ >= 0) close(fd_);
}

Status RawSlabSource::ReadSlices(uint32_t z0, uint32_t count, void* dst) {
  const size_t bpv = DTypeSize(info_.dtype);
  const uint64_t slice = uint64_t(info_.dims[0]) * info_.dims[1] * bpv;
  uint64_t offset = header_bytes_ + slice * z0;
  size_t n = size_t(slice * count);
  uint8_t* p = static_cast<uint8_t*>(dst);
  while (n > 0) {
    ssize_t r = pread(fd_, p, n, off_t(offset));
    if (r < 0) {
      if (errno == EINTR) continue;
      return Status::Error(path_ + ": read failed: " + std::strerror(errno));
    }
    if (r == 0) return Status::Error(path_ + ": unexpected end of file (truncated?)");
    p += r;
    n -= size_t(r);
    offset += uint64_t(r);
  }
  if (swap_) {
    uint8_t* b = static_cast<uint8_t*>(dst);
    const size_t total = size_t(slice * count);
    if (bpv == 2) {
      for (size_t i = 0; i < total; i += 2) std::swap(b[i], b[i + 1]);
    } else {
      for (size_t i = 0; i < total; i += 4) {
        std::swap(b[i], b[i + 3]);
        std::swap(b[i + 1], b[i + 2]);
      }
    }
  }
  // Drop what we read from the page cache hint window; the pre-filter reads each byte once.
  posix_fadvise(fd_, off_t(header_bytes_ + slice * z0), off_t(slice * count), POSIX_FADV_DONTNEED);
  return Status::Ok();
}

}  // namespace gvx
