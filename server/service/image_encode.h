// Frame encoding for the render service: JPEG through libturbojpeg (lossy, for frames while the
// view moves) and PNG through libpng into memory (lossless, for converged frames and
// RenderImage). Input is gvx::Image's packed RGBA8 (R in the low byte), row 0 at the top.
// Thread-safe: each call has its own encoder state; JPEG strips run on a process-wide encoder
// pool (one ParallelFor at a time; a second caller waits for the pool, it never nests).
//
// Parallel JPEG: the image is cut into horizontal strips of whole MCU rows (16 pixel rows for
// 4:2:0), each strip is encoded on its own, and the strips' entropy-coded segments are joined
// into ONE baseline JPEG with a restart interval of one strip (DRI), an RSTn marker between
// strips. A restart resets the DC predictors, which is exactly the state a fresh encoder starts
// in, so every standard decoder reads the result, and it decodes to the very pixels of a
// one-strip encode with the same settings (same coefficients, same tables):
//
//   SOI APP0 DQT SOF0(height = whole image) DHT  DRI(Ri = MCUs per strip)  SOS
//   <strip 0 entropy data> RST0 <strip 1> RST1 ... RST7 <strip 8> RST0 ... <last strip> EOI
#pragma once

#include <cstdint>
#include <string>

#include "brickstore/core/status.h"

namespace gvx {

class ThreadPool;

// quality 1..100; chroma subsampled 4:2:0; fast integer DCT; alpha dropped. Images large
// enough to gain are encoded in JpegStripsFor(w, h) strips on the encoder pool.
Status EncodeJpeg(const uint32_t* rgba, uint32_t w, uint32_t h, int quality, std::string* out);

// The same with the strip count given: strips <= 1 is one plain encode without restart
// markers; more are capped at the image's MCU rows (and raised where one strip would exceed
// the 65535 MCUs a restart interval can count). pool: where the strips run (nullptr: the
// encoder pool). The result decodes to the same pixels whatever the strip count.
Status EncodeJpegStrips(const uint32_t* rgba, uint32_t w, uint32_t h, int quality, int strips,
                        ThreadPool* pool, std::string* out);

// How many strips EncodeJpeg uses for a w x h image with a pool of `threads` (0: the encoder
// pool's size): 1 for small images or one thread, else enough strips of at least ~64 K pixels
// for every thread to take a few (uneven content balances out).
int JpegStripsFor(uint32_t w, uint32_t h, int threads = 0);

// The encoder pool's threads (the calling thread included): hardware threads, at most 32;
// the environment variable GVX_JPEG_THREADS, read once, overrides it (1: one plain strip).
int JpegEncodeThreads();

// channels: 4 (RGBA8), 3 (RGB8, alpha dropped) or 1 (GRAY8 from the red channel).
// zlib level 1: a converged 1920x1080 frame must not stall the stream.
Status EncodePng(const uint32_t* rgba, uint32_t w, uint32_t h, int channels, std::string* out);

}  // namespace gvx
