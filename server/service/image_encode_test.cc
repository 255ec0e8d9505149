// Tests of the JPEG encoder's strips: an image encoded in strips joined by restart markers must
// be one standard baseline JPEG that libjpeg-turbo decodes (warnings are errors here) to exactly
// the pixels of a one-strip encode with the same settings, for odd sizes too; and the markers
// (DRI, RST0..7 in turn, SOF height) must be where the format puts them.
#include "server/service/image_encode.h"

#include <gtest/gtest.h>
#include <turbojpeg.h>

#include <cmath>
#include <cstring>
#include <vector>

#include "brickstore/core/thread_pool.h"

namespace gvx {
namespace {

// A frame with what renders have: a black background, smooth shading, fine noise and hard
// edges, so every block carries real coefficients. Deterministic.
std::vector<uint32_t> TestImage(uint32_t w, uint32_t h) {
  std::vector<uint32_t> px(size_t(w) * h);
  uint32_t state = 12345;
  for (uint32_t y = 0; y < h; ++y)
    for (uint32_t x = 0; x < w; ++x) {
      state = state * 1664525u + 1013904223u;
      const double u = (x + 0.5) / w - 0.5, v = (y + 0.5) / h - 0.5;
      const double r2 = u * u + v * v;
      uint32_t c = 0xFF000000u;
      if (r2 < 0.16) {
        const int noise = int(state >> 28) - 8;
        const int r = std::clamp(int(255 * (0.5 + u)) + noise, 0, 255);
        const int g = std::clamp(int(255 * (0.5 + v)) - noise, 0, 255);
        const int b = ((x / 7 + y / 5) % 2) ? 230 : 20;  // hard edges
        c |= uint32_t(r) | uint32_t(g) << 8 | uint32_t(b) << 16;
      }
      px[size_t(y) * w + x] = c;
    }
  return px;
}

struct Decoded {
  int w = 0, h = 0, subsamp = -1;
  std::vector<unsigned char> rgb;
};

// Decodes with libjpeg-turbo; a corrupt-data warning (a bad or missing RST) fails it.
bool Decode(const std::string& jpeg, Decoded* d, std::string* err) {
  tjhandle tj = tjInitDecompress();
  const auto* src = reinterpret_cast<const unsigned char*>(jpeg.data());
  int cs = 0;
  bool ok = tjDecompressHeader3(tj, src, jpeg.size(), &d->w, &d->h, &d->subsamp, &cs) == 0;
  if (ok) {
    d->rgb.resize(size_t(d->w) * d->h * 3);
    ok = tjDecompress2(tj, src, jpeg.size(), d->rgb.data(), d->w, 0, d->h, TJPF_RGB,
                       TJFLAG_STOPONWARNING) == 0;
  }
  if (!ok) *err = tjGetErrorStr2(tj);
  tjDestroy(tj);
  return ok;
}

// Marker layout of a baseline JPEG: the restart interval (0: none), the SOF size, the RSTn
// markers in the entropy-coded data, in order.
struct Markers {
  int dri = 0, sof_w = 0, sof_h = 0;
  std::vector<int> rst;
  bool eoi_last = false;
};
Markers Scan(const std::string& s) {
  Markers m;
  const auto* b = reinterpret_cast<const unsigned char*>(s.data());
  size_t p = 2;
  while (p + 4 <= s.size() && b[p] == 0xFF) {
    const int mk = b[p + 1];
    const size_t len = (size_t(b[p + 2]) << 8) | b[p + 3];
    if (mk == 0xC0) {
      m.sof_h = (b[p + 5] << 8) | b[p + 6];
      m.sof_w = (b[p + 7] << 8) | b[p + 8];
    }
    if (mk == 0xDD) m.dri = (b[p + 4] << 8) | b[p + 5];
    p += 2 + len;
    if (mk == 0xDA) break;
  }
  for (; p + 1 < s.size(); ++p) {
    if (b[p] != 0xFF) continue;
    const int nx = b[p + 1];
    if (nx >= 0xD0 && nx <= 0xD7) m.rst.push_back(nx - 0xD0);
    if (nx == 0xD9) m.eoi_last = p + 2 == s.size();
    ++p;  // FF 00 is a stuffed data byte; skip the byte after every FF
  }
  return m;
}

void ExpectSamePixels(uint32_t w, uint32_t h, int strips, ThreadPool* pool, int quality = 80) {
  SCOPED_TRACE(::testing::Message() << w << "x" << h << " strips " << strips << " q" << quality);
  const std::vector<uint32_t> img = TestImage(w, h);
  std::string one, many;
  ASSERT_TRUE(EncodeJpegStrips(img.data(), w, h, quality, 1, pool, &one).ok());
  ASSERT_TRUE(EncodeJpegStrips(img.data(), w, h, quality, strips, pool, &many).ok());
  Decoded a, b;
  std::string err;
  ASSERT_TRUE(Decode(one, &a, &err)) << err;
  ASSERT_TRUE(Decode(many, &b, &err)) << err;
  EXPECT_EQ(a.w, int(w));
  EXPECT_EQ(a.h, int(h));
  EXPECT_EQ(b.w, int(w));
  EXPECT_EQ(b.h, int(h));
  EXPECT_EQ(b.subsamp, TJSAMP_420);
  ASSERT_EQ(a.rgb.size(), b.rgb.size());
  EXPECT_TRUE(a.rgb == b.rgb) << "strip-joined JPEG decodes to other pixels";
  // And both are the input, in its channel order and orientation: the decoded pixels are far
  // closer to it than to the input with red and blue swapped or upside down (4:2:0 chroma
  // blurs the test image's hard blue edges, so an absolute PSNR says little here), and red and
  // green, smooth in the test image, are within 25 dB from quality 50.
  ASSERT_EQ(a.rgb.size(), size_t(w) * h * 3);
  double straight = 0, swapped = 0, flipped = 0, rg = 0;
  for (uint32_t y = 0; y < h; ++y)
    for (uint32_t x = 0; x < w; ++x) {
      const size_t i = size_t(y) * w + x, f = size_t(h - 1 - y) * w + x;
      for (int c = 0; c < 3; ++c) {
        const double got = a.rgb[3 * i + c];
        const double d = got - double((img[i] >> (8 * c)) & 0xFF);
        const double e = got - double((img[i] >> (8 * (2 - c))) & 0xFF);
        const double g = got - double((img[f] >> (8 * c)) & 0xFF);
        straight += d * d;
        swapped += e * e;
        flipped += g * g;
        if (c < 2) rg += d * d;
      }
    }
  if (w >= 16 && h >= 16) {
    EXPECT_LT(straight, 0.5 * swapped);
    EXPECT_LT(straight, 0.5 * flipped);
    const double rg_mse = rg / (2.0 * w * h);
    if (quality >= 50) EXPECT_GE(10 * std::log10(255.0 * 255.0 / std::max(rg_mse, 1e-9)), 25.0);
  }

  const Markers mo = Scan(one), mm = Scan(many);
  EXPECT_EQ(mo.dri, 0);
  EXPECT_TRUE(mo.rst.empty());
  EXPECT_EQ(mm.sof_w, int(w));
  EXPECT_EQ(mm.sof_h, int(h));
  EXPECT_TRUE(mm.eoi_last);
  // Expected strips: whole MCU rows, the last one possibly shorter.
  const int mcu_rows = int((h + 15) / 16), mcu_cols = int((w + 15) / 16);
  const int want = std::clamp(strips, 1, mcu_rows);
  const int rows = (mcu_rows + want - 1) / want;
  const int n = (mcu_rows + rows - 1) / rows;
  if (n <= 1) {
    EXPECT_EQ(mm.dri, 0);
    EXPECT_TRUE(mm.rst.empty());
    EXPECT_EQ(one, many);  // one strip is the plain encode, byte for byte
    return;
  }
  EXPECT_EQ(mm.dri, rows * mcu_cols);
  ASSERT_EQ(int(mm.rst.size()), n - 1);
  for (int k = 0; k < n - 1; ++k) EXPECT_EQ(mm.rst[k], k % 8);
}

TEST(ImageEncode, StripsDecodeToTheSamePixelsAt1080p) {
  ThreadPool pool(3);
  for (int strips : {2, 3, 8, 9, 17, 31, 68, 1000}) ExpectSamePixels(1920, 1080, strips, &pool);
}

TEST(ImageEncode, OddSizes) {
  ThreadPool pool(2);
  // Widths and heights that are not multiples of the 16x16 MCU; a last strip of 1..15 rows.
  const uint32_t sizes[][2] = {{1921, 1079}, {1023, 769}, {17, 33}, {33, 17}, {100, 49},
                               {5, 31},      {31, 5},     {1, 1},   {1, 40},  {40, 1},
                               {16, 16},     {16, 32},    {15, 17}, {4097, 18}};
  for (auto& s : sizes)
    for (int strips : {2, 3, 4, 7}) ExpectSamePixels(s[0], s[1], strips, &pool);
}

TEST(ImageEncode, QualitiesAndOneThread) {
  ThreadPool one_thread(1);
  for (int q : {1, 50, 95, 100}) ExpectSamePixels(640, 360, 5, &one_thread, q);
}

TEST(ImageEncode, DefaultEncoderMatchesOneStrip) {
  const uint32_t w = 1920, h = 1080;
  const std::vector<uint32_t> img = TestImage(w, h);
  std::string one, def;
  ASSERT_TRUE(EncodeJpegStrips(img.data(), w, h, 80, 1, nullptr, &one).ok());
  ASSERT_TRUE(EncodeJpeg(img.data(), w, h, 80, &def).ok());
  Decoded a, b;
  std::string err;
  ASSERT_TRUE(Decode(one, &a, &err)) << err;
  ASSERT_TRUE(Decode(def, &b, &err)) << err;
  EXPECT_TRUE(a.rgb == b.rgb);
}

TEST(ImageEncode, StripPolicy) {
  EXPECT_EQ(JpegStripsFor(1920, 1080, 1), 1);     // one thread: a plain encode
  EXPECT_EQ(JpegStripsFor(240, 135, 16), 1);      // small CPU-node frames
  EXPECT_EQ(JpegStripsFor(1920, 1080, 2), 8);     // a few strips per thread
  EXPECT_EQ(JpegStripsFor(1920, 1080, 16), 31);   // at least 64 K pixels a strip
  EXPECT_EQ(JpegStripsFor(8192, 32, 16), 2);      // never more than the MCU rows
  EXPECT_GE(JpegEncodeThreads(), 1);
}

TEST(ImageEncode, EmptyImageIsAnError) {
  std::string out;
  uint32_t px = 0;
  EXPECT_FALSE(EncodeJpeg(&px, 0, 10, 80, &out).ok());
  EXPECT_FALSE(EncodeJpeg(&px, 10, 0, 80, &out).ok());
  EXPECT_FALSE(EncodeJpegStrips(nullptr, 10, 10, 80, 2, nullptr, &out).ok());
}

TEST(ImageEncode, BadQualityIsAnError) {
  const std::vector<uint32_t> img = TestImage(64, 64);
  std::string out;
  EXPECT_FALSE(EncodeJpegStrips(img.data(), 64, 64, -1, 2, nullptr, &out).ok());
  EXPECT_FALSE(EncodeJpegStrips(img.data(), 64, 64, 101, 1, nullptr, &out).ok());
}

}  // namespace
}  // namespace gvx
