// A file that appears under its name whole or not at all: written to a temporary name in the
// same directory, flushed and fsync'ed, then renamed over the target. A write error, a failed
// flush or an AtomicFile destroyed before Commit() removes the temporary and leaves any file
// already at the target untouched, and so does a signal once InstallTemporaryCleanupHandlers()
// has run. One AtomicFile is used by one thread at a time.
#pragma once

#include <sys/types.h>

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
  // Open and no write has failed so far.
  bool ok() const { return f_ != nullptr && error_.empty(); }
  // Flushes and fsyncs what was written so far, so that a Commit() after it has little left to
  // do but the rename: a tool that replaces two files together (gvx-phantom's volume and
  // sidecar) keeps the time between the two renames short. A failure sticks, as a write's
  // does, and Commit() reports it. Returns ok().
  bool Sync();
  // Flushes, syncs, closes and renames; the directory entry is synced too. After an error the
  // temporary is gone and nothing is at `path` that was not there before.
  Status Commit();
  // Drops what was written.
  void Abort();

 private:
  void Forget();  // unregisters and clears the temporary's name (the file is handled already)
  std::string path_, tmp_;
  FILE* f_ = nullptr;
  int cleanup_slot_ = -1;
  // The first failure, with its cause ("write failed: No space left on device"); empty while
  // all is well. Kept here because errno is long overwritten by the time Commit() reports it.
  std::string error_;
};

// Ok when `path` does not exist or is a regular file (or a link to one), which a rename may
// replace; otherwise an error naming it: a device, FIFO or socket would be replaced by a file
// (say /dev/null, written by root), and a folder cannot be. AtomicFile::Open and
// StoreWriter::Create check it; tools check it before long work.
Status CheckReplaceable(const std::string& path);

// The temporary name for `path` with `tag`: `.NAME.TAG` in the same directory (a dotfile, so
// listings skip it; rename is atomic only within one file system), NAME cut so the whole name
// keeps within the file system's 255-byte limit.
std::string TemporaryPathFor(const std::string& path, const std::string& tag);

// Creates a new temporary file beside `path`, `.NAME.tmp-PID-RANDOM` (TemporaryPathFor; 16
// random hex digits), with O_EXCL and O_NOFOLLOW: a name that exists already (a symbolic link
// planted by someone who can write the folder, a run in another pid namespace with the same
// pid) is never opened, another name is drawn instead. The name is registered for the signal
// handlers before the file exists. Returns the descriptor (write-only, close-on-exec, `mode`
// less the umask), `*tmp` and `*slot` set; or -1 with errno set and nothing registered.
int CreateTemporaryFile(const std::string& path, mode_t mode, std::string* tmp, int* slot);

// Installs handlers for SIGINT, SIGTERM, SIGHUP, SIGABRT, SIGSEGV, SIGBUS, SIGFPE, SIGXFSZ and
// SIGXCPU that unlink the registered temporary files, then re-raise the signal with its default
// action (the process ends as it would have: exit status and core dump unchanged). A signal
// inherited as ignored (nohup, a background job's SIGINT) stays ignored.
void InstallTemporaryCleanupHandlers();
// While one lives, a SIGINT, SIGTERM or SIGHUP that those handlers catch (on any thread) is
// held, and handled as usual (temporaries removed, the process ended) when it is destroyed: for
// a step that a signal must not cut in two, such as gvx-phantom's two renames of a volume and
// its sidecar. Crash signals are never held (their handlers must not return). One at a time.
class ScopedInterruptDeferral {
 public:
  ScopedInterruptDeferral();
  ~ScopedInterruptDeferral();
  ScopedInterruptDeferral(const ScopedInterruptDeferral&) = delete;
  ScopedInterruptDeferral& operator=(const ScopedInterruptDeferral&) = delete;
};
// Registers `path` for those handlers until it is unregistered; AtomicFile and StoreWriter do
// this for their temporaries. Returns the slot, -1 when all 16 are in use (the file is then
// only removed on orderly failure paths).
int RegisterTemporaryFile(const std::string& path);
void UnregisterTemporaryFile(int slot);

// fsync of the directory that holds `path`, so that a rename into it survives a crash. Best
// effort: a directory that cannot be opened is left as it is.
void SyncParentDirectory(const std::string& path);

// The whole of `data` to `path` through an AtomicFile.
Status WriteFileAtomically(const std::string& path, const void* data, size_t n);
inline Status WriteFileAtomically(const std::string& path, const std::string& data) {
  return WriteFileAtomically(path, data.data(), data.size());
}

}  // namespace gvx
