// The image writers: PAM and PPM bytes as netpbm specifies them, PNG signature, the depth file
// with its sidecar, and errors that leave nothing behind.
#include "server/tools/image_io.h"

#include <gtest/gtest.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cstring>
#include <fstream>
#include <iterator>
#include <string>

#include "brickstore/core/atomic_file.h"

namespace gvx {
namespace {

std::string Slurp(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), {});
}

std::string TempPath(const std::string& name) {
  return ::testing::TempDir() + "/gvx_image_io_" + std::to_string(getpid()) + "_" + name;
}

Image TwoByOne() {
  Image img;
  img.width = 2;
  img.height = 1;
  img.rgba = {0x80302010u, 0xff0000ffu};  // (16, 32, 48, 128) and opaque red
  return img;
}

TEST(ImageIo, PamKeepsAlpha) {
  const std::string p = TempPath("a.pam");
  ASSERT_TRUE(WriteImage(TwoByOne(), p).ok());
  const std::string header = "P7\nWIDTH 2\nHEIGHT 1\nDEPTH 4\nMAXVAL 255\nTUPLTYPE RGB_ALPHA\nENDHDR\n";
  const std::string pixels("\x10\x20\x30\x80\xff\x00\x00\xff", 8);
  EXPECT_EQ(Slurp(p), header + pixels);
  unlink(p.c_str());
}

TEST(ImageIo, PpmDropsAlpha) {
  const std::string p = TempPath("a.ppm");
  ASSERT_TRUE(WriteImage(TwoByOne(), p).ok());
  EXPECT_EQ(Slurp(p), std::string("P6\n2 1\n255\n\x10\x20\x30\xff\x00\x00", 17));
  unlink(p.c_str());
}

#ifdef GVX_HAVE_PNG
TEST(ImageIo, PngSignature) {
  const std::string p = TempPath("a.png");
  ASSERT_TRUE(WriteImage(TwoByOne(), p).ok());
  EXPECT_EQ(Slurp(p).substr(0, 8), std::string("\x89PNG\r\n\x1a\n", 8));
  unlink(p.c_str());
}
#else
TEST(ImageIo, PngNameWithoutPngWriterIsAnError) {
  const std::string p = TempPath("a.png");
  EXPECT_FALSE(WriteImage(TwoByOne(), p).ok());
  EXPECT_TRUE(Slurp(p).empty());
}
#endif

TEST(ImageIo, DepthAndSidecar) {
  Image img = TwoByOne();
  img.depth = {1.5f, 1e30f};
  const std::string p = TempPath("d.f32");
  ASSERT_TRUE(WriteDepth(img, p).ok());
  const std::string raw = Slurp(p);
  ASSERT_EQ(raw.size(), 8u);
  float d[2];
  std::memcpy(d, raw.data(), 8);
  EXPECT_EQ(d[0], 1.5f);
  EXPECT_EQ(d[1], 1e30f);
  EXPECT_NE(Slurp(p + ".json").find("\"dims\": [2, 1]"), std::string::npos);
  unlink(p.c_str());
  unlink((p + ".json").c_str());
}

TEST(ImageIo, ErrorsLeaveNothing) {
  const std::string dir = TempPath("no_such_dir");
  EXPECT_FALSE(WriteImage(TwoByOne(), dir + "/a.pam").ok());
  Image empty;
  empty.width = 4;
  empty.height = 4;
  const std::string p = TempPath("empty.pam");
  EXPECT_FALSE(WriteImage(empty, p).ok());
  EXPECT_TRUE(Slurp(p).empty());
  EXPECT_FALSE(WriteDepth(TwoByOne(), TempPath("nodepth.f32")).ok());
}

TEST(ImageIo, FailedDepthWriteLeavesNoSidecar) {
  // The depth file's name is a non-empty directory, which rename() cannot replace: the sidecar,
  // written first, must go too.
  Image img = TwoByOne();
  img.depth = {1.0f, 2.0f};
  const std::string p = TempPath("busy.f32");
  ASSERT_EQ(mkdir(p.c_str(), 0755), 0);
  ASSERT_TRUE(WriteFileAtomically(p + "/inner", std::string("x")).ok());
  EXPECT_FALSE(WriteDepth(img, p).ok());
  struct stat st;
  EXPECT_NE(stat((p + ".json").c_str(), &st), 0) << "sidecar left without its depth file";
  unlink((p + "/inner").c_str());
  rmdir(p.c_str());
}

}  // namespace
}  // namespace gvx
