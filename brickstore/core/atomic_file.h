// A file that appears under its name whole or not at all: written to a temporary name in the
// same directory, flushed and fsync'ed, then renamed over the target. A write error, a failed
// flush or an AtomicFile destroyed before Commit() removes the temporary and leaves any file
// already at the target untouched. One AtomicFile belongs to one thread.
#pragma once

#include <cstdio>
#include <string>

#include "brickstore/core/status.h"

namespace gvx {

class AtomicFile {
 public:
  AtomicFile() = default;
  AtomicFile(const AtomicFile&) = delete;
  AtomicFile& operator=(const AtomicFile&) = delete;
  ~AtomicFile();  // removes the temporary unless committed

  // Creates the temporary beside `path`. REQUIRES: not open yet.
  Status Open(const std::string& path);
  // The open stream, for writers that take a FILE* (libpng). Null before Open().
  FILE* file() const { return f_; }
  // Appends bytes; an error sticks and is reported by Commit().
  void Write(const void* data, size_t n);
  // Flushes, syncs, closes and renames; the directory entry is synced too. After an error the
  // temporary is gone and nothing is at `path` that was not there before.
  Status Commit();
  // Drops what was written.
  void Abort();

 private:
  std::string path_, tmp_;
  FILE* f_ = nullptr;
  bool failed_ = false;
};

// fsync of the directory that holds `path`, so that a rename into it survives a crash. Best
// effort: a directory that cannot be opened is left as it is.
void SyncParentDirectory(const std::string& path);

// The whole of `data` to `path` through an AtomicFile.
Status WriteFileAtomically(const std::string& path, const void* data, size_t n);
inline Status WriteFileAtomically(const std::string& path, const std::string& data) {
  return WriteFileAtomically(path, data.data(), data.size());
}

}  // namespace gvx
