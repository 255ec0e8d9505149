// Frame encoding for the render service: JPEG through libturbojpeg (lossy, for frames while the
// view moves) and PNG through libpng into memory (lossless, for converged frames and
// RenderImage). Input is gvx::Image's packed RGBA8 (R in the low byte), row 0 at the top.
// Stateless functions; thread-safe (each call has its own encoder state).
#pragma once

#include <cstdint>
#include <string>

#include "brickstore/core/status.h"

namespace gvx {

// quality 1..100; chroma subsampled 4:2:0; alpha dropped.
Status EncodeJpeg(const uint32_t* rgba, uint32_t w, uint32_t h, int quality, std::string* out);
// channels: 4 (RGBA8), 3 (RGB8, alpha dropped) or 1 (GRAY8 from the red channel).
// zlib level 1: a converged 1920x1080 frame must not stall the stream.
Status EncodePng(const uint32_t* rgba, uint32_t w, uint32_t h, int channels, std::string* out);

}  // namespace gvx
