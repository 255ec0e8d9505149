// AtomicFile: temporary name, fsync, rename (atomic_file.h).
#include "brickstore/core/atomic_file.h"

#include <fcntl.h>
#include <signal.h>
#include <sys/random.h>
#include <sys/stat.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <chrono>
#include <cstdint>
#include <cstring>
#include <mutex>

namespace gvx {
namespace {

// Temporary paths the signal handler must unlink; fixed-size so that the handler stays
// async-signal-safe (no allocation, no locks).
constexpr int kMaxCleanup = 16;
char g_cleanup_paths[kMaxCleanup][4096];
volatile sig_atomic_t g_cleanup_used[kMaxCleanup];
std::mutex g_cleanup_mu;

// ScopedInterruptDeferral's state. Lock-free atomics, so that the handler may use them.
std::atomic<bool> g_defer_interrupts{false};
std::atomic<int> g_deferred_signal{0};
static_assert(std::atomic<bool>::is_always_lock_free && std::atomic<int>::is_always_lock_free,
              "the signal handler needs lock-free atomics");

void CleanupSignal(int sig) {
  if ((sig == SIGINT || sig == SIGTERM || sig == SIGHUP) && g_defer_interrupts.load()) {
    g_deferred_signal.store(sig);
    // Checked again: when the deferral ended meanwhile, its end may have missed the signal
    // just stored, so it is handled here and now.
    if (g_defer_interrupts.load()) return;
  }
  for (int i = 0; i < kMaxCleanup; ++i)
    if (g_cleanup_used[i]) unlink(g_cleanup_paths[i]);
  signal(sig, SIG_DFL);
  raise(sig);
}

}  // namespace

ScopedInterruptDeferral::ScopedInterruptDeferral() { g_defer_interrupts.store(true); }

ScopedInterruptDeferral::~ScopedInterruptDeferral() {
  g_defer_interrupts.store(false);
  if (const int sig = g_deferred_signal.exchange(0)) raise(sig);
}

int RegisterTemporaryFile(const std::string& p) {
  std::lock_guard<std::mutex> lock(g_cleanup_mu);
  for (int i = 0; i < kMaxCleanup; ++i) {
    if (!g_cleanup_used[i] && p.size() < sizeof g_cleanup_paths[i]) {
      std::memcpy(g_cleanup_paths[i], p.c_str(), p.size() + 1);
      g_cleanup_used[i] = 1;
      return i;
    }
  }
  return -1;
}

void UnregisterTemporaryFile(int slot) {
  if (slot < 0) return;
  std::lock_guard<std::mutex> lock(g_cleanup_mu);
  g_cleanup_used[slot] = 0;
}

void InstallTemporaryCleanupHandlers() {
  struct sigaction sa;
  std::memset(&sa, 0, sizeof sa);
  sa.sa_handler = CleanupSignal;
  // Interruptions, crashes inside a library (an assert's abort, a bad pointer, a division by
  // zero) and the file-size and CPU-time limits.
  for (int sig : {SIGINT, SIGTERM, SIGHUP, SIGABRT, SIGSEGV, SIGBUS, SIGFPE, SIGXFSZ, SIGXCPU}) {
    struct sigaction old;
    if (sigaction(sig, nullptr, &old) == 0 && old.sa_handler == SIG_IGN) continue;
    sigaction(sig, &sa, nullptr);
  }
}

Status CheckReplaceable(const std::string& path) {
  struct stat st;
  if (stat(path.c_str(), &st) != 0 || S_ISREG(st.st_mode)) return Status::Ok();
  return Status::Error(path + (S_ISDIR(st.st_mode) ? ": is a folder"
                                                   : ": is not a regular file (a device, FIFO or "
                                                     "socket); it is not replaced"));
}

std::string TemporaryPathFor(const std::string& path, const std::string& tag) {
  const size_t slash = path.find_last_of('/');
  const std::string dir = slash == std::string::npos ? "" : path.substr(0, slash + 1);
  std::string base = slash == std::string::npos ? path : path.substr(slash + 1);
  const size_t extra = 2 + tag.size();  // the leading dot and the dot before the tag
  if (base.size() + extra > 255) base.resize(255 > extra ? 255 - extra : 0);
  return dir + "." + base + "." + tag;
}

int CreateTemporaryFile(const std::string& path, mode_t mode, std::string* tmp, int* slot) {
  static std::atomic<uint64_t> counter{0};
  for (int attempt = 0; attempt < 100; ++attempt) {
    uint64_t r = 0;
    if (getrandom(&r, sizeof r, GRND_NONBLOCK) != ssize_t(sizeof r)) {
      // No entropy yet (early boot): unpredictable enough with the clock, and O_EXCL keeps it
      // safe either way.
      const auto now = std::chrono::steady_clock::now().time_since_epoch().count();
      r = uint64_t(now) * 0x9E3779B97F4A7C15ull + counter.fetch_add(1);
    }
    char hex[17];
    std::snprintf(hex, sizeof hex, "%016llx", static_cast<unsigned long long>(r));
    const std::string name = TemporaryPathFor(path, "tmp-" + std::to_string(getpid()) + "-" + hex);
    // Registered first, so that a signal between the open and the registration leaves nothing.
    const int s = RegisterTemporaryFile(name);
    const int fd = open(name.c_str(), O_CREAT | O_EXCL | O_NOFOLLOW | O_WRONLY | O_CLOEXEC, mode);
    if (fd >= 0) {
      *tmp = name;
      *slot = s;
      return fd;
    }
    const int err = errno;
    UnregisterTemporaryFile(s);
    errno = err;
    if (err != EEXIST) return -1;
  }
  return -1;  // errno is EEXIST
}

void SyncParentDirectory(const std::string& path) {
  const size_t slash = path.find_last_of('/');
  const std::string dir = slash == std::string::npos ? "." : (slash == 0 ? "/" : path.substr(0, slash));
  const int dfd = open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dfd >= 0) {
    fsync(dfd);
    close(dfd);
  }
}

AtomicFile::~AtomicFile() { Abort(); }

Status AtomicFile::Open(const std::string& path) {
  Abort();
  GVX_RETURN_IF_ERROR(CheckReplaceable(path));
  path_ = path;
  error_.clear();
  // A fresh name, created exclusively: concurrent writers never share a temporary.
  const int fd = CreateTemporaryFile(path, 0666, &tmp_, &cleanup_slot_);
  if (fd < 0) return Status::Error(path + ": cannot create: " + std::strerror(errno));
  f_ = fdopen(fd, "wb");
  if (!f_) {
    const int err = errno;
    close(fd);
    Abort();
    return Status::Error(path + ": cannot create: " + std::strerror(err));
  }
  return Status::Ok();
}

void AtomicFile::Write(const void* data, size_t n) {
  if (!ok()) return;
  if (n && std::fwrite(data, 1, n, f_) != n)
    error_ = std::string("write failed: ") + std::strerror(errno);
}

bool AtomicFile::Sync() {
  if (!ok()) return false;
  if (std::fflush(f_) != 0)
    error_ = std::string("flush failed: ") + std::strerror(errno);
  else if (fsync(fileno(f_)) != 0)
    error_ = std::string("fsync failed: ") + std::strerror(errno);
  return ok();
}

Status AtomicFile::Commit() {
  if (!f_) return Status::Error(path_ + ": not open");
  if (error_.empty() && std::ferror(f_)) error_ = "write failed";
  Sync();  // flush and fsync, unless a failure came first; a failure of its own sticks
  std::string why = error_;
  const int closed = std::fclose(f_);
  f_ = nullptr;
  if (why.empty() && closed != 0) why = std::string("close failed: ") + std::strerror(errno);
  if (why.empty() && std::rename(tmp_.c_str(), path_.c_str()) != 0)
    why = std::string("rename failed: ") + std::strerror(errno);
  if (!why.empty()) {
    unlink(tmp_.c_str());
    Forget();
    return Status::Error(path_ + ": " + why);
  }
  Forget();
  SyncParentDirectory(path_);  // makes the rename itself durable
  return Status::Ok();
}

void AtomicFile::Abort() {
  if (f_) {
    std::fclose(f_);
    f_ = nullptr;
  }
  if (!tmp_.empty()) unlink(tmp_.c_str());
  Forget();
}

void AtomicFile::Forget() {
  UnregisterTemporaryFile(cleanup_slot_);
  cleanup_slot_ = -1;
  tmp_.clear();
}

Status WriteFileAtomically(const std::string& path, const void* data, size_t n) {
  AtomicFile f;
  GVX_RETURN_IF_ERROR(f.Open(path));
  f.Write(data, n);
  return f.Commit();
}

}  // namespace gvx
