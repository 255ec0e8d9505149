// Unit tests of the store format pieces: CRC-32C, pyramid arithmetic, writer/reader round trip,
// corruption and truncation detection, atomic commit.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cstdio>
#include <fstream>
#include <string>
#include <vector>

#include "brickstore/core/crc32c.h"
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

}  // namespace
}  // namespace gvx
