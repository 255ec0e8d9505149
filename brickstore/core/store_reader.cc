// StoreReader implementation.
#include "brickstore/core/store_reader.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstring>

#include "brickstore/core/codec.h"
#include "brickstore/core/crc32c.h"

namespace gvx {
namespace {

Status ReadAll(int fd, void* dst, size_t n, uint64_t offset, const std::string& path) {
  uint8_t* p = static_cast<uint8_t*>(dst);
  while (n > 0) {
    ssize_t r = pread(fd, p, n, off_t(offset));
    if (r < 0) {
      if (errno == EINTR) continue;
      return Status::Error(path + ": read failed: " + std::strerror(errno));
    }
    if (r == 0) return Status::Error(path + ": unexpected end of file (truncated store?)");
    p += r;
    n -= size_t(r);
    offset += uint64_t(r);
  }
  return Status::Ok();
}

std::string KeyString(const BrickKey& k) {
  return std::string(k.variant == BrickVariant::kMean ? "" : VariantName(k.variant)) +
         (k.variant == BrickVariant::kMean ? "" : " ") + "brick (level " + std::to_string(k.level) +
         ", " + std::to_string(k.x) + ", " + std::to_string(k.y) + ", " + std::to_string(k.z) + ")";
}

std::string FloatString(float v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.9g", double(v));
  return buf;
}

}  // namespace

std::string ValueRangeProblem(double value_min, double value_max, double window_center,
                              double window_width, double rescale_slope, double rescale_intercept) {
  for (double x : {value_min, value_max, window_center, window_width, rescale_slope,
                   rescale_intercept})
    if (!std::isfinite(x)) return "non-finite value range, window or rescale";
  if (!(value_min <= value_max))
    return "value range [" + std::to_string(value_min) + ", " + std::to_string(value_max) +
           "] reversed";
  return "";
}

std::string EntryProblem(const BrickEntry& e, DType dtype) {
  if (!std::isfinite(e.min) || !std::isfinite(e.max) || !(e.min <= e.max))
    return "has range [" + FloatString(e.min) + ", " + FloatString(e.max) +
           "], not finite with min <= max";
  if ((e.flags & kSubtreeConstant) && (!(e.flags & kConstant) || e.min != e.max))
    return "is marked subtree-constant but is not constant with min == max";
  if (e.flags & kConstant) {
    if (!IsVoxelValue(dtype, e.value))
      return "is constant with value " + FloatString(e.value) + ", which is not a " +
             DTypeName(dtype) + " value";
    if (!(e.min <= e.value && e.value <= e.max))
      return "is constant with value " + FloatString(e.value) + " outside its range";
  }
  return "";
}

bool IsValidUtf8(const std::string& s) {
  const auto* p = reinterpret_cast<const unsigned char*>(s.data());
  const size_t n = s.size();
  for (size_t i = 0; i < n;) {
    const unsigned c = p[i];
    if (c < 0x80) {
      ++i;
      continue;
    }
    size_t len;
    unsigned lo = 0x80, hi = 0xBF;  // the allowed range of the second byte
    if (c >= 0xC2 && c <= 0xDF) len = 2;
    else if (c >= 0xE0 && c <= 0xEF) {
      len = 3;
      if (c == 0xE0) lo = 0xA0;
      if (c == 0xED) hi = 0x9F;
    } else if (c >= 0xF0 && c <= 0xF4) {
      len = 4;
      if (c == 0xF0) lo = 0x90;
      if (c == 0xF4) hi = 0x8F;
    } else {
      return false;
    }
    if (n - i < len || p[i + 1] < lo || p[i + 1] > hi) return false;
    for (size_t k = 2; k < len; ++k)
      if ((p[i + k] & 0xC0) != 0x80) return false;
    i += len;
  }
  return true;
}

StoreReader::~StoreReader() {
  if (fd_ >= 0) close(fd_);
}

Status StoreReader::Open(const std::string& path, std::unique_ptr<StoreReader>* out) {
  std::unique_ptr<StoreReader> r(new StoreReader());
  r->path_ = path;
  // O_NONBLOCK: opening a FIFO for reading blocks until a writer comes, and a brick store
  // stats a name before opening it, so a FIFO renamed onto a store's name in between hung the
  // opening thread for ever (with the catalog's scan lock, every later scan too). On a regular
  // file the flag changes nothing; anything else is refused right after the open.
  r->fd_ = open(path.c_str(), O_RDONLY | O_CLOEXEC | O_NONBLOCK);
  if (r->fd_ < 0) return Status::Error(path + ": cannot open: " + std::strerror(errno));
  struct stat st;
  if (fstat(r->fd_, &st) != 0) return Status::Error(path + ": cannot stat");
  if (!S_ISREG(st.st_mode)) return Status::Error(path + ": not a regular file");
  r->file_bytes_ = uint64_t(st.st_size);
  r->file_device_ = uint64_t(st.st_dev);
  r->file_inode_ = uint64_t(st.st_ino);
  if (r->file_bytes_ < kHeaderBytes)
    return Status::Error(path + ": not a GVX store (file is shorter than the header)");
  StoreHeader& h = r->header_;
  GVX_RETURN_IF_ERROR(ReadAll(r->fd_, &h, sizeof h, 0, path));
  if (std::memcmp(h.magic, kStoreMagic, 8) != 0)
    return Status::Error(path + ": not a GVX store (bad magic)");
  if (h.version != kStoreVersionMeanOnly && h.version != kStoreVersion)
    return Status::Error(path + ": unsupported store version " + std::to_string(h.version));
  if (Crc32c(&h, offsetof(StoreHeader, header_crc32c)) != h.header_crc32c)
    return Status::Error(path + ": header checksum mismatch (corrupt store)");
  if (!IsValidDType(h.dtype)) return Status::Error(path + ": invalid dtype in header");
  // What the writer can produce, before anything is sized from the header: a crafted header
  // must not make the reader (or a brick store serving it) allocate without bound.
  if (h.header_bytes != kHeaderBytes || !BrickGeometryInBounds(h.brick_size, h.apron) ||
      h.alignment < 8 || h.alignment > (1u << 30) || (h.alignment & (h.alignment - 1)) != 0)
    return Status::Error(path + ": invalid brick geometry or layout in header (corrupt store)");
  // A NaN or a reversed value range made gvx-snap draw a black image, exit 0.
  if (const std::string p = ValueRangeProblem(h.value_min, h.value_max, h.window_center,
                                              h.window_width, h.rescale_slope, h.rescale_intercept);
      !p.empty())
    return Status::Error(path + ": " + p + " in header (corrupt store)");
  // Version 1 has the mean pyramid only (its `variants` bytes are reserved zero).
  const uint32_t variants = h.version == kStoreVersionMeanOnly ? kVariantsMeanOnly : h.variants;
  if (variants != kVariantsMeanOnly && variants != kVariantsWithExtremes)
    return Status::Error(path + ": invalid variant count " + std::to_string(h.variants) +
                         " in header");
  if (!ComputePyramid(h.dims, h.brick_size, h.apron, &r->pyramid_) ||
      r->pyramid_.num_levels != h.num_levels ||
      r->pyramid_.total_bricks * variants != h.index_count)
    return Status::Error(path + ": inconsistent pyramid geometry in header");
  r->pyramid_.variants = variants;
  // Extents checked without overflow: each must lie inside the file.
  auto inside = [&](uint64_t offset, uint64_t bytes) {
    return offset <= r->file_bytes_ && bytes <= r->file_bytes_ - offset;
  };
  if (h.index_count > r->file_bytes_ / sizeof(BrickEntry))
    return Status::Error(path + ": truncated store (index or metadata past end of file)");
  const uint64_t index_bytes = h.index_count * sizeof(BrickEntry);
  if (!inside(h.index_offset, index_bytes) || !inside(h.meta_offset, h.meta_bytes))
    return Status::Error(path + ": truncated store (index or metadata past end of file)");
  // A sparse file can be as long as a crafted meta_bytes claims: cap it before allocating.
  if (h.meta_bytes > kMaxMetadataBytes)
    return Status::Error(path + ": metadata of " + std::to_string(h.meta_bytes) +
                         " bytes is over the " + std::to_string(kMaxMetadataBytes >> 20) +
                         " MiB limit (corrupt store)");
  r->entries_.resize(h.index_count);
  GVX_RETURN_IF_ERROR(ReadAll(r->fd_, r->entries_.data(), index_bytes, h.index_offset, path));
  if (Crc32c(r->entries_.data(), index_bytes) != h.index_crc32c)
    return Status::Error(path + ": brick index checksum mismatch (corrupt store)");
  r->mean_index_crc32c_ =
      variants == kVariantsMeanOnly
          ? h.index_crc32c
          : Crc32c(r->entries_.data(), r->pyramid_.total_bricks * sizeof(BrickEntry));
  // Level 0 is one set of bricks: the other variants' level-0 entries repeat the mean's.
  const uint64_t n0 = r->pyramid_.levels[0].count();
  for (uint32_t v = 1; v < variants; ++v)
    if (std::memcmp(&r->entries_[v * r->pyramid_.total_bricks], &r->entries_[0],
                    n0 * sizeof(BrickEntry)) != 0)
      return Status::Error(path + ": the " + VariantName(BrickVariant(v)) +
                           " variant's level-0 entries differ from the mean's (corrupt store)");
  r->meta_.resize(h.meta_bytes);
  GVX_RETURN_IF_ERROR(ReadAll(r->fd_, &r->meta_[0], h.meta_bytes, h.meta_offset, path));
  if (Crc32c(r->meta_.data(), r->meta_.size()) != h.meta_crc32c)
    return Status::Error(path + ": metadata checksum mismatch (corrupt store)");
  const uint64_t brick_bytes = r->pyramid_.stored_voxels() * DTypeSize(DType(h.dtype));
  for (uint64_t i = 0; i < h.index_count; ++i) {
    const BrickEntry& e = r->entries_[i];
    if (e.codec > uint8_t(Codec::kZstd))
      return Status::Error(path + ": " + KeyString(r->pyramid_.KeyOf(i)) + " has unknown codec");
    if (e.flags & ~uint8_t(kConstant | kSubtreeConstant))
      return Status::Error(path + ": " + KeyString(r->pyramid_.KeyOf(i)) +
                           " has unknown flag bits (flags " + std::to_string(unsigned(e.flags)) +
                           ", corrupt store)");
    // The range, the flags and a constant value, as the renderers read them.
    if (const std::string p = EntryProblem(e, DType(h.dtype)); !p.empty())
      return Status::Error(path + ": " + KeyString(r->pyramid_.KeyOf(i)) + " " + p +
                           " (corrupt store)");
    if (e.flags & kConstant) {
      // What the writer writes for a constant brick: no payload.
      if (e.offset != 0 || e.stored_bytes != 0 || e.crc32c != 0 || e.codec != 0)
        return Status::Error(path + ": " + KeyString(r->pyramid_.KeyOf(i)) +
                             " is constant but has a payload offset, size, CRC or codec "
                             "(corrupt store)");
      continue;
    }
    if (e.offset > h.index_offset || e.stored_bytes > h.index_offset - e.offset)
      return Status::Error(path + ": " + KeyString(r->pyramid_.KeyOf(i)) +
                           " points past the payload area");
    // Uncompressed is exactly one brick; the writer stores a brick compressed only when that
    // is smaller. Anything else cannot decode to a brick, so the store is refused up front
    // rather than served (and sent over the network) brick by failing brick.
    if (e.codec == uint8_t(Codec::kNone) ? e.stored_bytes != brick_bytes
                                         : e.stored_bytes >= brick_bytes)
      return Status::Error(path + ": " + KeyString(r->pyramid_.KeyOf(i)) + " stores " +
                           std::to_string(e.stored_bytes) + " bytes as " +
                           CodecName(Codec(e.codec)) + ", impossible for a brick of " +
                           std::to_string(brick_bytes) + " bytes (corrupt store)");
  }
  VolumeInfo& v = r->info_;
  v.dtype = DType(h.dtype);
  for (int a = 0; a < 3; ++a) v.dims[a] = h.dims[a];
  std::memcpy(v.patient_matrix, h.patient_matrix, sizeof v.patient_matrix);
  v.value_min = h.value_min;
  v.value_max = h.value_max;
  v.has_window = h.window_width > 0;
  v.window_center = h.window_center;
  v.window_width = h.window_width;
  v.rescale_slope = h.rescale_slope != 0 ? h.rescale_slope : 1.0;
  v.rescale_intercept = h.rescale_intercept;
  r->bytes_per_voxel_ = DTypeSize(v.dtype);
  *out = std::move(r);
  return Status::Ok();
}

Status StoreReader::ReadStored(const BrickKey& k, std::vector<uint8_t>* bytes) const {
  if (!pyramid_.IsValid(k)) return Status::Error(path_ + ": invalid " + KeyString(k));
  const BrickEntry& e = entry(k);
  if (e.flags & kConstant) {
    bytes->clear();
    return Status::Ok();
  }
  bytes->resize(e.stored_bytes);
  GVX_RETURN_IF_ERROR(ReadAll(fd_, bytes->data(), e.stored_bytes, e.offset, path_));
  if (Crc32c(bytes->data(), bytes->size()) != e.crc32c)
    return Status::Error(path_ + ": " + KeyString(k) + " checksum mismatch (corrupt payload)");
  return Status::Ok();
}

Status StoreReader::DecodeStored(const BrickEntry& e, const uint8_t* stored, size_t n,
                                 void* dst) const {
  if (e.flags & kConstant) {
    FillConstant(info_.dtype, e.value, dst, size_t(pyramid_.stored_voxels()));
    return Status::Ok();
  }
  return Decompress(Codec(e.codec), stored, n, dst, brick_bytes());
}

Status StoreReader::ReadBrick(const BrickKey& k, void* dst) const {
  std::vector<uint8_t> bytes;
  GVX_RETURN_IF_ERROR(ReadStored(k, &bytes));
  return DecodeStored(entry(k), bytes.data(), bytes.size(), dst)
      .WithContext(path_ + ": " + KeyString(k));
}

void FillConstant(DType dtype, float value, void* dst, size_t n) {
  switch (dtype) {
    case DType::kUInt8: {
      auto* p = static_cast<uint8_t*>(dst);
      std::fill(p, p + n, uint8_t(value));
      break;
    }
    case DType::kInt16: {
      auto* p = static_cast<int16_t*>(dst);
      std::fill(p, p + n, int16_t(value));
      break;
    }
    case DType::kUInt16: {
      auto* p = static_cast<uint16_t*>(dst);
      std::fill(p, p + n, uint16_t(value));
      break;
    }
    case DType::kFloat32: {
      auto* p = static_cast<float*>(dst);
      std::fill(p, p + n, value);
      break;
    }
  }
}

}  // namespace gvx
