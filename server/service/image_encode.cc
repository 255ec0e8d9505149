// JPEG (one strip or strips joined with restart markers) and PNG encoders into memory.
#include "server/service/image_encode.h"

#include <png.h>
#include <turbojpeg.h>

#include <algorithm>
#include <cstdlib>
#include <thread>
#include <vector>

#include "brickstore/core/thread_pool.h"

namespace gvx {

namespace {

// Moving frames: 4:2:0 and the fast integer DCT (TurboJPEG's quickest settings; the converged
// frame that follows is lossless anyway).
constexpr int kSubsamp = TJSAMP_420;
constexpr int kFlags = TJFLAG_FASTDCT;
constexpr uint32_t kMcuW = 16, kMcuH = 16;  // one 4:2:0 MCU: 16x16 pixels
constexpr uint64_t kMinStripPixels = 64 * 1024;

// One TurboJPEG compressor per thread, kept for the thread's life (no set-up per strip).
struct TjCompressor {
  tjhandle h = tjInitCompress();
  ~TjCompressor() {
    if (h) tjDestroy(h);
  }
};
tjhandle ThreadCompressor() {
  thread_local TjCompressor c;
  return c.h;
}

// A buffer TurboJPEG allocated.
struct TjBuffer {
  unsigned char* p = nullptr;
  unsigned long n = 0;
  TjBuffer() = default;
  TjBuffer(const TjBuffer&) = delete;
  TjBuffer& operator=(const TjBuffer&) = delete;
  ~TjBuffer() {
    if (p) tjFree(p);
  }
};

Status CompressRows(const uint32_t* rgba, uint32_t w, uint32_t h, int quality, TjBuffer* out) {
  tjhandle tj = ThreadCompressor();
  if (!tj) return Status::Error("tjInitCompress failed");
  const int rc = tjCompress2(tj, reinterpret_cast<const unsigned char*>(rgba), int(w),
                             int(w) * 4, int(h), TJPF_RGBX, &out->p, &out->n, kSubsamp, quality,
                             kFlags);
  if (rc != 0) return Status::Error(std::string("JPEG encoding failed: ") + tjGetErrorStr2(tj));
  return Status::Ok();
}

// Where the pieces of one strip's JPEG lie: the SOF's height field, the SOS marker, and the
// entropy-coded segment [entropy_at, entropy_end) (up to the final EOI).
struct JpegLayout {
  size_t sof_height_at = 0, sos_at = 0, entropy_at = 0, entropy_end = 0;
};

// Walks the marker segments of a baseline JPEG up to its SOS. False for anything that cannot
// be joined by restart markers (progressive, lossless or arithmetic-coded frames, a restart
// interval already present) or that is malformed.
bool ParseLayout(const unsigned char* b, size_t n, JpegLayout* l) {
  if (n < 4 || b[0] != 0xFF || b[1] != 0xD8 || b[n - 2] != 0xFF || b[n - 1] != 0xD9) return false;
  size_t p = 2;
  while (p + 4 <= n) {
    if (b[p] != 0xFF) return false;
    const unsigned char m = b[p + 1];
    if (m == 0xFF) {  // fill byte before a marker
      ++p;
      continue;
    }
    const size_t len = (size_t(b[p + 2]) << 8) | b[p + 3];
    if (len < 2 || p + 2 + len > n) return false;
    if (m == 0xC0 || m == 0xC1) {  // baseline / extended sequential Huffman
      if (len < 8) return false;
      l->sof_height_at = p + 5;  // FF Cx, Lf(2), P(1), Y(2)
    } else if (m >= 0xC2 && m <= 0xCF && m != 0xC4 && m != 0xC8 && m != 0xCC) {
      return false;
    } else if (m == 0xDD) {
      return false;
    } else if (m == 0xDA) {
      if (l->sof_height_at == 0) return false;
      l->sos_at = p;
      l->entropy_at = p + 2 + len;
      l->entropy_end = n - 2;
      return l->entropy_at <= l->entropy_end;
    }
    p += 2 + len;
  }
  return false;
}

int EnvThreads() {
  const char* e = std::getenv("GVX_JPEG_THREADS");
  return e ? std::atoi(e) : 0;
}

ThreadPool& EncoderPool() {
  static ThreadPool pool(JpegEncodeThreads());
  return pool;
}

Status EncodeOne(const uint32_t* rgba, uint32_t w, uint32_t h, int quality, std::string* out) {
  TjBuffer buf;
  GVX_RETURN_IF_ERROR(CompressRows(rgba, w, h, quality, &buf));
  out->assign(reinterpret_cast<const char*>(buf.p), buf.n);
  return Status::Ok();
}

}  // namespace

int JpegEncodeThreads() {
  static const int n = [] {
    int t = EnvThreads();
    if (t <= 0) t = int(std::thread::hardware_concurrency());
    return std::clamp(t, 1, 32);
  }();
  return n;
}

int JpegStripsFor(uint32_t w, uint32_t h, int threads) {
  if (threads <= 0) threads = JpegEncodeThreads();
  if (threads <= 1) return 1;
  const uint64_t by_pixels = uint64_t(w) * h / kMinStripPixels;
  if (by_pixels < 2) return 1;
  const uint64_t mcu_rows = (uint64_t(h) + kMcuH - 1) / kMcuH;
  return int(std::min({by_pixels, uint64_t(4) * threads, mcu_rows}));
}

Status EncodeJpeg(const uint32_t* rgba, uint32_t w, uint32_t h, int quality, std::string* out) {
  return EncodeJpegStrips(rgba, w, h, quality, JpegStripsFor(w, h), nullptr, out);
}

Status EncodeJpegStrips(const uint32_t* rgba, uint32_t w, uint32_t h, int quality, int strips,
                        ThreadPool* pool, std::string* out) {
  if (w == 0 || h == 0 || !rgba) return Status::Error("JPEG encoding failed: empty image");
  const uint32_t mcu_rows = (h + kMcuH - 1) / kMcuH, mcu_cols = (w + kMcuW - 1) / kMcuW;
  // A restart interval counts at most 65535 MCUs.
  const uint32_t max_rows = 65535 / mcu_cols;
  if (strips <= 1 || mcu_rows < 2 || max_rows == 0) return EncodeOne(rgba, w, h, quality, out);
  uint32_t rows = (mcu_rows + uint32_t(strips) - 1) / uint32_t(strips);
  rows = std::min(rows, max_rows);
  const uint32_t n = (mcu_rows + rows - 1) / rows;
  if (n <= 1) return EncodeOne(rgba, w, h, quality, out);
  const uint32_t strip_h = rows * kMcuH;

  std::vector<TjBuffer> bufs(n);
  std::vector<Status> st(n);
  (pool ? *pool : EncoderPool()).ParallelFor(0, n, 1, [&](int64_t k) {
    const uint32_t y0 = uint32_t(k) * strip_h;
    st[k] = CompressRows(rgba + size_t(y0) * w, w, std::min(strip_h, h - y0), quality, &bufs[k]);
  });
  std::vector<JpegLayout> lay(n);
  size_t total = 0;
  for (uint32_t k = 0; k < n; ++k) {
    GVX_RETURN_IF_ERROR(st[k]);
    if (!ParseLayout(bufs[k].p, bufs[k].n, &lay[k]))
      return Status::Error("JPEG encoding failed: unexpected strip layout");
    total += lay[k].entropy_end - lay[k].entropy_at + 2;
  }
  total += lay[0].entropy_at + 6 + 2;

  // Headers (and tables) of strip 0, its height made the whole image's, then the restart
  // interval, then strip 0's SOS and every strip's entropy-coded segment, RSTn between them.
  const unsigned char* b0 = bufs[0].p;
  out->clear();
  out->reserve(total);
  out->append(reinterpret_cast<const char*>(b0), lay[0].sos_at);
  (*out)[lay[0].sof_height_at] = char(h >> 8);
  (*out)[lay[0].sof_height_at + 1] = char(h & 255);
  const uint32_t ri = rows * mcu_cols;
  const char dri[6] = {char(0xFF), char(0xDD), 0, 4, char(ri >> 8), char(ri & 255)};
  out->append(dri, 6);
  out->append(reinterpret_cast<const char*>(b0) + lay[0].sos_at, lay[0].entropy_end - lay[0].sos_at);
  for (uint32_t k = 1; k < n; ++k) {
    const char rst[2] = {char(0xFF), char(0xD0 + ((k - 1) & 7))};
    out->append(rst, 2);
    out->append(reinterpret_cast<const char*>(bufs[k].p) + lay[k].entropy_at,
                lay[k].entropy_end - lay[k].entropy_at);
  }
  const char eoi[2] = {char(0xFF), char(0xD9)};
  out->append(eoi, 2);
  return Status::Ok();
}
namespace {
void PngWrite(png_structp png, png_bytep data, png_size_t n) {
  static_cast<std::string*>(png_get_io_ptr(png))->append(reinterpret_cast<const char*>(data), n);
}
void PngFlush(png_structp) {}
}  // namespace

Status EncodePng(const uint32_t* rgba, uint32_t w, uint32_t h, int channels, std::string* out) {
  out->clear();
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
  if (!png) return Status::Error("png_create_write_struct failed");
  png_infop info = png_create_info_struct(png);
  std::vector<uint8_t> row(size_t(w) * channels);
  if (setjmp(png_jmpbuf(png))) {
    png_destroy_write_struct(&png, &info);
    return Status::Error("PNG encoding failed");
  }
  png_set_write_fn(png, out, PngWrite, PngFlush);
  const int type = channels == 4 ? PNG_COLOR_TYPE_RGBA
                   : channels == 3 ? PNG_COLOR_TYPE_RGB
                                   : PNG_COLOR_TYPE_GRAY;
  png_set_IHDR(png, info, w, h, 8, type, PNG_INTERLACE_NONE, PNG_COMPRESSION_TYPE_DEFAULT,
               PNG_FILTER_TYPE_DEFAULT);
  png_set_compression_level(png, 1);
  png_set_filter(png, 0, PNG_FILTER_SUB);
  png_write_info(png, info);
  for (uint32_t y = 0; y < h; ++y) {
    const uint32_t* src = rgba + size_t(y) * w;
    for (uint32_t x = 0; x < w; ++x) {
      const uint32_t c = src[x];
      uint8_t* d = &row[size_t(x) * channels];
      d[0] = uint8_t(c);
      if (channels >= 3) {
        d[1] = uint8_t(c >> 8);
        d[2] = uint8_t(c >> 16);
      }
      if (channels == 4) d[3] = uint8_t(c >> 24);
    }
    png_write_row(png, row.data());
  }
  png_write_end(png, nullptr);
  png_destroy_write_struct(&png, &info);
  return Status::Ok();
}

}  // namespace gvx
