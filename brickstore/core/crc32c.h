// CRC-32C (Castagnoli), the checksum of GVX store headers, indexes and brick payloads. Uses the
// SSE4.2 crc32 instruction when the CPU has it, a table otherwise. Pure function; thread-safe.
#pragma once

#include <cstddef>
#include <cstdint>

namespace gvx {

// Extends `crc` (0 to start) over `n` bytes at `data`.
uint32_t Crc32c(const void* data, size_t n, uint32_t crc = 0);

}  // namespace gvx
