// The on-disk layout of a GVX brick store (`.gvx`), versions 1 and 2, and the level/brick
// arithmetic that every reader and writer shares. Plain PODs, little-endian, no pointers;
// header-only and safe to include from host and device code. docs/brick-format.md is the prose
// specification.
//
// Version 2 adds brick variants: besides the MEAN pyramid (version 1's only one) a store may
// carry a MAX and a MIN pyramid for levels >= 1 (level l+1 voxel = max / min of the 2x2x2
// level-l voxels of the same pyramid), so that MIP and MinIP keep thin extremes at coarse
// levels. Level 0 is shared: the max/min entries of level 0 repeat the mean entries (same
// payload offsets, no extra payload bytes). The index is variant-major: `variants` copies of
// the per-variant index (mean first, exactly version 1's index; then max, then min).
//
// File layout (all offsets absolute, little-endian):
//
//   0        512                       payload area                     index        meta
//   +--------+--------+-------+-------+---------------------+---------+------------+------+
//   | Header | pad to |brick  |brick  |  ...  each payload  |  ...    | BrickEntry | JSON |
//   | 512 B  | align  |payload|payload|  starts on `align`  |         | x count    | UTF-8|
//   +--------+--------+-------+-------+---------------------+---------+------------+------+
//
// Header (512 bytes):
//   off  size  field
//     0     8  magic            "GVXBRICK"
//     8     4  version          1, or 2 (then `variants` is meaningful)
//    12     4  header_bytes     512
//    16     4  dtype            1=uint8 2=int16 3=uint16 4=float32
//    20     4  brick_size       N: interior voxels per brick side (same at every level)
//    24     4  apron            A: border voxels on each side (stored side = N + 2A)
//    28     4  num_levels       level 0 = full resolution; the last level is one brick
//    32    12  dims[3]          level-0 size in voxels (x, y, z)
//    44     4  alignment        payload alignment in bytes (power of two)
//    48     8  index_offset     byte offset of the brick index
//    56     8  index_count      number of BrickEntry records (all levels, all variants)
//    64     8  meta_offset      byte offset of the JSON metadata
//    72     8  meta_bytes       its length
//    80   128  patient_matrix   16 x float64, row-major: (i, j, k, 1) voxel index -> LPS mm
//   208     8  value_min        float64, over all level-0 voxels
//   216     8  value_max        float64
//   224     8  window_center    float64 (default display window)
//   232     8  window_width     float64 (0: none given)
//   240     4  index_crc32c     CRC-32C of the index bytes
//   244     4  meta_crc32c      CRC-32C of the JSON bytes
//   248     8  rescale_slope    float64: modality value = stored * slope + intercept (0: 1)
//   256     8  rescale_intercept float64 (e.g. HU for CT stored as unsigned HU + 1024)
//   264     4  variants         version 2: 1 (mean) or 3 (mean, max, min); version 1: 0
//   268   240  reserved         zero
//   508     4  header_crc32c    CRC-32C of bytes [0, 508)
//
// BrickEntry (32 bytes), index order: variant (mean, max, min), then level 0 first; within a
// level z, then y, then x (x fastest):
//   off  size  field
//     0     8  offset           payload byte offset (0 when the brick is constant)
//     8     4  stored_bytes     payload length as stored (after compression)
//    12     1  codec            0=none 1=lz4 2=zstd
//    13     1  flags            bit0 kConstant: every stored voxel equals `value`, no payload
//                               bit1 kSubtreeConstant: min == max, the whole subtree is `value`
//    14     2  reserved         zero
//    16     4  min              float32: min over this brick's stored voxels and its subtree
//    20     4  max              float32: max, likewise (bounds every finer sample under it);
//                               both over the entry's own variant (its subtree in that pyramid)
//    24     4  value            float32: the constant value when kConstant
//    28     4  crc32c           CRC-32C of the stored payload bytes (0 when constant)
//
// A decoded payload is (N+2A)^3 voxels of dtype, x fastest. Stored voxel (i, j, k) of brick
// (bx, by, bz) at level l holds level-l voxel (bx*N - A + i, ...) clamped to the level's dims.
// Level l+1 voxel v is the mean of the level-l voxels 2v and 2v+1 on each axis that exist
// (rounded half away from zero for integer types); in the max and min pyramids, their max and
// min (exact, no rounding).
#pragma once

#include <cstdint>
#include <cstring>
#include <string>

namespace gvx {

constexpr char kStoreMagic[8] = {'G', 'V', 'X', 'B', 'R', 'I', 'C', 'K'};
constexpr uint32_t kStoreVersion = 2;          // written when a store has extremes
constexpr uint32_t kStoreVersionMeanOnly = 1;  // written for mean-only stores (--no-extremes)
constexpr uint32_t kHeaderBytes = 512;
constexpr uint32_t kMaxLevels = 24;
// Interior brick sizes a store may have, and the widest apron: at brick 256 and float32 one
// stored brick is then at most 288^3 x 4 bytes (96 MB), so a crafted header cannot make a brick
// store or a render node read, send or allocate gigabytes for one brick.
constexpr uint32_t kMinBrickSize = 4;
constexpr uint32_t kMaxBrickSize = 256;
constexpr uint32_t kMaxApron = 16;
// Whether an interior brick size and apron are ones a store may have (the bounds above, and an
// apron no wider than the brick): what the writer, every reader and the render node check.
inline bool BrickGeometryInBounds(uint32_t brick_size, uint32_t apron) {
  return brick_size >= kMinBrickSize && brick_size <= kMaxBrickSize && apron <= kMaxApron &&
         apron <= brick_size;
}
// The rule BrickGeometryInBounds checks, as an error message says it.
inline std::string BrickGeometryBoundsText() {
  return "brick size must be between " + std::to_string(kMinBrickSize) + " and " +
         std::to_string(kMaxBrickSize) + ", and the apron at most " + std::to_string(kMaxApron) +
         " voxels and at most the brick size";
}
// The most bricks per variant that a reader accepts: the exact count, well below the point
// where `variants` times it (or an index's byte size) could wrap a uint64.
constexpr uint64_t kMaxBricksPerVariant = uint64_t(1) << 48;
// The longest metadata JSON a reader accepts. The writer's is a few KiB; a crafted header must
// not make a reader allocate what a (sparse) file claims, and GetVolume sends it in one message.
constexpr uint64_t kMaxMetadataBytes = uint64_t(16) << 20;

enum class Codec : uint8_t { kNone = 0, kLz4 = 1, kZstd = 2 };

inline const char* CodecName(Codec c) {
  switch (c) {
    case Codec::kNone: return "none";
    case Codec::kLz4: return "lz4";
    case Codec::kZstd: return "zstd";
  }
  return "invalid";
}

enum BrickFlags : uint8_t { kConstant = 1, kSubtreeConstant = 2 };

// Which pyramid a brick belongs to. The numbers are the variant's position in the index.
enum class BrickVariant : uint32_t { kMean = 0, kMax = 1, kMin = 2 };
constexpr uint32_t kVariantsMeanOnly = 1;
constexpr uint32_t kVariantsWithExtremes = 3;

inline const char* VariantName(BrickVariant v) {
  switch (v) {
    case BrickVariant::kMean: return "mean";
    case BrickVariant::kMax: return "max";
    case BrickVariant::kMin: return "min";
  }
  return "invalid";
}

#pragma pack(push, 1)
struct StoreHeader {
  char magic[8];
  uint32_t version;
  uint32_t header_bytes;
  uint32_t dtype;
  uint32_t brick_size;
  uint32_t apron;
  uint32_t num_levels;
  uint32_t dims[3];
  uint32_t alignment;
  uint64_t index_offset;
  uint64_t index_count;
  uint64_t meta_offset;
  uint64_t meta_bytes;
  double patient_matrix[16];
  double value_min;
  double value_max;
  double window_center;
  double window_width;
  uint32_t index_crc32c;
  uint32_t meta_crc32c;
  double rescale_slope;
  double rescale_intercept;
  uint32_t variants;  // version 2 only (0 in version 1 files)
  uint8_t reserved[240];
  uint32_t header_crc32c;
};

struct BrickEntry {
  uint64_t offset;
  uint32_t stored_bytes;
  uint8_t codec;
  uint8_t flags;
  uint16_t reserved;
  float min;
  float max;
  float value;
  uint32_t crc32c;
};
#pragma pack(pop)

static_assert(sizeof(StoreHeader) == kHeaderBytes, "StoreHeader must be 512 bytes");
static_assert(sizeof(BrickEntry) == 32, "BrickEntry must be 32 bytes");

// A brick of one variant's pyramid. Level-0 bricks are the same in every variant; code that
// caches or fetches them uses the mean key (Canonical()).
struct BrickKey {
  uint32_t level = 0, x = 0, y = 0, z = 0;
  BrickVariant variant = BrickVariant::kMean;
  bool operator==(const BrickKey& o) const {
    return level == o.level && x == o.x && y == o.y && z == o.z && variant == o.variant;
  }
  // The key under which this brick is stored: level 0 is the mean's in every variant.
  BrickKey Canonical() const {
    BrickKey k = *this;
    if (k.level == 0) k.variant = BrickVariant::kMean;
    return k;
  }
};

// Without overflow: (a + b - 1) / b would wrap for a near 2^32 (a crafted header's dims).
inline uint32_t CeilDiv(uint32_t a, uint32_t b) { return a / b + (a % b != 0 ? 1 : 0); }

// The level geometry derived from dims and brick size; identical for writer and readers.
struct LevelGeometry {
  uint32_t dims[3];     // voxels at this level
  uint32_t bricks[3];   // bricks per axis
  uint64_t first;       // index of this level's first BrickEntry
  uint64_t count() const { return uint64_t(bricks[0]) * bricks[1] * bricks[2]; }
};

struct PyramidGeometry {
  uint32_t brick_size = 0;
  uint32_t apron = 0;
  uint32_t num_levels = 0;
  LevelGeometry levels[kMaxLevels];
  uint64_t total_bricks = 0;  // bricks of one variant, all levels
  uint32_t variants = 1;      // pyramids in the index (1: mean; 3: mean, max, min)

  uint64_t entry_count() const { return total_bricks * variants; }

  uint32_t stored_side() const { return brick_size + 2 * apron; }
  uint64_t stored_voxels() const {
    uint64_t s = stored_side();
    return s * s * s;
  }
  // The brick's position within one variant's index, [0, total_bricks): the variant is ignored.
  uint64_t IndexOf(const BrickKey& k) const {
    const LevelGeometry& g = levels[k.level];
    return g.first + (uint64_t(k.z) * g.bricks[1] + k.y) * g.bricks[0] + k.x;
  }
  // The key's entry in the whole (variant-major) index, [0, entry_count()).
  uint64_t EntryIndex(const BrickKey& k) const {
    return uint64_t(k.variant) * total_bricks + IndexOf(k);
  }
  bool IsValid(const BrickKey& k) const {
    if (k.level >= num_levels || uint32_t(k.variant) >= variants) return false;
    const LevelGeometry& g = levels[k.level];
    return k.x < g.bricks[0] && k.y < g.bricks[1] && k.z < g.bricks[2];
  }
  // The key of entry `index` of the whole index (EntryIndex(KeyOf(i)) == i); for i below
  // total_bricks that is a mean key and IndexOf(KeyOf(i)) == i too.
  BrickKey KeyOf(uint64_t index) const {
    BrickKey k;
    k.variant = BrickVariant(uint32_t(index / total_bricks));
    index %= total_bricks;
    uint32_t l = 0;
    while (l + 1 < num_levels && index >= levels[l + 1].first) ++l;
    const LevelGeometry& g = levels[l];
    uint64_t r = index - g.first;
    k.level = l;
    k.x = uint32_t(r % g.bricks[0]);
    k.y = uint32_t((r / g.bricks[0]) % g.bricks[1]);
    k.z = uint32_t(r / (uint64_t(g.bricks[0]) * g.bricks[1]));
    return k;
  }
};

// Computes the pyramid for level-0 dims and interior brick size N: level l has ceil(d / 2^l)
// voxels per axis, and levels continue until one brick covers the level. One variant (set
// `variants` after the call for a store with extremes). Returns false if the inputs are
// degenerate, need more than kMaxLevels levels or more than kMaxBricksPerVariant bricks (so
// that no count wraps, whatever a crafted header says).
inline bool ComputePyramid(const uint32_t dims[3], uint32_t brick_size, uint32_t apron,
                           PyramidGeometry* out) {
  if (brick_size < 2 || dims[0] == 0 || dims[1] == 0 || dims[2] == 0) return false;
  PyramidGeometry p;
  p.brick_size = brick_size;
  p.apron = apron;
  uint32_t d[3] = {dims[0], dims[1], dims[2]};
  uint64_t first = 0;
  for (uint32_t l = 0;; ++l) {
    if (l >= kMaxLevels) return false;
    LevelGeometry& g = p.levels[l];
    for (int a = 0; a < 3; ++a) {
      g.dims[a] = d[a];
      g.bricks[a] = CeilDiv(d[a], brick_size);
    }
    g.first = first;
    // An axis has at most 2^31 bricks, so x * y fits 64 bits; the product with z and the sum
    // are checked against the cap before they could wrap.
    const uint64_t xy = uint64_t(g.bricks[0]) * g.bricks[1];
    if (g.bricks[2] != 0 && xy > kMaxBricksPerVariant / g.bricks[2]) return false;
    first += g.count();
    if (first > kMaxBricksPerVariant) return false;
    p.num_levels = l + 1;
    if (g.bricks[0] == 1 && g.bricks[1] == 1 && g.bricks[2] == 1) break;
    for (int a = 0; a < 3; ++a) d[a] = d[a] / 2 + (d[a] & 1);  // ceil(d / 2), no wrap
  }
  p.total_bricks = first;
  *out = p;
  return true;
}

}  // namespace gvx
