// The CUDA atlas's texel shift (sampler.h): how many bits a volume's range leaves, and that a
// shifted texel scaled back by 2^-shift is the stored texel exactly.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdint>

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

}  // namespace
}  // namespace gvx
