// Unit tests of the store format pieces: CRC-32C, pyramid arithmetic, writer/reader round trip,
// corruption and truncation detection, atomic commit.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <cerrno>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <functional>
#include <future>
#include <iterator>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include "brickstore/core/crc32c.h"
#include "brickstore/core/dtype.h"
#include "brickstore/core/prefilter.h"
#include "brickstore/core/store_reader.h"
#include "brickstore/core/store_writer.h"

namespace gvx {
namespace {

std::string TempPath(const std::string& name) {
  return ::testing::TempDir() + "/gvx_" + std::to_string(getpid()) + "_" + name;
}

TEST(Crc32c, KnownValue) {
  const char* s = "123456789";
  EXPECT_EQ(Crc32c(s, 9), 0xE3069283u);
  // Incremental equals one-shot.
  EXPECT_EQ(Crc32c(s + 4, 5, Crc32c(s, 4)), 0xE3069283u);
}

TEST(Pyramid, LevelsHalveUntilOneBrick) {
  uint32_t dims[3] = {100, 64, 33};
  PyramidGeometry p;
  ASSERT_TRUE(ComputePyramid(dims, 16, 1, &p));
  EXPECT_EQ(p.levels[0].bricks[0], 7u);
  EXPECT_EQ(p.levels[1].dims[0], 50u);
  EXPECT_EQ(p.levels[1].dims[2], 17u);
  EXPECT_EQ(p.levels[p.num_levels - 1].count(), 1u);
  for (uint32_t l = 0; l + 1 < p.num_levels; ++l)
    for (int a = 0; a < 3; ++a)  // octree: a parent covers at most 2 children per axis
      EXPECT_LE(p.levels[l].bricks[a], 2 * p.levels[l + 1].bricks[a]);
  for (uint64_t i = 0; i < p.total_bricks; ++i) EXPECT_EQ(p.IndexOf(p.KeyOf(i)), i);
}

// A crafted header's dims near 2^32 used to wrap CeilDiv, the halving and the brick counts, so
// that a reader accepted a geometry whose index positions run past its entries. The pyramid is
// now either exact (checked against 128-bit arithmetic) or refused.
TEST(Pyramid, CountsNeverWrap) {
  struct Case {
    uint32_t dims[3];
    uint32_t brick;
  };
  const Case cases[] = {
      {{0xFFFFFFFDu, 1, 1}, 4},     {{0xFFFFFFFFu, 1, 1}, 256},  {{0xFFFFFF01u, 3, 2}, 256},
      {{1u << 31, 1u << 31, 1u << 31}, 4}, {{1u << 31, 1u << 31, 1u << 31}, 256},
      {{1u << 31, 1u << 31, 64}, 4},
      {{0xFFFFFFFFu, 0xFFFFFFFFu, 0xFFFFFFFFu}, 256}, {{1u << 20, 1u << 20, 1u << 8}, 256},
  };
  for (const Case& c : cases) {
    unsigned __int128 total = 0;
    uint64_t d[3] = {c.dims[0], c.dims[1], c.dims[2]};
    std::vector<std::array<uint64_t, 3>> bricks;
    for (;;) {
      std::array<uint64_t, 3> b;
      for (int a = 0; a < 3; ++a) b[a] = (d[a] + c.brick - 1) / c.brick;
      bricks.push_back(b);
      total += (unsigned __int128)b[0] * b[1] * b[2];
      if (b[0] == 1 && b[1] == 1 && b[2] == 1) break;
      for (int a = 0; a < 3; ++a) d[a] = (d[a] + 1) / 2;
    }
    PyramidGeometry p;
    const bool ok = ComputePyramid(c.dims, c.brick, 1, &p);
    const std::string what = std::to_string(c.dims[0]) + "x" + std::to_string(c.dims[1]) + "x" +
                             std::to_string(c.dims[2]) + " / " + std::to_string(c.brick);
    if (total > kMaxBricksPerVariant || bricks.size() > kMaxLevels) {
      EXPECT_FALSE(ok) << what;
      continue;
    }
    ASSERT_TRUE(ok) << what;
    ASSERT_EQ(p.num_levels, bricks.size()) << what;
    EXPECT_EQ(p.total_bricks, uint64_t(total)) << what;
    for (uint32_t l = 0; l < p.num_levels; ++l)
      for (int a = 0; a < 3; ++a) EXPECT_EQ(p.levels[l].bricks[a], bricks[l][a]) << what;
  }
}

class Ramp : public SlabSource {
 public:
  explicit Ramp(uint32_t x, uint32_t y, uint32_t z) {
    info_.dtype = DType::kUInt16;
    info_.dims[0] = x; info_.dims[1] = y; info_.dims[2] = z;
  }
  const VolumeInfo& info() const override { return info_; }
  Status ReadSlices(uint32_t z0, uint32_t n, void* dst) override {
    auto* p = static_cast<uint16_t*>(dst);
    for (uint32_t k = 0; k < n; ++k)
      for (uint32_t y = 0; y < info_.dims[1]; ++y)
        for (uint32_t x = 0; x < info_.dims[0]; ++x)
          *p++ = uint16_t((x * 7 + y * 13 + (z0 + k) * 29) % 1000 + (x > 20 ? 0 : 5000));
    return Status::Ok();
  }
  VolumeInfo info_;
};

TEST(Store, RoundTripAndCorruption) {
  Ramp src(40, 37, 23);
  std::string path = TempPath("rt.gvx");
  PrefilterOptions opt;
  opt.brick_size = 8;
  PrefilterStats stats;
  ASSERT_TRUE(Prefilter(src, path, opt, &stats).ok());
  std::unique_ptr<StoreReader> r;
  Status s = StoreReader::Open(path, &r);
  ASSERT_TRUE(s.ok()) << s.message();
  std::vector<uint16_t> brick(r->pyramid().stored_voxels());
  ASSERT_TRUE(r->ReadBrick({0, 1, 2, 1}, brick.data()).ok());
  // Interior voxel (0,0,0) of brick (1,2,1) is volume voxel (8, 16, 8).
  const uint32_t S = r->pyramid().stored_side();
  EXPECT_EQ(brick[(1 * S + 1) * S + 1], uint16_t((8 * 7 + 16 * 13 + 8 * 29) % 1000 + 5000));

  // Flip one payload byte: that brick fails its checksum, with the file named.
  const BrickEntry& e = r->entry(BrickKey{0, 1, 2, 1});
  ASSERT_FALSE(e.flags & kConstant);
  {
    std::fstream f(path, std::ios::in | std::ios::out | std::ios::binary);
    f.seekg(std::streamoff(e.offset + 10));
    char c;
    f.read(&c, 1);
    c ^= 0x5a;
    f.seekp(std::streamoff(e.offset + 10));
    f.write(&c, 1);
  }
  s = r->ReadBrick({0, 1, 2, 1}, brick.data());
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.message().find("checksum"), std::string::npos);
  EXPECT_NE(s.message().find(path), std::string::npos);

  // Truncation is refused at open.
  ASSERT_EQ(truncate(path.c_str(), off_t(r->file_bytes() - 100)), 0);
  std::unique_ptr<StoreReader> r2;
  s = StoreReader::Open(path, &r2);
  EXPECT_FALSE(s.ok());
  std::remove(path.c_str());
}

TEST(Store, VersionOneHasTheMeanOnlyAndVersionTwoAllThree) {
  Ramp src(40, 37, 23);
  std::string p1 = TempPath("v1.gvx"), p2 = TempPath("v2.gvx");
  PrefilterOptions opt;
  opt.brick_size = 8;
  opt.extremes = false;
  ASSERT_TRUE(Prefilter(src, p1, opt, nullptr).ok());
  opt.extremes = true;
  ASSERT_TRUE(Prefilter(src, p2, opt, nullptr).ok());
  std::unique_ptr<StoreReader> r1, r2;
  ASSERT_TRUE(StoreReader::Open(p1, &r1).ok());
  ASSERT_TRUE(StoreReader::Open(p2, &r2).ok());
  EXPECT_EQ(r1->header().version, 1u);
  EXPECT_EQ(r1->variants(), 1u);
  EXPECT_EQ(r2->header().version, 2u);
  EXPECT_EQ(r2->variants(), 3u);
  // The mean part of the version-2 index is the version-1 index, payload offsets aside (the
  // extremes' payloads are interleaved with the mean's in the file).
  ASSERT_EQ(r1->entries().size() * 3, r2->entries().size());
  for (size_t i = 0; i < r1->entries().size(); ++i) {
    EXPECT_EQ(r1->entry(i).min, r2->entry(i).min);
    EXPECT_EQ(r1->entry(i).max, r2->entry(i).max);
    EXPECT_EQ(r1->entry(i).flags, r2->entry(i).flags);
    EXPECT_EQ(r1->entry(i).crc32c, r2->entry(i).crc32c);
  }
  EXPECT_EQ(r1->mean_index_crc32c(), r1->header().index_crc32c);
  std::vector<uint16_t> a(r1->pyramid().stored_voxels()), b(a.size());
  const BrickKey mean{1, 0, 0, 0}, max{1, 0, 0, 0, BrickVariant::kMax};
  ASSERT_TRUE(r1->ReadBrick(mean, a.data()).ok());
  ASSERT_TRUE(r2->ReadBrick(mean, b.data()).ok());
  EXPECT_EQ(a, b);
  // A version-1 store has no max pyramid; a version-2 store's max brick bounds the mean's.
  EXPECT_FALSE(r1->ReadBrick(max, a.data()).ok());
  ASSERT_TRUE(r2->ReadBrick(max, a.data()).ok());
  for (size_t i = 0; i < a.size(); ++i) ASSERT_GE(a[i], b[i]);
  EXPECT_NE(a, b);

  // A variant count other than 1 or 3 is refused (the header CRC made to match).
  {
    StoreHeader h = r2->header();
    h.variants = 2;
    h.header_crc32c = Crc32c(&h, offsetof(StoreHeader, header_crc32c));
    std::fstream f(p2, std::ios::in | std::ios::out | std::ios::binary);
    f.write(reinterpret_cast<const char*>(&h), sizeof h);
  }
  std::unique_ptr<StoreReader> bad;
  Status s = StoreReader::Open(p2, &bad);
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.message().find("variant"), std::string::npos);
  std::remove(p1.c_str());
  std::remove(p2.c_str());
}

// A small ramp store (bricks of 8) at `path`, opened, and its bytes: the base that the crafted
// stores below change.
void WriteRampStore(const std::string& path, std::unique_ptr<StoreReader>* good,
                    std::vector<char>* bytes) {
  Ramp src(20, 18, 12);
  PrefilterOptions opt;
  opt.brick_size = 8;
  ASSERT_TRUE(Prefilter(src, path, opt, nullptr).ok());
  ASSERT_TRUE(StoreReader::Open(path, good).ok());
  std::ifstream f(path, std::ios::binary);
  bytes->assign(std::istreambuf_iterator<char>(f), {});
}

void WriteBytes(const std::string& path, const std::vector<char>& b) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(b.data(), std::streamsize(b.size()));
}

// Crafted headers (CRC made to match, as a hostile or buggy writer could) are refused with a
// message: offsets and sizes that wrap past 2^64, an index larger than the file, brick
// geometry the writer cannot produce. They used to pass the bounds checks by overflow and make
// Open allocate without bound (and so take a brick store serving the folder down).
TEST(Store, CraftedHeadersAreRefused) {
  const std::string path = TempPath("craft.gvx"), bad = TempPath("craft_bad.gvx");
  std::unique_ptr<StoreReader> good;
  std::vector<char> bytes;
  ASSERT_NO_FATAL_FAILURE(WriteRampStore(path, &good, &bytes));
  const StoreHeader base = good->header();
  struct Case {
    const char* what;
    void (*change)(StoreHeader*);
  };
  const Case cases[] = {
      {"metadata wrapping past 2^64",
       [](StoreHeader* h) { h->meta_offset = ~uint64_t(0) - (uint64_t(1) << 40) + 100; h->meta_bytes = uint64_t(1) << 40; }},
      {"index wrapping past 2^64", [](StoreHeader* h) { h->index_offset = ~uint64_t(0) - 10; }},
      {"index count larger than the file", [](StoreHeader* h) { h->index_count = uint64_t(1) << 61; }},
      {"brick size 1000", [](StoreHeader* h) { h->brick_size = 1000; }},
      {"apron larger than the brick", [](StoreHeader* h) { h->apron = 100000; }},
      {"alignment not a power of two", [](StoreHeader* h) { h->alignment = 24; }},
      {"header bytes", [](StoreHeader* h) { h->header_bytes = 0; }},
  };
  for (const Case& c : cases) {
    StoreHeader h = base;
    c.change(&h);
    h.header_crc32c = Crc32c(&h, offsetof(StoreHeader, header_crc32c));
    std::vector<char> b = bytes;
    std::memcpy(b.data(), &h, sizeof h);
    WriteBytes(bad, b);
    std::unique_ptr<StoreReader> r;
    const Status s = StoreReader::Open(bad, &r);
    EXPECT_FALSE(s.ok()) << c.what;
    EXPECT_NE(s.message().find(bad), std::string::npos) << c.what << ": " << s.message();
  }
  std::remove(path.c_str());
  std::remove(bad.c_str());
}

// The apron is capped (kMaxApron) so that one brick stays bounded: the pre-filter and the writer
// refuse a wider one, and a reader refuses a header that claims one, though its geometry is
// otherwise consistent (the brick counts do not depend on the apron).
TEST(Store, ApronWiderThanTheCapIsRefused) {
  const std::string path = TempPath("apron16.gvx"), bad = TempPath("apron17.gvx");
  Ramp src(20, 18, 12);
  PrefilterOptions opt;
  opt.brick_size = 32;
  opt.apron = kMaxApron;
  ASSERT_TRUE(Prefilter(src, path, opt, nullptr).ok());
  std::unique_ptr<StoreReader> good;
  ASSERT_TRUE(StoreReader::Open(path, &good).ok());
  EXPECT_EQ(good->pyramid().apron, kMaxApron);

  opt.apron = kMaxApron + 1;
  Status s = Prefilter(src, bad, opt, nullptr);
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.message().find("apron"), std::string::npos) << s.message();
  std::unique_ptr<StoreWriter> w;
  s = StoreWriter::Create(bad, src.info(), 32, kMaxApron + 1, 64, &w);
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.message().find("apron"), std::string::npos) << s.message();

  std::ifstream f(path, std::ios::binary);
  std::vector<char> bytes((std::istreambuf_iterator<char>(f)), {});
  StoreHeader h = good->header();
  h.apron = kMaxApron + 1;
  h.header_crc32c = Crc32c(&h, offsetof(StoreHeader, header_crc32c));
  std::memcpy(bytes.data(), &h, sizeof h);
  WriteBytes(bad, bytes);
  std::unique_ptr<StoreReader> r;
  s = StoreReader::Open(bad, &r);
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.message().find("brick geometry"), std::string::npos) << s.message();
  std::remove(path.c_str());
  std::remove(bad.c_str());
}

// Header and index fields that are in bounds of the file but still impossible: metadata that a
// sparse file makes "fit" (Open allocated all of it: 1 TiB threw bad_alloc and aborted
// gvx-inspect), and an uncompressed payload shorter than a brick (served, then undecodable).
TEST(Store, OversizedMetadataAndMisSizedPayloadsAreRefused) {
  const std::string path = TempPath("size.gvx"), bad = TempPath("size_bad.gvx");
  std::unique_ptr<StoreReader> good;
  std::vector<char> bytes;
  ASSERT_NO_FATAL_FAILURE(WriteRampStore(path, &good, &bytes));
  {  // metadata of 1 TiB in a sparse file of that length
    StoreHeader h = good->header();
    h.meta_bytes = uint64_t(1) << 40;
    h.header_crc32c = Crc32c(&h, offsetof(StoreHeader, header_crc32c));
    std::vector<char> b = bytes;
    std::memcpy(b.data(), &h, sizeof h);
    WriteBytes(bad, b);
    ASSERT_EQ(truncate(bad.c_str(), off_t(h.meta_offset + h.meta_bytes)), 0);
    std::unique_ptr<StoreReader> r;
    const Status s = StoreReader::Open(bad, &r);
    EXPECT_FALSE(s.ok());
    EXPECT_NE(s.message().find("metadata"), std::string::npos) << s.message();
  }
  {  // the first stored brick two bytes short, with every CRC made to match
    StoreHeader h = good->header();
    std::vector<BrickEntry> entries = good->entries();
    uint64_t i = 0;
    while (entries[i].flags & kConstant) ++i;
    ASSERT_EQ(entries[i].codec, uint8_t(Codec::kNone));
    BrickEntry& e = entries[i];
    e.stored_bytes -= 2;
    e.crc32c = Crc32c(bytes.data() + e.offset, e.stored_bytes);
    const uint64_t n0 = good->pyramid().levels[0].count(), t = good->pyramid().total_bricks;
    for (uint32_t v = 1; v < good->variants(); ++v)
      std::copy(entries.begin(), entries.begin() + n0, entries.begin() + v * t);
    h.index_crc32c = Crc32c(entries.data(), entries.size() * sizeof(BrickEntry));
    h.header_crc32c = Crc32c(&h, offsetof(StoreHeader, header_crc32c));
    std::vector<char> b = bytes;
    std::memcpy(b.data(), &h, sizeof h);
    std::memcpy(b.data() + h.index_offset, entries.data(), entries.size() * sizeof(BrickEntry));
    WriteBytes(bad, b);
    std::unique_ptr<StoreReader> r;
    const Status s = StoreReader::Open(bad, &r);
    EXPECT_FALSE(s.ok());
    EXPECT_NE(s.message().find("brick (level 0"), std::string::npos) << s.message();
  }
  std::remove(path.c_str());
  std::remove(bad.c_str());
}

// A volume of `dtype` whose voxels x < 16 are all 7: bricks there are constant entries.
class HalfFlat : public SlabSource {
 public:
  HalfFlat(DType dtype, uint32_t x, uint32_t y, uint32_t z) {
    info_.dtype = dtype;
    info_.dims[0] = x; info_.dims[1] = y; info_.dims[2] = z;
  }
  const VolumeInfo& info() const override { return info_; }
  Status ReadSlices(uint32_t z0, uint32_t n, void* dst) override {
    size_t i = 0;
    for (uint32_t k = 0; k < n; ++k)
      for (uint32_t y = 0; y < info_.dims[1]; ++y)
        for (uint32_t x = 0; x < info_.dims[0]; ++x, ++i) {
          const uint32_t v = x < 16 ? 7 : (x + 2 * y + 3 * (z0 + k)) % 200 + 10;
          StoreVoxel(info_.dtype, dst, i, v);
        }
    return Status::Ok();
  }
  VolumeInfo info_;
};

// The reader opened a store whose constant entry held NaN, an infinity or a value outside its
// integer dtype (FillConstant's conversion of it is undefined behaviour), a payload extent or
// CRC, or unknown flag bits: a brick store serves stores it did not write. Each is now refused
// at open, naming the brick; the writer's own stores, and other values of the dtype (with the
// range to match), open. So are a range that is reversed or NaN, a value outside the range and
// the subtree-constant flag on a range that is not one value.
TEST(Store, ConstantEntriesMustBeWhatTheWriterWrites) {
  const std::string path = TempPath("const.gvx"), bad = TempPath("const_bad.gvx");
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const float inf = std::numeric_limits<float>::infinity();
  struct Case {
    DType dtype;
    const char* what;
    std::function<void(BrickEntry*)> change;
    const char* error;  // nullptr: the store opens
  };
  const Case cases[] = {
      {DType::kUInt16, "unchanged", [](BrickEntry*) {}, nullptr},
      {DType::kUInt16, "value 0", [](BrickEntry* e) { e->value = e->min = e->max = 0; }, nullptr},
      {DType::kUInt16, "value 65535", [](BrickEntry* e) { e->value = e->min = e->max = 65535; }, nullptr},
      {DType::kUInt16, "value NaN", [&](BrickEntry* e) { e->value = nan; },
       "is constant with value nan, which is not a uint16 value"},
      {DType::kUInt16, "value inf", [&](BrickEntry* e) { e->value = -inf; },
       "is constant with value -inf, which is not a uint16 value"},
      {DType::kUInt16, "value 65536", [](BrickEntry* e) { e->value = 65536; },
       "is constant with value 65536, which is not a uint16 value"},
      {DType::kUInt16, "value -1", [](BrickEntry* e) { e->value = -1; },
       "is constant with value -1, which is not a uint16 value"},
      {DType::kUInt16, "value 7.5", [](BrickEntry* e) { e->value = 7.5f; },
       "is constant with value 7.5, which is not a uint16 value"},
      {DType::kUInt8, "value 255", [](BrickEntry* e) { e->value = e->min = e->max = 255; }, nullptr},
      {DType::kUInt8, "value 256", [](BrickEntry* e) { e->value = 256; },
       "is constant with value 256, which is not a uint8 value"},
      {DType::kInt16, "value -32768", [](BrickEntry* e) { e->value = e->min = e->max = -32768; }, nullptr},
      {DType::kInt16, "value -32769", [](BrickEntry* e) { e->value = -32769; },
       "is constant with value -32769, which is not a int16 value"},
      {DType::kFloat32, "value 1e30", [](BrickEntry* e) { e->value = e->min = e->max = 1e30f; }, nullptr},
      {DType::kFloat32, "value NaN", [&](BrickEntry* e) { e->value = nan; },
       "is constant with value nan, which is not a float32 value"},
      {DType::kFloat32, "value inf", [&](BrickEntry* e) { e->value = inf; },
       "is constant with value inf, which is not a float32 value"},
      {DType::kUInt16, "offset", [](BrickEntry* e) { e->offset = 4096; },
       "is constant but has a payload offset, size, CRC or codec"},
      {DType::kUInt16, "stored_bytes", [](BrickEntry* e) { e->stored_bytes = 100; },
       "is constant but has a payload offset, size, CRC or codec"},
      {DType::kUInt16, "crc32c", [](BrickEntry* e) { e->crc32c = 1; },
       "is constant but has a payload offset, size, CRC or codec"},
      {DType::kUInt16, "codec", [](BrickEntry* e) { e->codec = uint8_t(Codec::kZstd); },
       "is constant but has a payload offset, size, CRC or codec"},
      {DType::kUInt16, "flag bit 2", [](BrickEntry* e) { e->flags |= 4; },
       "has unknown flag bits (flags 7, corrupt store)"},
      // The range and flags the renderers skip and stop refining by (EntryProblem).
      {DType::kUInt16, "range reversed", [](BrickEntry* e) { e->min = 9; },
       "has range [9, 7], not finite with min <= max"},
      {DType::kFloat32, "range NaN", [&](BrickEntry* e) { e->max = nan; },
       "has range [7, nan], not finite with min <= max"},
      {DType::kUInt16, "value outside the range", [](BrickEntry* e) { e->value = 5; },
       "is constant with value 5 outside its range"},
      {DType::kUInt16, "subtree-constant, range wide", [](BrickEntry* e) { e->max = 9; },
       "is marked subtree-constant but is not constant with min == max"},
  };
  for (const Case& c : cases) {
    HalfFlat src(c.dtype, 40, 24, 20);
    PrefilterOptions opt;
    opt.brick_size = 8;
    ASSERT_TRUE(Prefilter(src, path, opt, nullptr).ok()) << c.what;
    std::unique_ptr<StoreReader> good;
    ASSERT_TRUE(StoreReader::Open(path, &good).ok()) << c.what;
    std::ifstream f(path, std::ios::binary);
    std::vector<char> bytes((std::istreambuf_iterator<char>(f)), {});
    StoreHeader h = good->header();
    std::vector<BrickEntry> entries = good->entries();
    const uint64_t n0 = good->pyramid().levels[0].count(), t = good->pyramid().total_bricks;
    // Level-0 brick (0, 0, 0): x 0 to 8 with its apron, all 7. What the writer wrote there.
    BrickEntry& e = entries[0];
    ASSERT_EQ(e.flags & kConstant, kConstant) << c.what;
    EXPECT_EQ(e.value, 7.0f);
    EXPECT_EQ(e.offset, 0u);
    EXPECT_EQ(e.stored_bytes, 0u);
    EXPECT_EQ(e.crc32c, 0u);
    EXPECT_EQ(e.codec, 0u);
    c.change(&e);
    ASSERT_EQ(good->variants(), kVariantsWithExtremes);
    for (uint32_t v = 1; v < good->variants(); ++v)  // the level-0 copies, as the writer keeps
      std::copy(entries.begin(), entries.begin() + n0, entries.begin() + v * t);
    h.index_crc32c = Crc32c(entries.data(), entries.size() * sizeof(BrickEntry));
    h.header_crc32c = Crc32c(&h, offsetof(StoreHeader, header_crc32c));
    std::memcpy(bytes.data(), &h, sizeof h);
    std::memcpy(bytes.data() + h.index_offset, entries.data(), entries.size() * sizeof(BrickEntry));
    WriteBytes(bad, bytes);
    std::unique_ptr<StoreReader> r;
    const Status s = StoreReader::Open(bad, &r);
    if (!c.error) {
      EXPECT_TRUE(s.ok()) << c.what << ": " << s.message();
      continue;
    }
    EXPECT_FALSE(s.ok()) << c.what;
    EXPECT_EQ(s.message(), bad + ": brick (level 0, 0, 0, 0) " + c.error +
                               (std::string(c.error).find("corrupt") == std::string::npos
                                    ? " (corrupt store)" : ""))
        << c.what;
  }
  std::remove(path.c_str());
  std::remove(bad.c_str());
}

class Failing : public Ramp {
 public:
  using Ramp::Ramp;
  Status ReadSlices(uint32_t z0, uint32_t n, void* dst) override {
    if (z0 + n > 10) return Status::Error("disk on fire");
    return Ramp::ReadSlices(z0, n, dst);
  }
};

TEST(Store, FailedRunLeavesNothingBehind) {
  Failing src(16, 16, 30);
  std::string dir = ::testing::TempDir() + "/gvx_fail_" + std::to_string(getpid());
  ASSERT_EQ(system(("mkdir -p " + dir).c_str()), 0);
  std::string path = dir + "/out.gvx";
  PrefilterOptions opt;
  opt.brick_size = 4;
  Status s = Prefilter(src, path, opt, nullptr);
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.message().find("disk on fire"), std::string::npos);
  // The folder is empty: no store, no temporary file.
  EXPECT_EQ(system(("test -z \"$(ls -A " + dir + ")\"").c_str()), 0);
  system(("rm -rf " + dir).c_str());
}

// A FIFO under a store's name (a brick store stats the name, then opens it) is refused at
// once: opening it for reading used to wait for a writer for ever.
TEST(Store, AFifoIsRefusedWithoutBlocking) {
  const std::string path = ::testing::TempDir() + "/gvx_fifo_" + std::to_string(getpid()) + ".gvx";
  ASSERT_EQ(mkfifo(path.c_str(), 0600), 0);
  auto opening = std::async(std::launch::async, [&] {
    std::unique_ptr<StoreReader> r;
    return StoreReader::Open(path, &r);
  });
  const bool returned = opening.wait_for(std::chrono::seconds(5)) == std::future_status::ready;
  if (!returned) close(open(path.c_str(), O_WRONLY | O_NONBLOCK));  // a writer unblocks it
  EXPECT_TRUE(returned) << "StoreReader::Open blocked on a FIFO";
  Status s = opening.get();
  EXPECT_FALSE(s.ok());
  if (returned) {
    EXPECT_NE(s.message().find("not a regular file"), std::string::npos) << s.message();
  }
  std::remove(path.c_str());
}

// A write that the file system refuses (a full disk; here the file-size limit with its signal
// ignored) fails the run with the output's name and the cause, and leaves the folder empty.
// The message used to name the temporary (".out.gvx.tmp-PID"), which is gone by then.
TEST(Store, FailedWriteNamesTheOutputAndTheCause) {
  const std::string dir = ::testing::TempDir() + "/gvx_efbig_" + std::to_string(getpid());
  ASSERT_EQ(system(("rm -rf " + dir + " && mkdir -p " + dir).c_str()), 0);
  const std::string path = dir + "/out.gvx";
  const pid_t pid = fork();
  ASSERT_GE(pid, 0);
  if (pid == 0) {
    struct rlimit lim = {256 << 10, 256 << 10};
    if (setrlimit(RLIMIT_FSIZE, &lim) != 0) _exit(3);
    signal(SIGXFSZ, SIG_IGN);
    Ramp src(64, 64, 64);
    PrefilterOptions opt;
    opt.brick_size = 8;
    const Status s = Prefilter(src, path, opt, nullptr);
    if (s.ok()) _exit(4);
    std::fprintf(stderr, "%s\n", s.message().c_str());
    const std::string want = path + ": write failed: " + std::strerror(EFBIG);
    _exit(s.message().find(want) == 0 ? 0 : 5);
  }
  int status = 0;
  ASSERT_EQ(waitpid(pid, &status, 0), pid);
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << status;
  EXPECT_EQ(system(("test -z \"$(ls -A " + dir + ")\"").c_str()), 0);
  system(("rm -rf " + dir).c_str());
}

}  // namespace
}  // namespace gvx
