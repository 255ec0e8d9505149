// The out-of-core pre-filter: streams a SlabSource in z and writes the full mip pyramid of
// bricks (with aprons, per-brick ranges, constant-brick elision, optional compression) into
// one store, atomically. By default the same pass also builds the max and min pyramids of
// levels >= 1 (a version-2 store, brick_format.h); `extremes = false` writes the mean only (a
// version-1 store). Peak memory is a few brick rows per level and pyramid, independent of depth.
//
// Thread-safety: one Prefilter call at a time per output path; uses ThreadPool::Default().
#pragma once

#include <cstdint>
#include <functional>
#include <string>

#include "brickstore/core/brick_format.h"
#include "brickstore/core/slab_source.h"
#include "brickstore/core/status.h"

namespace gvx {

struct PrefilterOptions {
  uint32_t brick_size = 32;  // interior voxels per side
  uint32_t apron = 1;
  Codec codec = Codec::kNone;
  int codec_level = 1;
  uint32_t alignment = 4096;
  double memory_gb = 4.0;  // budget for slabs and in-flight bricks
  bool progress = false;   // on stderr: a bar on a terminal, else a line a tenth (progress.h)
  bool extremes = true;    // also the max and min pyramids (gvx-prefilter --no-extremes: off)
};

struct PrefilterStats {
  double seconds = 0;
  uint64_t input_bytes = 0;
  uint64_t total_bricks = 0;     // bricks of the mean pyramid (index entries per variant)
  uint64_t constant_bricks = 0;  // of those, constant (no payload)
  uint64_t stored_bytes = 0;     // payload bytes, all variants
  uint64_t file_bytes = 0;
  uint64_t planned_memory_bytes = 0;
  uint32_t variants = 1;
  // The max and min pyramids' own bricks (levels >= 1; level 0 is the mean's): count, how
  // many of them are constant, and their payload bytes (included in stored_bytes).
  uint64_t extreme_bricks = 0;
  uint64_t extreme_constant_bricks = 0;
  uint64_t extreme_stored_bytes = 0;
};

// Estimated peak working memory for an input of this geometry.
uint64_t PrefilterMemoryBytes(const VolumeInfo& info, const PrefilterOptions& opt);

Status Prefilter(SlabSource& source, const std::string& out_path, const PrefilterOptions& opt,
                 PrefilterStats* stats);

// The store's JSON metadata document for `info` (used by Prefilter; exposed for tests).
std::string BuildMetadataJson(const VolumeInfo& info, const PyramidGeometry& pyr,
                              const PrefilterOptions& opt, const PrefilterStats& stats,
                              const std::vector<std::pair<std::string, std::string>>& extra);

}  // namespace gvx
