// The CUDA atlas's texel shift (sampler.h): how many bits a volume's range leaves, and that a
// shifted texel scaled back by 2^-shift is the stored texel exactly. The gradient's central
// differences (CentralDifferencesOf, both devices) against six taps of the software filter.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdint>
#include <random>
#include <vector>

#include "server/core/sampler.h"

namespace gvx {
namespace {

TEST(TexelShift, UsesWhatTheFormatsRangeLeaves) {
  EXPECT_EQ(TexelShift(PoolFormat::kU16, 4095), 4u);   // a 12-bit CT
  EXPECT_EQ(TexelShift(PoolFormat::kU16, 2640), 4u);
  EXPECT_EQ(TexelShift(PoolFormat::kU16, 4096), 3u);
  EXPECT_EQ(TexelShift(PoolFormat::kU16, 65535), 0u);  // the whole range: nothing to gain
  EXPECT_EQ(TexelShift(PoolFormat::kU16, 1), 15u);
  EXPECT_EQ(TexelShift(PoolFormat::kI16, 3071), 3u);   // signed CT in HU
  EXPECT_EQ(TexelShift(PoolFormat::kI16, 32767), 0u);
  EXPECT_EQ(TexelShift(PoolFormat::kU8, 40), 2u);
  EXPECT_EQ(TexelShift(PoolFormat::kF32, 0.5), 0u);    // float texels are filtered as floats
  EXPECT_EQ(TexelShift(PoolFormat::kU16, 0), 0u);      // range unknown
}

template <typename T>
void ExpectRoundTrip(PoolFormat format, double max_abs, double lo) {
  const uint32_t s = TexelShift(format, max_abs);
  const float scale = std::ldexp(1.0f, -int(s));
  for (double v = lo; v <= max_abs; v += 1) {
    const T t = ShiftTexel(T(v), s);
    EXPECT_EQ(float(t) * scale, float(v)) << "value " << v << ", shift " << s;
  }
}

TEST(TexelShift, ScalesBackExactly) {
  ExpectRoundTrip<uint16_t>(PoolFormat::kU16, 2640, 0);
  ExpectRoundTrip<uint16_t>(PoolFormat::kU16, 65535, 0);
  ExpectRoundTrip<int16_t>(PoolFormat::kI16, 3071, -3071);
  ExpectRoundTrip<uint8_t>(PoolFormat::kU8, 40, 0);
}

TEST(TexelShift, SaturatesBeyondTheRecordedRange) {
  // A value the store's range did not cover stays the largest the format holds.
  EXPECT_EQ(ShiftTexel<uint16_t>(5000, 4), 65535);
  EXPECT_EQ(ShiftTexel<int16_t>(-5000, 3), -32767);
  EXPECT_EQ(ShiftTexel<int16_t>(5000, 3), 32767);
  EXPECT_EQ(ShiftTexel<uint8_t>(200, 2), 255);
  EXPECT_EQ(ShiftTexel<int16_t>(-32768, 0), -32768);  // no shift: as stored
}

// CentralDifferences fetches the 3x3x3 texels around a point once; it must equal the six taps
// tap(+0.5) - tap(-0.5) of the software filter along each axis, to float rounding, anywhere in
// the slot (the taps' cells change where the point crosses a texel centre or a cell boundary).
TEST(CentralDifferences, EqualsSixTapsOfTheFilter) {
  const uint32_t S = 10;
  std::mt19937 rng(7);
  std::vector<uint16_t> texels(S * S * S);
  for (uint16_t& t : texels) t = uint16_t(rng() % 4096);
  BrickPoolView pool{};
  pool.host = texels.data();
  pool.side = S;
  pool.format = PoolFormat::kU16;
  std::uniform_real_distribution<float> u(1.0f, float(S) - 1.0f);  // taps stay inside the slot
  for (int i = 0; i < 20000; ++i) {
    // Half the points on the 1/512 grid, where the 8-bit weights round.
    float c[3];
    for (float& x : c) x = i % 2 ? std::floor(u(rng) * 512.0f) / 512.0f : u(rng);
    const Vec3 g = CentralDifferences(pool, 0, c[0], c[1], c[2]);
    auto tap = [&](float dx, float dy, float dz) { return SampleAtlas(pool, 0, c[0] + dx, c[1] + dy, c[2] + dz); };
    const float want[3] = {tap(0.5f, 0, 0) - tap(-0.5f, 0, 0), tap(0, 0.5f, 0) - tap(0, -0.5f, 0),
                           tap(0, 0, 0.5f) - tap(0, 0, -0.5f)};
    const float got[3] = {g.x, g.y, g.z};
    for (int a = 0; a < 3; ++a)
      ASSERT_NEAR(got[a], want[a], 2e-6f) << "axis " << a << " at " << c[0] << ", " << c[1] << ", " << c[2];
  }
}

}  // namespace
}  // namespace gvx
