// Writing rendered images: PNG through libpng when built with it, binary PPM (RGB) or PAM
// (RGBA, netpbm P7) by name; raw float32 depth. Every file is written atomically (AtomicFile:
// a temporary name, fsync, rename), so a failure never leaves a partial image.
#pragma once

#include <string>

#include "brickstore/core/status.h"
#include "server/core/renderer.h"

namespace gvx {

// Whether `path` names an image WriteImage writes by its own format: it ends in .png, .pam or
// .ppm.
bool IsImageName(const std::string& path);
// RGBA8 image to RGBA PAM when the name ends in .pam, to RGB PPM when it ends in .ppm, else to
// RGB PNG; a build without libpng refuses the PNG case.
Status WriteImage(const Image& img, const std::string& path);
// Depth as raw little-endian float32, row-major, with a JSON sidecar path + ".json".
Status WriteDepth(const Image& img, const std::string& path);

}  // namespace gvx
