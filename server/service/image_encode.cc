// JPEG and PNG encoders into memory.
#include "server/service/image_encode.h"

#include <png.h>
#include <turbojpeg.h>

#include <vector>

namespace gvx {

Status EncodeJpeg(const uint32_t* rgba, uint32_t w, uint32_t h, int quality, std::string* out) {
  tjhandle tj = tjInitCompress();
  if (!tj) return Status::Error("tjInitCompress failed");
  unsigned char* buf = nullptr;
  unsigned long size = 0;
  int rc = tjCompress2(tj, reinterpret_cast<const unsigned char*>(rgba), int(w), 0, int(h),
                       TJPF_RGBX, &buf, &size, TJSAMP_420, quality, TJFLAG_FASTDCT);
  Status s = Status::Ok();
  if (rc != 0) s = Status::Error(std::string("JPEG encoding failed: ") + tjGetErrorStr2(tj));
  else out->assign(reinterpret_cast<const char*>(buf), size);
  if (buf) tjFree(buf);
  tjDestroy(tj);
  return s;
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
