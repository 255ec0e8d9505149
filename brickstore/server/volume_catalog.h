// VolumeCatalog: the `.gvx` stores under one root folder, by volume id, each served as the file
// that is under its name now. The id is the file name without `.gvx` and must match
// [A-Za-z0-9_-][A-Za-z0-9._-]{0,127}; a request's id is looked up in the scanned map, and only
// an id a scan found there is ever turned back into a path (to stat it), so no request can
// reach a file outside the root; and a reader is served only if it opened the very file that
// was stat-ed there (same device and inode), so a symlink renamed onto the name between the
// stat and the open is never followed out of the root. Skipped: dotfiles (the writer's
// `.NAME.gvx.tmp-PID-RANDOM`), names that break the pattern, anything that is not a regular file
// (symlinks included), and files that StoreReader refuses or whose opening throws (one bad file
// never takes the server down), stores whose metadata is not UTF-8 (GetVolume sends it as a
// protobuf string), and stores with a brick or metadata too large for the send limit (no fetch
// or GetVolume of it could succeed: the log says which flag to raise). Every file is remembered
// by inode/size/mtime/ctime: a refused one is not re-opened on every scan, and is retried once
// it changes (one that could not be opened for want of a file descriptor, at every lookup).
// Find stats a known id's file on every call, so a store replaced by rename (the writer's
// temporary renamed onto NAME.gvx) is served from a fresh reader at the next lookup, not only
// after the next scan, and a removed one is NOT_FOUND at once; streams holding the old reader
// finish undisturbed (it keeps its descriptor of the old file).
//
// Thread-safety: all methods are thread-safe; readers are shared_ptr and immutable. Stores are
// opened outside the map's lock: when lookups and scans race over one changed file, each may
// open it and either reader ends up in the map (the next lookup stats the file again anyway).
#pragma once

#include <sys/stat.h>
#include <sys/types.h>

#include <chrono>
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "brickstore/core/store_reader.h"

namespace gvx {

// True when `id` is a well-formed volume id (see above).
bool IsValidVolumeId(const std::string& id);

// What a BrickPayload message adds to its brick's stored bytes (key, ordinal, codec, flags,
// value, CRC, sizes, variant and the data field's tag and length: under 100 bytes), with room.
constexpr uint64_t kBrickPayloadOverheadBytes = 1024;
// What a Volume message adds to its metadata and index (geometry, matrix, at most 33 levels,
// window, CRCs: under 3 KiB), with room.
constexpr uint64_t kVolumeOverheadBytes = 16 << 10;

struct VolumeCatalogOptions {
  // A lookup miss rescans at most this often (bounds the work a client can cause by asking for
  // unknown ids).
  std::chrono::milliseconds min_rescan_interval{200};
  // The server's send limit in bytes (0: none). A store is served only if its largest stored
  // brick plus kBrickPayloadOverheadBytes fits, and its metadata plus kVolumeOverheadBytes (the
  // GetVolume answer without the index).
  uint64_t max_message_bytes = 0;
  // The most stores served at once (0: no cap). Each served reader holds an open file; past
  // the process's open file limit gRPC can open no socket or eventfd and aborts, so the server
  // sets this below that limit. New stores beyond it are not served (logged when the count
  // changes) and looked at again by every scan; a replaced store takes its old reader's place.
  size_t max_stores = 0;
  // Opens one store; null: StoreReader::Open. Tests inject failures here.
  std::function<Status(const std::string& path, std::unique_ptr<StoreReader>* out)> open;
};

class VolumeCatalog {
 public:
  explicit VolumeCatalog(std::string root, VolumeCatalogOptions options = {});

  const std::string& root() const { return root_; }

  // Rescans the root now. Returns the number of volumes served afterwards. Logs (to stderr)
  // ids that appear, vanish or are skipped as invalid; never paths' contents or patient data.
  size_t Rescan();

  // The reader of the store under `id` now, or null. For a known id that is one stat of its
  // file, and a new reader when the file changed (null when it is gone or the new file is
  // refused); an unknown id triggers a rate-limited rescan, then looks again.
  std::shared_ptr<const StoreReader> Find(const std::string& id);

  // Every served volume, sorted by id.
  std::vector<std::pair<std::string, std::shared_ptr<const StoreReader>>> List() const;

 private:
  struct FileStamp {
    dev_t device = 0;
    ino_t inode = 0;
    off_t size = 0;  // -1: matches no file (see OpenEntry)
    int64_t mtime_ns = 0;
    // A file rewritten in place with its mtime put back (utimensat, a restore, a copy keeping
    // times) keeps inode, size and mtime; its change time moves, and no caller can set it.
    int64_t ctime_ns = 0;
    bool operator==(const FileStamp& o) const {
      return device == o.device && inode == o.inode && size == o.size && mtime_ns == o.mtime_ns &&
             ctime_ns == o.ctime_ns;
    }
  };
  struct Entry {
    FileStamp stamp;
    std::shared_ptr<const StoreReader> reader;  // null: the file was refused
  };

  static FileStamp StampOf(const struct stat& st);
  // Opens ROOT/ID.gvx (whose lstat gave `stamp`) with the checks above, logging what it serves
  // or why it skips the file; `replaces`: a reader of an earlier file of this id was served.
  // The entry's stamp is that of the file the reader opened. Takes no lock.
  Entry OpenEntry(const std::string& id, const FileStamp& stamp, bool replaces) const;

  std::string root_;
  VolumeCatalogOptions options_;
  std::mutex scan_mu_;  // one scan at a time
  size_t over_cap_logged_ = 0;  // stores left out for max_stores at the last log; scan_mu_
  // *.gvx names of the root left out, at the last log (scan_mu_): not a volume id; not a
  // regular file (a symbolic link, a folder).
  size_t bad_ids_logged_ = 0, not_regular_logged_ = 0;
  mutable std::mutex mu_;
  std::map<std::string, Entry> entries_;
  std::chrono::steady_clock::time_point last_scan_{};
};

}  // namespace gvx
