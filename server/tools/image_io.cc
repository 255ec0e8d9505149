// Image writers (image_io.h). Every file goes through an AtomicFile.
#include "server/tools/image_io.h"

#include <cstdio>
#include <vector>

#include "brickstore/core/atomic_file.h"

#ifdef GVX_HAVE_PNG
#include <png.h>
#endif

namespace gvx {
namespace {

bool EndsWith(const std::string& s, const std::string& t) {
  return s.size() >= t.size() && s.compare(s.size() - t.size(), t.size(), t) == 0;
}

// Rows of `channels` bytes per pixel (3: RGB, 4: RGBA) from the packed RGBA8 pixels.
void PackRow(const Image& img, uint32_t y, int channels, std::vector<uint8_t>* row) {
  row->resize(size_t(img.width) * channels);
  for (uint32_t x = 0; x < img.width; ++x) {
    const uint32_t c = img.rgba[size_t(y) * img.width + x];
    for (int k = 0; k < channels; ++k) (*row)[size_t(x) * channels + k] = uint8_t(c >> (8 * k));
  }
}

#ifdef GVX_HAVE_PNG
Status EncodePng(const Image& img, const std::string& path, AtomicFile* out) {
  std::vector<uint8_t> row;  // before setjmp: a longjmp must not skip its destructor
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
  png_infop info = png ? png_create_info_struct(png) : nullptr;
  if (!info) {
    png_destroy_write_struct(&png, nullptr);
    return Status::Error(path + ": PNG encoder unavailable");
  }
  if (setjmp(png_jmpbuf(png))) {
    png_destroy_write_struct(&png, &info);
    return Status::Error(path + ": PNG encoding failed");
  }
  png_init_io(png, out->file());
  png_set_IHDR(png, info, img.width, img.height, 8, PNG_COLOR_TYPE_RGB, PNG_INTERLACE_NONE,
               PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
  png_write_info(png, info);
  for (uint32_t y = 0; y < img.height; ++y) {
    PackRow(img, y, 3, &row);
    png_write_row(png, row.data());
  }
  png_write_end(png, nullptr);
  png_destroy_write_struct(&png, &info);
  return Status::Ok();
}
#endif

}  // namespace

bool IsImageName(const std::string& path) {
  return EndsWith(path, ".png") || EndsWith(path, ".pam") || EndsWith(path, ".ppm");
}

Status WriteImage(const Image& img, const std::string& path) {
  if (img.rgba.size() != size_t(img.width) * img.height)
    return Status::Error(path + ": image has no pixels to write");
  const bool pam = EndsWith(path, ".pam");
#ifndef GVX_HAVE_PNG
  // Not PPM bytes under a name that says PNG.
  if (!pam && !EndsWith(path, ".ppm"))
    return Status::Error(path + ": this build has no PNG writer (libpng was not found): write "
                         ".ppm or .pam");
#endif
  AtomicFile out;
  GVX_RETURN_IF_ERROR(out.Open(path));
#ifdef GVX_HAVE_PNG
  if (!pam && !EndsWith(path, ".ppm")) {
    GVX_RETURN_IF_ERROR(EncodePng(img, path, &out));
    return out.Commit();
  }
#endif
  const std::string header =
      pam ? "P7\nWIDTH " + std::to_string(img.width) + "\nHEIGHT " + std::to_string(img.height) +
                "\nDEPTH 4\nMAXVAL 255\nTUPLTYPE RGB_ALPHA\nENDHDR\n"
          : "P6\n" + std::to_string(img.width) + " " + std::to_string(img.height) + "\n255\n";
  out.Write(header.data(), header.size());
  std::vector<uint8_t> row;
  for (uint32_t y = 0; y < img.height; ++y) {
    PackRow(img, y, pam ? 4 : 3, &row);
    out.Write(row.data(), row.size());
  }
  return out.Commit();
}

Status WriteDepth(const Image& img, const std::string& path) {
  if (img.depth.empty()) return Status::Error("no depth was rendered");
  // The sidecar first: a reader that finds the depth file can rely on its description.
  const std::string json = "{\"dims\": [" + std::to_string(img.width) + ", " +
                           std::to_string(img.height) +
                           "], \"dtype\": \"float32\", \"unit\": \"mm from eye\"}\n";
  GVX_RETURN_IF_ERROR(WriteFileAtomically(path + ".json", json));
  Status s = WriteFileAtomically(path, img.depth.data(), img.depth.size() * sizeof(float));
  // No description left behind for a depth file that is not there (or is an older one).
  if (!s.ok()) std::remove((path + ".json").c_str());
  return s;
}

}  // namespace gvx
