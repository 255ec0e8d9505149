// Pre-filter properties checked against brute force: level-0 round trip is exact, every mip
// level equals a direct reduction of the level below (mean, and the max and min pyramids of a
// store with extremes), every stored apron voxel equals the (clamped) neighbour voxel it copies,
// ranges bound the subtree within each pyramid, constant bricks are elided, level 0 is shared.
#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <random>
#include <vector>

#include "brickstore/core/prefilter.h"
#include "brickstore/core/store_reader.h"

namespace gvx {
namespace {

// A random int16 volume with a constant block (to produce constant bricks) and negatives.
class RandomSource : public SlabSource {
 public:
  RandomSource(uint32_t x, uint32_t y, uint32_t z, uint32_t seed) {
    info_.dtype = DType::kInt16;
    info_.dims[0] = x; info_.dims[1] = y; info_.dims[2] = z;
    data_.resize(size_t(x) * y * z);
    std::mt19937 rng(seed);
    std::uniform_int_distribution<int> d(-1200, 3000);
    for (size_t i = 0; i < data_.size(); ++i) {
      size_t xi = i % x, yi = (i / x) % y, zi = i / (size_t(x) * y);
      data_[i] = (xi < x / 2 && yi < y / 2 && zi < z / 2) ? int16_t(-1000) : int16_t(d(rng));
    }
  }
  const VolumeInfo& info() const override { return info_; }
  Status ReadSlices(uint32_t z0, uint32_t n, void* dst) override {
    const size_t s = size_t(info_.dims[0]) * info_.dims[1];
    std::copy(data_.begin() + z0 * s, data_.begin() + (z0 + n) * s, static_cast<int16_t*>(dst));
    return Status::Ok();
  }
  VolumeInfo info_;
  std::vector<int16_t> data_;
};

struct Vol {
  uint32_t d[3];
  std::vector<int16_t> v;
  int16_t at(int64_t x, int64_t y, int64_t z) const {
    x = std::clamp<int64_t>(x, 0, d[0] - 1);
    y = std::clamp<int64_t>(y, 0, d[1] - 1);
    z = std::clamp<int64_t>(z, 0, d[2] - 1);
    return v[(size_t(z) * d[1] + y) * d[0] + x];
  }
};

enum class Op { kMean, kMax, kMin };

Vol Reduce(const Vol& a, Op op = Op::kMean) {
  Vol b;
  for (int k = 0; k < 3; ++k) b.d[k] = (a.d[k] + 1) / 2;
  b.v.resize(size_t(b.d[0]) * b.d[1] * b.d[2]);
  for (uint32_t z = 0; z < b.d[2]; ++z)
    for (uint32_t y = 0; y < b.d[1]; ++y)
      for (uint32_t x = 0; x < b.d[0]; ++x) {
        double s = 0;
        int n = 0;
        int16_t mx = -32768, mn = 32767;
        for (uint32_t dz = 0; dz < 2; ++dz)
          for (uint32_t dy = 0; dy < 2; ++dy)
            for (uint32_t dx = 0; dx < 2; ++dx) {
              uint32_t xx = 2 * x + dx, yy = 2 * y + dy, zz = 2 * z + dz;
              if (xx < a.d[0] && yy < a.d[1] && zz < a.d[2]) {
                const int16_t v = a.v[(size_t(zz) * a.d[1] + yy) * a.d[0] + xx];
                s += v;
                mx = std::max(mx, v);
                mn = std::min(mn, v);
                ++n;
              }
            }
        double m = s / n;
        int16_t& out = b.v[(size_t(z) * b.d[1] + y) * b.d[0] + x];
        switch (op) {
          case Op::kMean:
            out = int16_t(m >= 0 ? std::floor(m + 0.5) : -std::floor(-m + 0.5));
            break;
          case Op::kMax: out = mx; break;
          case Op::kMin: out = mn; break;
        }
      }
  return b;
}

// Every brick of pyramid `v` against brute force; `stats` (mean only) checks the counts.
void CheckPyramid(const StoreReader& store, const RandomSource& src, BrickVariant v,
                  const PrefilterStats* stats) {
  const StoreReader* r = &store;
  const uint32_t x = src.info_.dims[0], y = src.info_.dims[1], z = src.info_.dims[2];
  const Op op = v == BrickVariant::kMean  ? Op::kMean
                : v == BrickVariant::kMax ? Op::kMax
                                          : Op::kMin;
  const PyramidGeometry& p = r->pyramid();
  const int64_t N = p.brick_size, A = p.apron, S = p.stored_side();
  Vol level{{x, y, z}, src.data_};
  std::vector<int16_t> buf(p.stored_voxels());
  uint64_t constant = 0;
  std::vector<float> lo(p.total_bricks), hi(p.total_bricks);
  for (uint32_t l = 0; l < p.num_levels; ++l) {
    const LevelGeometry& g = p.levels[l];
    for (int k = 0; k < 3; ++k) ASSERT_EQ(g.dims[k], level.d[k]);
    for (uint32_t bz = 0; bz < g.bricks[2]; ++bz)
      for (uint32_t by = 0; by < g.bricks[1]; ++by)
        for (uint32_t bx = 0; bx < g.bricks[0]; ++bx) {
          BrickKey key{l, bx, by, bz, v};
          ASSERT_TRUE(r->ReadBrick(key, buf.data()).ok());
          const BrickEntry& e = r->entry(key);
          if (e.flags & kConstant) ++constant;
          int16_t mn = 32767, mx = -32768;
          bool same = true;
          for (int64_t k = 0; k < S; ++k)
            for (int64_t j = 0; j < S; ++j)
              for (int64_t i = 0; i < S; ++i) {
                int16_t want = level.at(bx * N - A + i, by * N - A + j, bz * N - A + k);
                int16_t got = buf[size_t((k * S + j) * S + i)];
                ASSERT_EQ(got, want) << VariantName(v) << " level " << l << " brick " << bx
                                     << "," << by << "," << bz << " voxel " << i << "," << j
                                     << "," << k;
                mn = std::min(mn, got);
                mx = std::max(mx, got);
                same = same && got == buf[0];
              }
          EXPECT_EQ(bool(e.flags & kConstant), same);
          // The range covers this brick's voxels, aprons included (and, checked below, its
          // children's); at level 0, where there are no children, it is exactly theirs.
          EXPECT_LE(e.min, mn);
          EXPECT_GE(e.max, mx);
          if (l == 0) {
            EXPECT_EQ(e.min, mn);
            EXPECT_EQ(e.max, mx);
          }
          lo[p.IndexOf(key)] = mn;
          hi[p.IndexOf(key)] = mx;
        }
    level = Reduce(level, op);
  }
  // Ranges are exactly own-range united with the children's ranges.
  for (uint32_t l = 1; l < p.num_levels; ++l) {
    const LevelGeometry& g = p.levels[l];
    const LevelGeometry& c = p.levels[l - 1];
    for (uint32_t bz = 0; bz < g.bricks[2]; ++bz)
      for (uint32_t by = 0; by < g.bricks[1]; ++by)
        for (uint32_t bx = 0; bx < g.bricks[0]; ++bx) {
          uint64_t i = p.IndexOf({l, bx, by, bz});
          for (uint32_t d = 0; d < 8; ++d) {
            uint32_t cx = 2 * bx + (d & 1), cy = 2 * by + ((d >> 1) & 1), cz = 2 * bz + (d >> 2);
            if (cx < c.bricks[0] && cy < c.bricks[1] && cz < c.bricks[2]) {
              const BrickEntry& ce = r->entry(BrickKey{l - 1, cx, cy, cz, v});
              lo[i] = std::min(lo[i], float(ce.min));
              hi[i] = std::max(hi[i], float(ce.max));
            }
          }
          const BrickEntry& e = r->entry(BrickKey{l, bx, by, bz, v});
          EXPECT_EQ(e.min, lo[i]);
          EXPECT_EQ(e.max, hi[i]);
          EXPECT_EQ(bool(e.flags & kSubtreeConstant), e.min == e.max);
        }
  }
  EXPECT_GT(constant, 0u);
  if (stats) {
    EXPECT_EQ(constant, stats->constant_bricks);
  }
  EXPECT_EQ(r->info().value_min, -1200);
}

void CheckStore(uint32_t x, uint32_t y, uint32_t z, uint32_t brick, Codec codec,
                bool extremes = true) {
  RandomSource src(x, y, z, 7 + x);
  std::string path = ::testing::TempDir() + "/gvx_pf_" + std::to_string(getpid()) + ".gvx";
  PrefilterOptions opt;
  opt.brick_size = brick;
  opt.codec = codec;
  opt.extremes = extremes;
  PrefilterStats stats;
  Status s = Prefilter(src, path, opt, &stats);
  ASSERT_TRUE(s.ok()) << s.message();
  std::unique_ptr<StoreReader> r;
  ASSERT_TRUE(StoreReader::Open(path, &r).ok());
  const PyramidGeometry& p = r->pyramid();
  ASSERT_EQ(r->variants(), extremes ? 3u : 1u);
  EXPECT_EQ(r->header().version, extremes ? 2u : 1u);
  EXPECT_EQ(r->header().index_count, p.total_bricks * r->variants());
  EXPECT_EQ(stats.variants, r->variants());
  for (uint32_t v = 0; v < r->variants(); ++v)
    CheckPyramid(*r, src, BrickVariant(v), v == 0 ? &stats : nullptr);
  if (extremes) {
    // Level 0 is one set of bricks: the same entries (payload offsets included) in every
    // variant. The extremes' own bricks are counted in the stats.
    for (uint32_t v = 1; v < 3; ++v)
      for (uint64_t i = 0; i < p.levels[0].count(); ++i)
        EXPECT_EQ(
            std::memcmp(&r->entry(i), &r->entry(v * p.total_bricks + i), sizeof(BrickEntry)), 0);
    uint64_t constant = 0, bytes = 0;
    for (uint32_t v = 1; v < 3; ++v)
      for (uint64_t i = p.levels[0].count(); i < p.total_bricks; ++i) {
        const BrickEntry& e = r->entry(v * p.total_bricks + i);
        if (e.flags & kConstant) ++constant;
        else bytes += e.stored_bytes;
      }
    EXPECT_EQ(stats.extreme_bricks, 2 * (p.total_bricks - p.levels[0].count()));
    EXPECT_EQ(stats.extreme_constant_bricks, constant);
    EXPECT_EQ(stats.extreme_stored_bytes, bytes);
  } else {
    EXPECT_EQ(stats.extreme_bricks, 0u);
    // A version-1 header: the variants field is reserved zero there.
    EXPECT_EQ(r->header().variants, 0u);
  }
  std::remove(path.c_str());
}

TEST(Prefilter, OddDimsSmallBricks) { CheckStore(37, 29, 21, 4, Codec::kNone); }
TEST(Prefilter, NonCubicLz4) { CheckStore(70, 33, 45, 8, Codec::kLz4); }
TEST(Prefilter, Zstd) { CheckStore(64, 64, 64, 16, Codec::kZstd); }
TEST(Prefilter, NoExtremesWritesVersionOne) { CheckStore(37, 29, 21, 4, Codec::kNone, false); }

// Geometry the render core cannot invert is refused before the output is created, whatever
// the source (the readers check it too, naming the file).
TEST(Prefilter, SingularGeometryIsRefusedAndWritesNothing) {
  const std::string path = ::testing::TempDir() + "/gvx_singular_" + std::to_string(getpid()) + ".gvx";
  struct Case {
    const char* what;
    int index;  // patient_matrix entry to change
    double value;
    const char* message;
  };
  for (const Case& c : {Case{"zero spacing along j", 5, 0.0, "voxel axis j has zero length"},
                        Case{"axes in one plane", 2, 1.0, "lie in one plane"},
                        Case{"a NaN", 3, NAN, "non-finite"}}) {
    RandomSource src(12, 10, 8, 1);
    if (c.index == 2) {  // the k axis along i: (1, 0, 0) in both columns
      src.info_.patient_matrix[10] = 0;
    }
    src.info_.patient_matrix[c.index] = c.value;
    PrefilterOptions opt;
    opt.brick_size = 4;
    const Status s = Prefilter(src, path, opt, nullptr);
    EXPECT_FALSE(s.ok()) << c.what;
    EXPECT_NE(s.message().find(c.message), std::string::npos) << c.what << ": " << s.message();
    EXPECT_NE(access(path.c_str(), F_OK), 0) << c.what << ": an output was written";
  }
}

}  // namespace
}  // namespace gvx
