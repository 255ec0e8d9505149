// Unit tests of the server's security helpers: loopback detection, listen addresses and
// the listening line, and the token check.
#include "brickstore/server/auth.h"

#include <gtest/gtest.h>

#include <unistd.h>

#include <cstdio>
#include <fstream>

namespace gvx {
namespace {

TEST(Auth, Loopback) {
  EXPECT_TRUE(IsLoopbackAddress("127.0.0.1:50051"));
  EXPECT_TRUE(IsLoopbackAddress("127.1.2.3:1"));
  EXPECT_TRUE(IsLoopbackAddress("localhost:50051"));
  EXPECT_TRUE(IsLoopbackAddress("[::1]:50051"));
  EXPECT_TRUE(IsLoopbackAddress("unix:/tmp/x.sock"));
  EXPECT_FALSE(IsLoopbackAddress("0.0.0.0:50051"));
  EXPECT_FALSE(IsLoopbackAddress("[::]:50051"));
  EXPECT_FALSE(IsLoopbackAddress("10.0.0.1:50051"));
  EXPECT_FALSE(IsLoopbackAddress("128.0.0.1:50051"));
  EXPECT_FALSE(IsLoopbackAddress("example.org:50051"));
  EXPECT_FALSE(IsLoopbackAddress("::1:50051"));  // ambiguous without brackets
  EXPECT_FALSE(IsLoopbackAddress("[::ffff:10.0.0.1]:1"));
}

TEST(Auth, ListenAddresses) {
  for (const char* ok : {"127.0.0.1:0", "[::1]:65535", "unix:/tmp/x.sock", "unix:x.sock",
                         "unix:///tmp/x.sock", "unix-abstract:gvx"})
    EXPECT_TRUE(CheckListenAddress(ok).ok()) << ok;
  const std::string long_path = "unix:/tmp/" + std::string(103, 's');  // 108 bytes bound
  for (const std::string& bad : {std::string("127.0.0.1"), std::string("127.0.0.1:65536"),
                                 std::string("unix:"), std::string("unix:///"),
                                 std::string("unix-abstract:"), std::string("unix://host/x"),
                                 std::string("unix:/tmp/a%41"), std::string("unix:/tmp/a?b"),
                                 std::string("unix:/tmp/a#b"), long_path})
    EXPECT_FALSE(CheckListenAddress(bad).ok()) << bad;
  EXPECT_TRUE(CheckListenAddress(long_path.substr(0, long_path.size() - 1)).ok());
}

// The TCP line is what scripts have parsed all along ("listening on \S+ port (\d+)"): unchanged.
// A unix socket is named by its path, absolute, where it used to be "port 1".
TEST(Auth, ListeningEndpoint) {
  EXPECT_EQ(ListeningEndpoint("127.0.0.1:0", 34463), "127.0.0.1:0 port 34463");
  EXPECT_EQ(ListeningEndpoint("[::1]:50051", 50051), "[::1]:50051 port 50051");
  EXPECT_EQ(ListeningEndpoint("unix:/tmp/x.sock", 1), "unix socket /tmp/x.sock");
  EXPECT_EQ(ListeningEndpoint("unix:///tmp/x.sock", 1), "unix socket /tmp/x.sock");
  EXPECT_EQ(ListeningEndpoint("unix-abstract:gvx", 1), "abstract unix socket gvx");
  char cwd[4096];
  ASSERT_NE(getcwd(cwd, sizeof cwd), nullptr);
  EXPECT_EQ(ListeningEndpoint("unix:x.sock", 1), "unix socket " + std::string(cwd) + "/x.sock");
}

TEST(Auth, Bearer) {
  const std::string t = "0123456789abcdef0123";
  EXPECT_TRUE(BearerMatches("Bearer " + t, t));
  EXPECT_FALSE(BearerMatches("Bearer " + t + "x", t));
  EXPECT_FALSE(BearerMatches("Bearer " + t.substr(1), t));
  EXPECT_FALSE(BearerMatches("bearer " + t, t));
  EXPECT_FALSE(BearerMatches(t, t));
  EXPECT_FALSE(BearerMatches("Bearer ", ""));
  EXPECT_TRUE(ConstantTimeEquals("", ""));
  EXPECT_FALSE(ConstantTimeEquals("a", ""));
  EXPECT_FALSE(ConstantTimeEquals("ab", "ac"));
}

TEST(Auth, TokenFile) {
  std::string path = ::testing::TempDir() + "/gvx_token_test";
  std::string token;
  {
    std::ofstream(path) << "  zq9x\n";
  }
  Status s = ReadTokenFile("--token-file", path, &token);
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.message().find("shorter than 16"), std::string::npos) << s.message();
  EXPECT_EQ(s.message().find("zq9x"), std::string::npos) << "the token leaked into the error";
  // Named by the flag that gave the file, as the PEM files are.
  EXPECT_NE(s.message().find("token in --token-file " + path + " "), std::string::npos)
      << s.message();
  { std::ofstream(path) << " \n"; }
  s = ReadTokenFile("--brickstore-token-file", path, &token);
  EXPECT_EQ(s.message(), "--brickstore-token-file " + path + " is empty");
  {
    std::ofstream(path) << "  abcdefghijklmnopqrstu \nsecond line\n";
  }
  ASSERT_TRUE(ReadTokenFile("--token-file", path, &token).ok());
  EXPECT_EQ(token, "abcdefghijklmnopqrstu");
  // Bytes no client can send in a header (UTF-8, control characters) are refused, unnamed.
  for (const char* bad : {"abcdefgh\xc3\xa9ijklmnopq", "abcdefgh\x01ijklmnopqr", "abcdefgh\x7fijklmnopq"}) {
    { std::ofstream(path) << bad << "\n"; }
    s = ReadTokenFile("--token-file", path, &token);
    EXPECT_FALSE(s.ok()) << bad;
    EXPECT_NE(s.message().find("not printable ASCII (at character 9)"), std::string::npos)
        << s.message();
    EXPECT_EQ(s.message().find("abcdefgh"), std::string::npos) << "the token leaked into the error";
  }
  { std::ofstream(path) << "abcd efgh~ijkl!mnop\n"; }  // spaces and punctuation are fine
  EXPECT_TRUE(ReadTokenFile("--token-file", path, &token).ok());
  std::remove(path.c_str());
}

TEST(Auth, ListenPolicy) {
  std::string w;
  // Loopback without --require-auth: anything goes.
  EXPECT_TRUE(CheckListenPolicy("127.0.0.1:1", false, false, false, false, false, &w).ok());
  EXPECT_TRUE(w.empty());
  // Exposed: TLS and a way to know clients (token, client CA, or both).
  EXPECT_FALSE(CheckListenPolicy("0.0.0.0:1", false, false, false, false, false, &w).ok());
  EXPECT_FALSE(CheckListenPolicy("0.0.0.0:1", false, true, false, false, false, &w).ok());
  EXPECT_FALSE(CheckListenPolicy("0.0.0.0:1", false, false, true, false, false, &w).ok());
  EXPECT_FALSE(CheckListenPolicy("0.0.0.0:1", false, false, false, true, false, &w).ok());
  EXPECT_TRUE(CheckListenPolicy("0.0.0.0:1", false, true, true, false, false, &w).ok());
  EXPECT_TRUE(CheckListenPolicy("0.0.0.0:1", false, true, false, true, false, &w).ok());
  EXPECT_TRUE(CheckListenPolicy("0.0.0.0:1", false, true, true, true, false, &w).ok());
  EXPECT_TRUE(CheckListenPolicy("127.0.0.1:1", true, true, false, true, false, &w).ok());
  const Status s = CheckListenPolicy("[::]:1", false, true, false, false, false, &w);
  EXPECT_NE(s.message().find("--tls-client-ca"), std::string::npos) << s.message();
  // --insecure lets it through with a warning that names what is missing.
  EXPECT_TRUE(CheckListenPolicy("0.0.0.0:1", false, true, false, false, true, &w).ok());
  EXPECT_NE(w.find("client certificates"), std::string::npos) << w;
}

}  // namespace
}  // namespace gvx
