// AtomicFile: a committed file appears whole; an aborted or failed one leaves the directory as
// it was.
#include "brickstore/core/atomic_file.h"

#include <dirent.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iterator>
#include <set>
#include <string>

namespace gvx {
namespace {

class AtomicFileTest : public ::testing::Test {
 protected:
  void SetUp() override {
    std::string t = ::testing::TempDir() + "/gvx_atomic_XXXXXX";
    ASSERT_NE(mkdtemp(&t[0]), nullptr);
    dir_ = t;
  }
  void TearDown() override {
    for (const std::string& n : Names()) {
      const std::string p = dir_ + "/" + n;
      if (unlink(p.c_str()) != 0) rmdir(p.c_str());
    }
    rmdir(dir_.c_str());
  }
  std::set<std::string> Names() const {
    std::set<std::string> out;
    DIR* d = opendir(dir_.c_str());
    while (dirent* e = d ? readdir(d) : nullptr)
      if (std::string(e->d_name) != "." && std::string(e->d_name) != "..") out.insert(e->d_name);
    if (d) closedir(d);
    return out;
  }
  std::string Read(const std::string& name) const {
    std::ifstream f(dir_ + "/" + name, std::ios::binary);
    return std::string(std::istreambuf_iterator<char>(f), {});
  }
  std::string dir_;
};

TEST_F(AtomicFileTest, CommitWritesWholeFileAndNoTemporary) {
  AtomicFile f;
  ASSERT_TRUE(f.Open(dir_ + "/a.bin").ok());
  f.Write("hello ", 6);
  // Nothing under the name before the commit, only the hidden temporary.
  EXPECT_EQ(Names().count("a.bin"), 0u);
  EXPECT_EQ(Names().size(), 1u);
  f.Write("world", 5);
  ASSERT_TRUE(f.Commit().ok());
  EXPECT_EQ(Names(), std::set<std::string>{"a.bin"});
  EXPECT_EQ(Read("a.bin"), "hello world");
}

TEST_F(AtomicFileTest, AbortKeepsTheOldFile) {
  ASSERT_TRUE(WriteFileAtomically(dir_ + "/a.bin", std::string("old")).ok());
  {
    AtomicFile f;
    ASSERT_TRUE(f.Open(dir_ + "/a.bin").ok());
    f.Write("new content", 11);
  }  // destroyed without Commit()
  EXPECT_EQ(Names(), std::set<std::string>{"a.bin"});
  EXPECT_EQ(Read("a.bin"), "old");
}

TEST_F(AtomicFileTest, FailedRenameRemovesTheTemporary) {
  // The target becomes a non-empty directory after Open (which refuses one that is there
  // already), and rename() cannot replace it by a file.
  AtomicFile f;
  ASSERT_TRUE(f.Open(dir_ + "/d").ok());
  f.Write("data", 4);
  ASSERT_EQ(mkdir((dir_ + "/d").c_str(), 0755), 0);
  ASSERT_TRUE(WriteFileAtomically(dir_ + "/d/inner", std::string("x")).ok());
  const Status s = f.Commit();
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.message().find("rename failed"), std::string::npos) << s.message();
  EXPECT_EQ(Names(), std::set<std::string>{"d"});
  unlink((dir_ + "/d/inner").c_str());
}

TEST_F(AtomicFileTest, AFifoOrAFolderIsNotReplaced) {
  // A rename would put a regular file where a FIFO or a device was (say /dev/null, as root).
  ASSERT_EQ(mkfifo((dir_ + "/p").c_str(), 0644), 0);
  ASSERT_EQ(mkdir((dir_ + "/d").c_str(), 0755), 0);
  for (const char* name : {"/p", "/d"}) {
    const Status s = WriteFileAtomically(dir_ + name, std::string("data"));
    EXPECT_FALSE(s.ok()) << name;
    EXPECT_NE(s.message().find(name[1] == 'p' ? "not a regular file" : "is a folder"),
              std::string::npos) << s.message();
  }
  EXPECT_EQ(Names(), (std::set<std::string>{"d", "p"}));
  struct stat st;
  ASSERT_EQ(stat((dir_ + "/p").c_str(), &st), 0);
  EXPECT_TRUE(S_ISFIFO(st.st_mode));
  EXPECT_TRUE(CheckReplaceable(dir_ + "/none").ok());
  rmdir((dir_ + "/d").c_str());
  unlink((dir_ + "/p").c_str());
}

TEST_F(AtomicFileTest, MissingDirectoryIsAnError) {
  const Status s = WriteFileAtomically(dir_ + "/no/such/dir/a.bin", std::string("x"));
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.message().find("cannot create"), std::string::npos) << s.message();
  EXPECT_TRUE(Names().empty());
}

// A write that the file system refuses is reported with its cause: the error used to be a
// bare "write failed", whatever the disk said (full, over the file-size limit, I/O error).
TEST_F(AtomicFileTest, FailedWriteNamesItsCause) {
  const pid_t pid = fork();
  ASSERT_GE(pid, 0);
  if (pid == 0) {  // the child: a file-size limit, its signal ignored, so write() gets EFBIG
    struct rlimit lim = {64 << 10, 64 << 10};
    if (setrlimit(RLIMIT_FSIZE, &lim) != 0) _exit(3);
    signal(SIGXFSZ, SIG_IGN);
    AtomicFile f;
    if (!f.Open(dir_ + "/a.bin").ok()) _exit(4);
    const std::string mb(1 << 20, 'x');
    f.Write(mb.data(), mb.size());
    const Status s = f.Commit();
    if (s.ok()) _exit(5);
    std::fprintf(stderr, "%s\n", s.message().c_str());
    _exit(s.message().find(std::strerror(EFBIG)) != std::string::npos ? 0 : 6);
  }
  int status = 0;
  ASSERT_EQ(waitpid(pid, &status, 0), pid);
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << status;
  EXPECT_TRUE(Names().empty());
}

TEST_F(AtomicFileTest, SignalRemovesTheTemporaryAndStillEndsTheProcess) {
  ASSERT_TRUE(WriteFileAtomically(dir_ + "/a.bin", std::string("old")).ok());
  const pid_t pid = fork();
  ASSERT_GE(pid, 0);
  if (pid == 0) {  // the child: a write in progress when SIGTERM comes
    InstallTemporaryCleanupHandlers();
    AtomicFile f;
    if (!f.Open(dir_ + "/a.bin").ok()) _exit(3);
    f.Write("half", 4);
    raise(SIGTERM);
    _exit(4);  // not reached: the handler re-raises with the default action
  }
  int status = 0;
  ASSERT_EQ(waitpid(pid, &status, 0), pid);
  EXPECT_TRUE(WIFSIGNALED(status) && WTERMSIG(status) == SIGTERM) << status;
  EXPECT_EQ(Names(), std::set<std::string>{"a.bin"});
  EXPECT_EQ(Read("a.bin"), "old");
}

// An interrupt during a deferral is handled when it ends: the commit inside it completes, and
// the process still ends by the signal.
TEST_F(AtomicFileTest, DeferredInterruptEndsTheProcessAfterTheCommit) {
  ASSERT_TRUE(WriteFileAtomically(dir_ + "/a.bin", std::string("old")).ok());
  const pid_t pid = fork();
  ASSERT_GE(pid, 0);
  if (pid == 0) {
    InstallTemporaryCleanupHandlers();
    AtomicFile f;
    if (!f.Open(dir_ + "/a.bin").ok()) _exit(3);
    f.Write("new", 3);
    {
      ScopedInterruptDeferral deferral;
      raise(SIGTERM);
      if (!f.Commit().ok()) _exit(4);
    }
    _exit(5);  // not reached: the held SIGTERM ends the process
  }
  int status = 0;
  ASSERT_EQ(waitpid(pid, &status, 0), pid);
  EXPECT_TRUE(WIFSIGNALED(status) && WTERMSIG(status) == SIGTERM) << status;
  EXPECT_EQ(Names(), std::set<std::string>{"a.bin"});
  EXPECT_EQ(Read("a.bin"), "new");
}

TEST(TemporaryPathForTest, HiddenBesideTheTargetAndWithinTheNameLimit) {
  EXPECT_EQ(TemporaryPathFor("/a/b/v.gvx", "tmp-7"), "/a/b/.v.gvx.tmp-7");
  EXPECT_EQ(TemporaryPathFor("v.gvx", "tmp-7"), ".v.gvx.tmp-7");
  const std::string name = TemporaryPathFor("/d/" + std::string(255, 'x'), "tmp-123-4");
  EXPECT_EQ(name.size(), 3 + 255u);
  EXPECT_EQ(name.substr(0, 4), "/d/.");
  EXPECT_EQ(name.substr(name.size() - 10), ".tmp-123-4");
}

}  // namespace
}  // namespace gvx
