// Image writers.
#include "server/tools/image_io.h"

#include <unistd.h>

#include <cstdio>
#include <vector>

#ifdef GVX_HAVE_PNG
#include <png.h>
#endif

namespace gvx {
namespace {

bool EndsWith(const std::string& s, const std::string& t) {
  return s.size() >= t.size() && s.compare(s.size() - t.size(), t.size(), t) == 0;
}

Status Commit(const std::string& tmp, const std::string& path) {
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    unlink(tmp.c_str());
    return Status::Error(path + ": cannot write");
  }
  return Status::Ok();
}

}  // namespace

Status WriteImage(const Image& img, const std::string& path) {
  const std::string tmp = path + ".tmp-" + std::to_string(getpid());
  FILE* f = std::fopen(tmp.c_str(), "wb");
  if (!f) return Status::Error(path + ": cannot create");
#ifdef GVX_HAVE_PNG
  if (!EndsWith(path, ".ppm")) {
    png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
    png_infop info = png_create_info_struct(png);
    if (setjmp(png_jmpbuf(png))) {
      png_destroy_write_struct(&png, &info);
      std::fclose(f);
      unlink(tmp.c_str());
      return Status::Error(path + ": PNG encoding failed");
    }
    png_init_io(png, f);
    png_set_IHDR(png, info, img.width, img.height, 8, PNG_COLOR_TYPE_RGB, PNG_INTERLACE_NONE,
                 PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
    png_write_info(png, info);
    std::vector<uint8_t> row(size_t(img.width) * 3);
    for (uint32_t y = 0; y < img.height; ++y) {
      for (uint32_t x = 0; x < img.width; ++x) {
        uint32_t c = img.rgba[size_t(y) * img.width + x];
        row[3 * x] = uint8_t(c);
        row[3 * x + 1] = uint8_t(c >> 8);
        row[3 * x + 2] = uint8_t(c >> 16);
      }
      png_write_row(png, row.data());
    }
    png_write_end(png, nullptr);
    png_destroy_write_struct(&png, &info);
    std::fclose(f);
    return Commit(tmp, path);
  }
#endif
  std::fprintf(f, "P6\n%u %u\n255\n", img.width, img.height);
  for (uint32_t c : img.rgba) {
    uint8_t px[3] = {uint8_t(c), uint8_t(c >> 8), uint8_t(c >> 16)};
    std::fwrite(px, 1, 3, f);
  }
  std::fclose(f);
  return Commit(tmp, path);
}

Status WriteDepth(const Image& img, const std::string& path) {
  if (img.depth.empty()) return Status::Error("no depth was rendered");
  const std::string tmp = path + ".tmp-" + std::to_string(getpid());
  FILE* f = std::fopen(tmp.c_str(), "wb");
  if (!f) return Status::Error(path + ": cannot create");
  std::fwrite(img.depth.data(), sizeof(float), img.depth.size(), f);
  std::fclose(f);
  GVX_RETURN_IF_ERROR(Commit(tmp, path));
  FILE* j = std::fopen((path + ".json").c_str(), "w");
  if (j) {
    std::fprintf(j, "{\"dims\": [%u, %u], \"dtype\": \"float32\", \"unit\": \"mm from eye\"}\n",
                 img.width, img.height);
    std::fclose(j);
  }
  return Status::Ok();
}

}  // namespace gvx
