// Codec adapters over liblz4 and libzstd; each is compiled in only when CMake found it.
#include "brickstore/core/codec.h"

#include <cstring>
#include <string>

#ifdef GVX_HAVE_LZ4
#include <lz4.h>
#endif
#ifdef GVX_HAVE_ZSTD
#include <zstd.h>
#endif

namespace gvx {

bool CodecAvailable(Codec c) {
  switch (c) {
    case Codec::kNone: return true;
#ifdef GVX_HAVE_LZ4
    case Codec::kLz4: return true;
#endif
#ifdef GVX_HAVE_ZSTD
    case Codec::kZstd: return true;
#endif
    default: return false;
  }
}

bool Compress(Codec c, int level, const void* data, size_t n, std::vector<uint8_t>* out) {
  switch (c) {
    case Codec::kNone:
      out->assign(static_cast<const uint8_t*>(data), static_cast<const uint8_t*>(data) + n);
      return true;
#ifdef GVX_HAVE_LZ4
    case Codec::kLz4: {
      out->resize(size_t(LZ4_compressBound(int(n))));
      int r = LZ4_compress_default(static_cast<const char*>(data),
                                   reinterpret_cast<char*>(out->data()), int(n), int(out->size()));
      if (r <= 0) return false;
      out->resize(size_t(r));
      return true;
    }
#endif
#ifdef GVX_HAVE_ZSTD
    case Codec::kZstd: {
      out->resize(ZSTD_compressBound(n));
      size_t r = ZSTD_compress(out->data(), out->size(), data, n, level > 0 ? level : 1);
      if (ZSTD_isError(r)) return false;
      out->resize(r);
      return true;
    }
#endif
    default:
      (void)level;
      return false;
  }
}

Status Decompress(Codec c, const void* data, size_t n, void* dst, size_t expected) {
  switch (c) {
    case Codec::kNone:
      if (n != expected)
        return Status::Error("stored size " + std::to_string(n) + " != expected " +
                             std::to_string(expected));
      std::memcpy(dst, data, n);
      return Status::Ok();
#ifdef GVX_HAVE_LZ4
    case Codec::kLz4: {
      int r = LZ4_decompress_safe(static_cast<const char*>(data), static_cast<char*>(dst),
                                  int(n), int(expected));
      if (r < 0 || size_t(r) != expected) return Status::Error("lz4 payload is corrupt");
      return Status::Ok();
    }
#endif
#ifdef GVX_HAVE_ZSTD
    case Codec::kZstd: {
      size_t r = ZSTD_decompress(dst, expected, data, n);
      if (ZSTD_isError(r) || r != expected) return Status::Error("zstd payload is corrupt");
      return Status::Ok();
    }
#endif
    default:
      return Status::Error(std::string("codec '") + CodecName(c) +
                           "' is not available in this build");
  }
}

}  // namespace gvx
