// VolumeCatalog implementation.
#include "brickstore/server/volume_catalog.h"

#include <dirent.h>
#include <fcntl.h>
#include <sys/stat.h>

#include <algorithm>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <exception>

namespace gvx {
namespace {

constexpr char kSuffix[] = ".gvx";
constexpr size_t kSuffixLen = sizeof(kSuffix) - 1;

bool IsIdChar(char c, bool first) {
  if ((c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9')) return true;
  if (c == '_' || c == '-') return true;
  return c == '.' && !first;
}

// The largest payload of the store as stored (constant bricks have none).
uint64_t LargestStored(const StoreReader& r) {
  uint64_t largest = 0;
  for (const BrickEntry& e : r.entries())
    if (!(e.flags & kConstant)) largest = std::max<uint64_t>(largest, e.stored_bytes);
  return largest;
}

// True when StoreReader::Open failed for want of a file descriptor (the process's or the
// system's open file limit), not because of the file: its message ends in the open's strerror.
bool OutOfDescriptors(const Status& s) {
  for (int err : {EMFILE, ENFILE}) {
    const std::string tail = std::string(": cannot open: ") + std::strerror(err);
    const std::string& m = s.message();
    if (m.size() >= tail.size() && m.compare(m.size() - tail.size(), tail.size(), tail) == 0)
      return true;
  }
  return false;
}

// Logs that store `id` is skipped because `what` (`bytes`, sent with `overhead` more in one
// answer) does not fit the send limit, and the --max-message-mb that would take it.
void LogOverLimit(const std::string& id, const char* what, const char* how, uint64_t bytes,
                  uint64_t overhead, uint64_t limit) {
  const uint64_t need_mb = (bytes + overhead + (1u << 20) - 1) >> 20;
  std::fprintf(stderr,
               "gvx-brickstore: skipping %s: %s of %llu bytes%s does not fit the %llu MiB message "
               "limit; raise --max-message-mb to %llu or more\n",
               id.c_str(), what, (unsigned long long)bytes, how,
               (unsigned long long)(limit >> 20), (unsigned long long)need_mb);
}

}  // namespace

bool IsValidVolumeId(const std::string& id) {
  if (id.empty() || id.size() > 128) return false;
  for (size_t i = 0; i < id.size(); ++i)
    if (!IsIdChar(id[i], i == 0)) return false;
  return true;
}

VolumeCatalog::VolumeCatalog(std::string root, VolumeCatalogOptions options)
    : root_(std::move(root)), options_(std::move(options)) {
  if (!options_.open) options_.open = StoreReader::Open;
}

VolumeCatalog::FileStamp VolumeCatalog::StampOf(const struct stat& st) {
  FileStamp stamp;
  stamp.device = st.st_dev;
  stamp.inode = st.st_ino;
  stamp.size = st.st_size;
  stamp.mtime_ns = int64_t(st.st_mtim.tv_sec) * 1000000000 + st.st_mtim.tv_nsec;
  stamp.ctime_ns = int64_t(st.st_ctim.tv_sec) * 1000000000 + st.st_ctim.tv_nsec;
  return stamp;
}

VolumeCatalog::Entry VolumeCatalog::OpenEntry(const std::string& id, const FileStamp& stamp,
                                              bool replaces) const {
  const std::string name = id + kSuffix;
  Entry e;
  e.stamp = stamp;
  std::unique_ptr<StoreReader> reader;
  Status s;
  bool threw = false;
  try {
    s = options_.open(root_ + "/" + name, &reader);
  } catch (const std::exception&) {
    // A reader that throws on a crafted file (bad_alloc, length_error) must not end the
    // server. what() is not logged: it may quote the file's bytes.
    threw = true;
    reader.reset();
  }
  // The name is opened after it was stat-ed, and open() follows symlinks: if what the reader
  // opened is not the file stat-ed, the name changed in between. A regular file under the name
  // now that is the one opened is an ordinary replacement (served under its own stamp);
  // anything else (a symlink renamed onto the name, which may lead out of the root) is refused,
  // under a stamp no file has, so that the next lookup stats and opens the name anew.
  bool swapped = false;
  if (!threw && s.ok() &&
      (uint64_t(stamp.device) != reader->file_device() ||
       uint64_t(stamp.inode) != reader->file_inode())) {
    const std::string path = root_ + "/" + name;
    struct stat st;
    if (lstat(path.c_str(), &st) == 0 && S_ISREG(st.st_mode) &&
        uint64_t(st.st_dev) == reader->file_device() &&
        uint64_t(st.st_ino) == reader->file_inode()) {
      e.stamp = StampOf(st);
    } else {
      swapped = true;
      e.stamp.size = -1;
    }
  }
  if (threw) {
    std::fprintf(stderr, "gvx-brickstore: skipping %s: opening it failed (exception)\n",
                 name.c_str());
  } else if (!s.ok() && OutOfDescriptors(s)) {
    // Nothing is wrong with the file: remembered as refused under its stamp, it was never
    // served until it changed. A stamp no file has makes the next lookup or scan try again.
    e.stamp.size = -1;
    std::fprintf(stderr,
                 "gvx-brickstore: skipping %s for now: no file descriptor free (raise the open "
                 "file limit, ulimit -n)\n",
                 id.c_str());
  } else if (!s.ok()) {
    // The reader's reason (it names the file and says what is wrong with it, never quoting the
    // metadata): "not a valid store" alone hid a store the server's user may not read, as in
    // a container whose user is not the files' owner.
    std::fprintf(stderr, "gvx-brickstore: skipping %s: %s\n", id.c_str(), s.message().c_str());
  } else if (swapped) {
    std::fprintf(stderr,
                 "gvx-brickstore: skipping %s: its name was changed to another file while it "
                 "was opened\n",
                 id.c_str());
  } else if (!IsValidUtf8(reader->metadata_json())) {
    // GetVolume sends it as a protobuf string: no client could decode the response.
    std::fprintf(stderr, "gvx-brickstore: skipping %s: its metadata is not UTF-8\n", id.c_str());
  } else if (const uint64_t meta = reader->metadata_json().size();
             options_.max_message_bytes != 0 &&
             meta + kVolumeOverheadBytes > options_.max_message_bytes) {
    // GetVolume sends the metadata whole, even without the index: gRPC would refuse every
    // answer with an opaque RESOURCE_EXHAUSTED.
    LogOverLimit(id, "its metadata", "", meta, kVolumeOverheadBytes, options_.max_message_bytes);
  } else if (const uint64_t largest = LargestStored(*reader);
             options_.max_message_bytes != 0 &&
             largest + kBrickPayloadOverheadBytes > options_.max_message_bytes) {
    LogOverLimit(id, "a brick", " as stored", largest, kBrickPayloadOverheadBytes,
                 options_.max_message_bytes);
  } else {
    e.reader = std::shared_ptr<const StoreReader>(std::move(reader));
    std::fprintf(stderr, "gvx-brickstore: serving volume %s (%llu bricks)%s\n", id.c_str(),
                 (unsigned long long)e.reader->pyramid().total_bricks,
                 replaces ? ", its file replaced" : "");
  }
  return e;
}

size_t VolumeCatalog::Rescan() {
  std::lock_guard<std::mutex> scan_lock(scan_mu_);
  std::map<std::string, Entry> old;
  {
    std::lock_guard<std::mutex> lock(mu_);
    old = entries_;
  }
  std::map<std::string, Entry> next;
  // New and changed files, opened after the unchanged ones are counted (by id, for a stable
  // choice under max_stores): first the name's stamp, then whether it replaces a served reader.
  std::map<std::string, std::pair<FileStamp, bool>> changed;
  size_t bad_ids = 0, not_regular = 0;  // *.gvx names left out, counted for the log
  DIR* dir = opendir(root_.c_str());
  if (!dir) {
    std::fprintf(stderr, "gvx-brickstore: cannot read the root folder\n");
  } else {
    int dfd = dirfd(dir);
    while (struct dirent* de = readdir(dir)) {
      std::string name = de->d_name;
      if (name.empty() || name[0] == '.') continue;  // dotfiles: temporaries, ".", ".."
      if (name.size() <= kSuffixLen ||
          name.compare(name.size() - kSuffixLen, kSuffixLen, kSuffix) != 0)
        continue;
      std::string id = name.substr(0, name.size() - kSuffixLen);
      if (!IsValidVolumeId(id)) {
        ++bad_ids;
        continue;
      }
      struct stat st;
      if (fstatat(dfd, name.c_str(), &st, AT_SYMLINK_NOFOLLOW) != 0) continue;
      if (!S_ISREG(st.st_mode)) {  // no symlinks (they could lead outside the root)
        ++not_regular;
        continue;
      }
      const FileStamp stamp = StampOf(st);
      auto it = old.find(id);
      if (it != old.end() && it->second.stamp == stamp) {
        next[id] = it->second;
        continue;
      }
      changed[id] = {stamp, it != old.end() && it->second.reader != nullptr};
    }
    closedir(dir);
  }
  size_t served = 0;
  for (const auto& kv : next) served += kv.second.reader ? 1 : 0;
  size_t over_cap = 0;
  for (const auto& kv : changed) {
    // A new store beyond max_stores is left out of the map (so it is looked at again by the
    // next scan); one replacing a served reader takes that reader's place.
    if (options_.max_stores != 0 && served >= options_.max_stores && !kv.second.second) {
      ++over_cap;
      continue;
    }
    Entry e = OpenEntry(kv.first, kv.second.first, kv.second.second);
    served += e.reader ? 1 : 0;
    next[kv.first] = std::move(e);
  }
  if (over_cap != over_cap_logged_) {
    if (over_cap != 0)
      std::fprintf(stderr,
                   "gvx-brickstore: not serving %zu more stores: at most %zu are served, each "
                   "holding an open file (raise the open file limit, ulimit -n)\n",
                   over_cap, options_.max_stores);
    over_cap_logged_ = over_cap;
  }
  // Left out without a word, such a file was simply missing from ListVolumes. Counted, not
  // named: a name that is not an id may be a patient's, and the operator can list the folder.
  if (bad_ids != bad_ids_logged_ || not_regular != not_regular_logged_) {
    if (bad_ids != 0)
      std::fprintf(stderr,
                   "gvx-brickstore: not serving %zu *.gvx file(s) whose name is not a volume id "
                   "(1 to 128 of A-Z a-z 0-9 _ - ., not starting with '.'); rename them\n",
                   bad_ids);
    if (not_regular != 0)
      std::fprintf(stderr,
                   "gvx-brickstore: not serving %zu *.gvx name(s) that are not regular files "
                   "(symbolic links are not followed; copy or hard-link the store instead)\n",
                   not_regular);
    bad_ids_logged_ = bad_ids;
    not_regular_logged_ = not_regular;
  }
  for (const auto& kv : old)
    if (kv.second.reader && !next.count(kv.first))
      std::fprintf(stderr, "gvx-brickstore: volume %s removed\n", kv.first.c_str());
  std::lock_guard<std::mutex> lock(mu_);
  entries_ = std::move(next);
  last_scan_ = std::chrono::steady_clock::now();
  return served;
}

std::shared_ptr<const StoreReader> VolumeCatalog::Find(const std::string& id) {
  if (!IsValidVolumeId(id)) return nullptr;
  Entry known;
  bool is_known = false;
  bool rescan = false;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = entries_.find(id);
    if (it != entries_.end()) {
      known = it->second;
      is_known = true;
    } else {
      rescan = std::chrono::steady_clock::now() - last_scan_ >= options_.min_rescan_interval;
    }
  }
  if (!is_known) {
    if (!rescan) return nullptr;
    Rescan();
    std::lock_guard<std::mutex> lock(mu_);
    auto it = entries_.find(id);
    return it != entries_.end() ? it->second.reader : nullptr;
  }
  // A known id: serve the file that is under its name now. The path is built only from an id
  // that a scan found in the root, never from a request alone.
  const std::string path = root_ + "/" + id + kSuffix;
  struct stat st;
  if (lstat(path.c_str(), &st) != 0 || !S_ISREG(st.st_mode)) {
    // Gone (or no longer a regular file): forget it. Streams holding its reader finish.
    std::lock_guard<std::mutex> lock(mu_);
    auto it = entries_.find(id);
    if (it != entries_.end() && it->second.stamp == known.stamp) {
      if (it->second.reader)
        std::fprintf(stderr, "gvx-brickstore: volume %s removed\n", id.c_str());
      entries_.erase(it);
    }
    return nullptr;
  }
  const FileStamp stamp = StampOf(st);
  if (stamp == known.stamp) return known.reader;  // null: a refused file, unchanged
  // Replaced (or rewritten) since it was opened: open it outside the lock, so lookups of other
  // ids go on meanwhile. Two threads may both open it; either's reader is fine to serve.
  Entry fresh = OpenEntry(id, stamp, known.reader != nullptr);
  std::lock_guard<std::mutex> lock(mu_);
  auto it = entries_.find(id);
  if (it != entries_.end() && it->second.stamp == stamp) return it->second.reader;
  entries_[id] = fresh;
  return fresh.reader;
}

std::vector<std::pair<std::string, std::shared_ptr<const StoreReader>>> VolumeCatalog::List()
    const {
  std::vector<std::pair<std::string, std::shared_ptr<const StoreReader>>> out;
  std::lock_guard<std::mutex> lock(mu_);
  for (const auto& kv : entries_)
    if (kv.second.reader) out.emplace_back(kv.first, kv.second.reader);
  return out;
}

}  // namespace gvx
