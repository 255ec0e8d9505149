// Lossless per-brick compression (lz4, zstd) behind one interface. A codec that this build was
// compiled without reports a clear error instead of guessing. Stateless; thread-safe.
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

#include "brickstore/core/brick_format.h"
#include "brickstore/core/status.h"

namespace gvx {

bool CodecAvailable(Codec c);

// Compresses `n` bytes into `out` (resized). Returns false if the codec is unavailable.
bool Compress(Codec c, int level, const void* data, size_t n, std::vector<uint8_t>* out);

// Decompresses exactly `expected` bytes into `dst`; any other outcome is an error.
Status Decompress(Codec c, const void* data, size_t n, void* dst, size_t expected);

}  // namespace gvx
