// AtomicFile: temporary name, fsync, rename (atomic_file.h).
#include "brickstore/core/atomic_file.h"

#include <fcntl.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <cstring>

namespace gvx {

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
  static std::atomic<unsigned> counter{0};
  Abort();
  path_ = path;
  // The name stays in the target's directory (rename is atomic only within one file system)
  // and is unique per process and per call, so concurrent writers never share a temporary.
  const size_t slash = path.find_last_of('/');
  const std::string dir = slash == std::string::npos ? "" : path.substr(0, slash + 1);
  const std::string base = slash == std::string::npos ? path : path.substr(slash + 1);
  tmp_ = dir + "." + base + ".tmp-" + std::to_string(getpid()) + "-" + std::to_string(counter++);
  f_ = std::fopen(tmp_.c_str(), "wb");
  failed_ = false;
  if (!f_) return Status::Error(path + ": cannot create: " + std::strerror(errno));
  return Status::Ok();
}

void AtomicFile::Write(const void* data, size_t n) {
  if (!f_ || failed_) return;
  if (n && std::fwrite(data, 1, n, f_) != n) failed_ = true;
}

Status AtomicFile::Commit() {
  if (!f_) return Status::Error(path_ + ": not open");
  std::string why;
  if (failed_ || std::ferror(f_)) why = "write failed";
  else if (std::fflush(f_) != 0) why = std::string("flush failed: ") + std::strerror(errno);
  else if (fsync(fileno(f_)) != 0) why = std::string("fsync failed: ") + std::strerror(errno);
  const int closed = std::fclose(f_);
  f_ = nullptr;
  if (why.empty() && closed != 0) why = std::string("close failed: ") + std::strerror(errno);
  if (why.empty() && std::rename(tmp_.c_str(), path_.c_str()) != 0)
    why = std::string("rename failed: ") + std::strerror(errno);
  if (!why.empty()) {
    unlink(tmp_.c_str());
    tmp_.clear();
    return Status::Error(path_ + ": " + why);
  }
  tmp_.clear();
  SyncParentDirectory(path_);  // makes the rename itself durable
  return Status::Ok();
}

void AtomicFile::Abort() {
  if (f_) {
    std::fclose(f_);
    f_ = nullptr;
  }
  if (!tmp_.empty()) {
    unlink(tmp_.c_str());
    tmp_.clear();
  }
}

Status WriteFileAtomically(const std::string& path, const void* data, size_t n) {
  AtomicFile f;
  GVX_RETURN_IF_ERROR(f.Open(path));
  f.Write(data, n);
  return f.Commit();
}

}  // namespace gvx
