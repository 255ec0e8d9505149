// Writing rendered images: PNG through libpng when built with it, else binary PPM/PGM; raw
// float32 depth. Files are written atomically (temporary name, then rename).
#pragma once

#include <string>

#include "brickstore/core/status.h"
#include "server/core/renderer.h"

namespace gvx {

// RGBA8 image to PNG (or .ppm when libpng is absent or the name ends in .ppm).
Status WriteImage(const Image& img, const std::string& path);
// Depth as raw little-endian float32, row-major, with a JSON sidecar path + ".json".
Status WriteDepth(const Image& img, const std::string& path);

}  // namespace gvx
