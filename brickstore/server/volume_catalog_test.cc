// Unit tests of VolumeCatalog: the id pattern, what a scan serves and what it skips (junk,
// files whose opening throws, stores with a brick over the send limit), and that a lookup
// serves the file under the id now (replaced by rename, removed).
#include "brickstore/server/volume_catalog.h"

#include <fcntl.h>
#include <gtest/gtest.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <fstream>
#include <functional>
#include <iterator>
#include <new>
#include <utility>
#include <vector>

#include "brickstore/core/crc32c.h"
#include "brickstore/core/phantom.h"
#include "brickstore/core/prefilter.h"

namespace gvx {
namespace {

// A fresh folder for one test's stores.
std::string MakeRoot(const char* what) {
  std::string root = ::testing::TempDir() + "/gvx_catalog_" + what + "_" + std::to_string(getpid());
  EXPECT_EQ(mkdir(root.c_str(), 0700), 0) << root;
  return root;
}

// A side^3 phantom store with bricks of `brick` voxels at `path`.
void WritePhantomStore(const std::string& path, uint32_t side = 16, uint32_t brick = 8,
                       uint32_t seed = PhantomOptions().seed) {
  PhantomOptions po;
  po.dims[0] = po.dims[1] = po.dims[2] = side;
  po.seed = seed;
  PhantomSource ph(po);
  PrefilterOptions pf;
  pf.brick_size = brick;
  ASSERT_TRUE(Prefilter(ph, path, pf, nullptr).ok()) << path;
}

TEST(VolumeCatalog, IdPattern) {
  EXPECT_TRUE(IsValidVolumeId("ct_chest-01.v2"));
  EXPECT_TRUE(IsValidVolumeId(std::string(128, 'a')));
  EXPECT_FALSE(IsValidVolumeId(std::string(129, 'a')));
  EXPECT_FALSE(IsValidVolumeId(""));
  EXPECT_FALSE(IsValidVolumeId(".."));
  EXPECT_FALSE(IsValidVolumeId(".hidden"));
  EXPECT_FALSE(IsValidVolumeId("../x"));
  EXPECT_FALSE(IsValidVolumeId("a/b"));
  EXPECT_FALSE(IsValidVolumeId("a\\b"));
  EXPECT_FALSE(IsValidVolumeId("a b"));
  EXPECT_FALSE(IsValidVolumeId(std::string("a\0b", 3)));
}

TEST(VolumeCatalog, SkipsJunk) {
  const std::string root = MakeRoot("test");
  std::ofstream(root + "/bad.gvx") << "not a store";
  std::ofstream(root + "/.x.gvx.tmp-1") << "GVXBRICK";
  ASSERT_EQ(symlink("/etc/passwd", (root + "/link.gvx").c_str()), 0);
  VolumeCatalogOptions options;
  options.min_rescan_interval = std::chrono::milliseconds(0);
  VolumeCatalog catalog(root, options);
  EXPECT_EQ(catalog.Rescan(), 0u);
  EXPECT_TRUE(catalog.List().empty());
  // A real store beside the junk is served, under its file name.
  WritePhantomStore(root + "/ct_ok.gvx");
  EXPECT_EQ(catalog.Rescan(), 1u);
  ASSERT_EQ(catalog.List().size(), 1u);
  EXPECT_EQ(catalog.List()[0].first, "ct_ok");
  ASSERT_NE(catalog.Find("ct_ok"), nullptr);
  EXPECT_EQ(catalog.Find("ct_ok")->header().dims[0], 16u);
  std::remove((root + "/ct_ok.gvx").c_str());
  EXPECT_EQ(catalog.Find("bad"), nullptr);
  EXPECT_EQ(catalog.Find("link"), nullptr);
  EXPECT_EQ(catalog.Find("../etc/passwd"), nullptr);
  std::remove((root + "/bad.gvx").c_str());
  std::remove((root + "/.x.gvx.tmp-1").c_str());
  std::remove((root + "/link.gvx").c_str());
  rmdir(root.c_str());
}

// A reader that throws while opening one file (as a crafted header once made StoreReader do)
// costs that file only: the scan goes on, serves the others, and does not retry the file
// until it changes.
TEST(VolumeCatalog, SkipsAFileWhoseOpeningThrows) {
  const std::string root = MakeRoot("throw");
  for (const char* name : {"/a_ok.gvx", "/boom.gvx", "/z_ok.gvx"}) WritePhantomStore(root + name);
  int boom_opens = 0;
  VolumeCatalogOptions options;
  options.min_rescan_interval = std::chrono::milliseconds(0);
  options.open = [&](const std::string& path, std::unique_ptr<StoreReader>* out) {
    if (path == root + "/boom.gvx") {
      ++boom_opens;
      throw std::bad_alloc();
    }
    return StoreReader::Open(path, out);
  };
  VolumeCatalog catalog(root, options);
  EXPECT_EQ(catalog.Rescan(), 2u);
  ASSERT_EQ(catalog.List().size(), 2u);
  EXPECT_EQ(catalog.List()[0].first, "a_ok");
  EXPECT_EQ(catalog.List()[1].first, "z_ok");
  EXPECT_EQ(catalog.Find("boom"), nullptr);  // a miss rescans; the file is remembered
  EXPECT_EQ(catalog.Rescan(), 2u);
  EXPECT_EQ(boom_opens, 1);
  for (const char* name : {"a_ok", "boom", "z_ok"})
    std::remove((root + "/" + name + ".gvx").c_str());
  rmdir(root.c_str());
}

// The one store under `root` (v.gvx) is served with a send limit of `limit` bytes and skipped
// with one byte less; then the store and the folder are removed.
void ExpectServedOnlyWithin(const std::string& root, uint64_t limit) {
  VolumeCatalogOptions options;
  options.max_message_bytes = limit;
  EXPECT_EQ(VolumeCatalog(root, options).Rescan(), 1u);
  options.max_message_bytes -= 1;
  VolumeCatalog tight(root, options);
  EXPECT_EQ(tight.Rescan(), 0u);
  EXPECT_EQ(tight.Find("v"), nullptr);
  std::remove((root + "/v.gvx").c_str());
  rmdir(root.c_str());
}

// A store is served only if its largest stored brick, with the message's other fields, fits
// the send limit: exactly at the limit it is, one byte less and it is skipped.
TEST(VolumeCatalog, SkipsAStoreWithABrickOverTheSendLimit) {
  const std::string root = MakeRoot("limit");
  WritePhantomStore(root + "/v.gvx", 64, 32);
  std::unique_ptr<StoreReader> r;
  ASSERT_TRUE(StoreReader::Open(root + "/v.gvx", &r).ok());
  uint64_t largest = 0;
  for (const BrickEntry& e : r->entries())
    if (!(e.flags & kConstant)) largest = std::max<uint64_t>(largest, e.stored_bytes);
  // Bricks large enough that the brick, not the metadata, is what meets the limit.
  ASSERT_GT(largest, r->metadata_json().size() + kVolumeOverheadBytes);
  ExpectServedOnlyWithin(root, largest + kBrickPayloadOverheadBytes);
}

// A store is served only if its metadata, with the rest of a GetVolume answer, fits the send
// limit: GetVolume sends it whole (even without the index), so otherwise every GetVolume of it
// failed with gRPC's own RESOURCE_EXHAUSTED.
TEST(VolumeCatalog, SkipsAStoreWithMetadataOverTheSendLimit) {
  const std::string root = MakeRoot("meta_limit");
  WritePhantomStore(root + "/v.gvx", 32, 16);
  std::unique_ptr<StoreReader> r;
  ASSERT_TRUE(StoreReader::Open(root + "/v.gvx", &r).ok());
  const uint64_t meta = r->metadata_json().size();
  ASSERT_GT(meta, 0u);
  ExpectServedOnlyWithin(root, meta + kVolumeOverheadBytes);
}

// At most max_stores are served (each holds an open file): the ones served stay, new ones
// beyond the cap are left out and taken once room is made, and a replaced one stays served.
TEST(VolumeCatalog, ServesAtMostMaxStores) {
  const std::string root = MakeRoot("cap");
  WritePhantomStore(root + "/a.gvx");
  WritePhantomStore(root + "/b.gvx");
  VolumeCatalogOptions options;
  options.min_rescan_interval = std::chrono::milliseconds(0);
  options.max_stores = 2;
  VolumeCatalog catalog(root, options);
  ASSERT_EQ(catalog.Rescan(), 2u);
  WritePhantomStore(root + "/c.gvx");
  EXPECT_EQ(catalog.Rescan(), 2u);
  EXPECT_EQ(catalog.Find("c"), nullptr);
  ASSERT_NE(catalog.Find("a"), nullptr);
  WritePhantomStore(root + "/b.gvx", 24);  // replaced: keeps its place
  EXPECT_EQ(catalog.Rescan(), 2u);
  ASSERT_NE(catalog.Find("b"), nullptr);
  EXPECT_EQ(catalog.Find("b")->header().dims[0], 24u);
  ASSERT_EQ(std::remove((root + "/a.gvx").c_str()), 0);
  ASSERT_NE(catalog.Find("c"), nullptr);  // a miss rescans: room now
  EXPECT_EQ(catalog.List().size(), 2u);
  for (const char* name : {"/b.gvx", "/c.gvx"}) std::remove((root + name).c_str());
  rmdir(root.c_str());
}

// A store that could not be opened for want of a file descriptor (EMFILE: the process's open
// file limit reached, say by many client connections) is not invalid: it was remembered as
// refused, under its unchanged stamp, and never served until its file changed. It is now
// opened again by the next lookup or scan.
TEST(VolumeCatalog, AStoreNotOpenedForWantOfDescriptorsIsRetried) {
  const std::string root = MakeRoot("emfile");
  WritePhantomStore(root + "/v.gvx", 16);
  VolumeCatalogOptions options;
  options.min_rescan_interval = std::chrono::hours(1);
  VolumeCatalog catalog(root, options);
  ASSERT_EQ(catalog.Rescan(), 1u);
  WritePhantomStore(root + "/v.gvx", 24);  // replaced: the next lookup opens it
  rlimit saved;
  ASSERT_EQ(getrlimit(RLIMIT_NOFILE, &saved), 0);
  const int lowest_free = dup(0);
  ASSERT_GE(lowest_free, 0);
  close(lowest_free);
  rlimit none_free = saved;
  none_free.rlim_cur = rlim_t(lowest_free);
  ASSERT_EQ(setrlimit(RLIMIT_NOFILE, &none_free), 0);
  std::shared_ptr<const StoreReader> r = catalog.Find("v");  // EMFILE
  ASSERT_EQ(setrlimit(RLIMIT_NOFILE, &saved), 0);
  ASSERT_EQ(r, nullptr);
  r = catalog.Find("v");  // the same file, unchanged, and descriptors to spare
  ASSERT_NE(r, nullptr);
  EXPECT_EQ(r->header().dims[0], 24u);
  EXPECT_EQ(catalog.Rescan(), 1u);
  std::remove((root + "/v.gvx").c_str());
  rmdir(root.c_str());
}

// A store replaced by rename under the same id (the writer's temporary renamed onto NAME.gvx)
// is served from its new file at the next lookup, with no rescan in between, and a removed one
// is gone at once; a reader taken before still reads the old file's bricks.
TEST(VolumeCatalog, FindServesTheFileUnderTheIdNow) {
  const std::string root = MakeRoot("replace");
  const std::string path = root + "/v.gvx";
  auto file_header_crc = [&] {  // CRC-32C of the file's header bytes [0, 508), read anew
    std::ifstream f(path, std::ios::binary);
    std::vector<char> header(kHeaderBytes);
    f.read(header.data(), header.size());
    EXPECT_TRUE(f.good());
    return Crc32c(header.data(), kHeaderBytes - 4);
  };
  PhantomOptions po;
  po.dims[0] = po.dims[1] = po.dims[2] = 16;
  PrefilterOptions pf;
  pf.brick_size = 8;
  {
    PhantomSource ph(po);
    ASSERT_TRUE(Prefilter(ph, path, pf, nullptr).ok());
  }
  const uint32_t old_crc = file_header_crc();
  VolumeCatalogOptions options;
  options.min_rescan_interval = std::chrono::hours(1);  // no rescan can explain what Find does
  VolumeCatalog catalog(root, options);
  ASSERT_EQ(catalog.Rescan(), 1u);
  std::shared_ptr<const StoreReader> old_reader = catalog.Find("v");
  ASSERT_NE(old_reader, nullptr);
  EXPECT_EQ(old_reader->header().header_crc32c, old_crc);
  EXPECT_EQ(catalog.Find("v"), old_reader);  // unchanged: the same reader
  const BrickKey key{0, 1, 1, 1};
  std::vector<uint8_t> old_brick(old_reader->brick_bytes());
  ASSERT_TRUE(old_reader->ReadBrick(key, old_brick.data()).ok());

  // Another store (other dims, seed and brick size) under the same name. Prefilter writes
  // `.v.gvx.tmp-PID-RANDOM` and renames it onto v.gvx.
  po.dims[0] = 24;
  po.seed = 99;
  pf.brick_size = 4;
  {
    PhantomSource ph(po);
    ASSERT_TRUE(Prefilter(ph, path, pf, nullptr).ok());
  }
  const uint32_t new_crc = file_header_crc();
  ASSERT_NE(new_crc, old_crc);
  std::shared_ptr<const StoreReader> new_reader = catalog.Find("v");
  ASSERT_NE(new_reader, nullptr);
  EXPECT_NE(new_reader, old_reader);
  EXPECT_EQ(new_reader->header().header_crc32c, new_crc);
  EXPECT_EQ(new_reader->header().dims[0], 24u);
  EXPECT_EQ(new_reader->header().brick_size, 4u);
  EXPECT_EQ(catalog.Find("v"), new_reader);
  ASSERT_EQ(catalog.List().size(), 1u);
  EXPECT_EQ(catalog.List()[0].second, new_reader);

  // Removed: gone at once, from lookups and from the list.
  ASSERT_EQ(std::remove(path.c_str()), 0);
  EXPECT_EQ(catalog.Find("v"), nullptr);
  EXPECT_TRUE(catalog.List().empty());

  // The reader taken before the replacement still reads the old file's bricks, whole.
  EXPECT_EQ(old_reader->header().header_crc32c, old_crc);
  EXPECT_EQ(old_reader->header().dims[0], 16u);
  std::vector<uint8_t> again(old_reader->brick_bytes());
  ASSERT_TRUE(old_reader->ReadBrick(key, again.data()).ok());
  EXPECT_EQ(again, old_brick);
  for (uint64_t i = 0; i < old_reader->pyramid().entry_count(); ++i) {
    std::vector<uint8_t> stored;
    EXPECT_TRUE(old_reader->ReadStored(old_reader->pyramid().KeyOf(i), &stored).ok()) << i;
  }
  rmdir(root.c_str());
}

// A store rewritten in place (same inode) with another of the same size, its mtime put back
// (a restore, `touch -r`, a copy tool that keeps times): inode, size and mtime all stayed, so
// the old reader was served for ever, its header CRC vouching for a file that no longer had it
// and every brick failing its CRC. The change time, which no caller can set, tells.
TEST(VolumeCatalog, FindServesAFileRewrittenInPlaceWithItsMtimePutBack) {
  const std::string root = MakeRoot("inplace");
  const std::string path = root + "/v.gvx", other = root + "/.other";
  WritePhantomStore(path);
  WritePhantomStore(other, 16, 8, 99);  // the same geometry and size, other voxels
  VolumeCatalogOptions options;
  options.min_rescan_interval = std::chrono::hours(1);
  VolumeCatalog catalog(root, options);
  ASSERT_EQ(catalog.Rescan(), 1u);
  std::shared_ptr<const StoreReader> old_reader = catalog.Find("v");
  ASSERT_NE(old_reader, nullptr);
  struct stat before;
  ASSERT_EQ(stat(path.c_str(), &before), 0);
  std::string bytes;
  {
    std::ifstream in(other, std::ios::binary);
    bytes.assign(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
  }
  ASSERT_EQ(bytes.size(), size_t(before.st_size));
  {
    std::fstream out(path, std::ios::in | std::ios::out | std::ios::binary);  // no truncation
    out.write(bytes.data(), std::streamsize(bytes.size()));
    ASSERT_TRUE(out.good());
  }
  const struct timespec times[2] = {before.st_atim, before.st_mtim};
  ASSERT_EQ(utimensat(AT_FDCWD, path.c_str(), times, 0), 0);
  struct stat after;
  ASSERT_EQ(stat(path.c_str(), &after), 0);
  ASSERT_EQ(after.st_ino, before.st_ino);
  ASSERT_EQ(after.st_mtim.tv_nsec, before.st_mtim.tv_nsec);
  std::shared_ptr<const StoreReader> now = catalog.Find("v");
  ASSERT_NE(now, nullptr);
  EXPECT_NE(now, old_reader);
  EXPECT_NE(now->header().header_crc32c, old_reader->header().header_crc32c);
  std::vector<uint8_t> brick(now->brick_bytes());
  EXPECT_TRUE(now->ReadBrick(BrickKey{0, 1, 1, 1}, brick.data()).ok());
  std::remove(path.c_str());
  std::remove(other.c_str());
  rmdir(root.c_str());
}

// A known file replaced by one the reader refuses is no longer served, and the refusal is
// remembered (not re-opened on every lookup) until the file changes again.
TEST(VolumeCatalog, FindStopsServingAFileReplacedByJunk) {
  const std::string root = MakeRoot("junk");
  WritePhantomStore(root + "/v.gvx");
  int opens = 0;
  VolumeCatalogOptions options;
  options.min_rescan_interval = std::chrono::hours(1);
  options.open = [&](const std::string& path, std::unique_ptr<StoreReader>* out) {
    ++opens;
    return StoreReader::Open(path, out);
  };
  VolumeCatalog catalog(root, options);
  ASSERT_EQ(catalog.Rescan(), 1u);
  ASSERT_NE(catalog.Find("v"), nullptr);
  EXPECT_EQ(opens, 1);
  std::ofstream(root + "/.v.gvx.tmp-1") << "not a store";
  ASSERT_EQ(std::rename((root + "/.v.gvx.tmp-1").c_str(), (root + "/v.gvx").c_str()), 0);
  EXPECT_EQ(catalog.Find("v"), nullptr);
  EXPECT_EQ(catalog.Find("v"), nullptr);
  EXPECT_EQ(opens, 2);
  EXPECT_TRUE(catalog.List().empty());
  std::remove((root + "/v.gvx").c_str());
  rmdir(root.c_str());
}

// The catalog serves the file it stat-ed under the root, never what the name leads to when it
// is opened: a symlink renamed onto the name between the stat and the open (here by the open
// hook, so the race is certain) served a store outside the root, listed after a scan, and after
// a lookup served for as long as the stat-ed file was put back unchanged. A regular store
// renamed onto the name in that moment (an ordinary replacement) is served, under its own stamp.
TEST(VolumeCatalog, ServesOnlyTheFileItStatted) {
  const std::string root = MakeRoot("swap");
  const std::string v = root + "/v.gvx", outside = root + "_outside.gvx";
  WritePhantomStore(v, 16);
  WritePhantomStore(outside, 24);
  auto rename_or_fail = [](const std::string& from, const std::string& to) {
    ASSERT_EQ(std::rename(from.c_str(), to.c_str()), 0) << from << " -> " << to;
  };
  auto link_outside_onto_v = [&] {
    ASSERT_EQ(symlink(outside.c_str(), (root + "/.link").c_str()), 0);
    rename_or_fail(root + "/.link", v);
  };
  // What the next open does instead of StoreReader::Open alone (once).
  std::function<Status(const std::string&, std::unique_ptr<StoreReader>*)> next_open;
  int opens = 0;
  VolumeCatalogOptions options;
  options.min_rescan_interval = std::chrono::hours(1);
  options.open = [&](const std::string& path, std::unique_ptr<StoreReader>* out) {
    ++opens;
    if (next_open) return std::exchange(next_open, nullptr)(path, out);
    return StoreReader::Open(path, out);
  };
  VolumeCatalog catalog(root, options);

  // A scan: the symlink comes between its stat and its open.
  next_open = [&](const std::string& path, std::unique_ptr<StoreReader>* out) {
    link_outside_onto_v();
    return StoreReader::Open(path, out);
  };
  EXPECT_EQ(catalog.Rescan(), 0u);
  EXPECT_TRUE(catalog.List().empty());

  // A lookup of a known id whose file changed: the symlink comes between its stat and its
  // open, and the stat-ed file is put back after.
  ASSERT_EQ(std::remove(v.c_str()), 0);
  WritePhantomStore(v, 16);
  ASSERT_EQ(catalog.Rescan(), 1u);
  WritePhantomStore(v, 32);  // renamed onto v.gvx: another inode
  next_open = [&](const std::string& path, std::unique_ptr<StoreReader>* out) {
    rename_or_fail(v, root + "/.keep");
    link_outside_onto_v();
    Status s = StoreReader::Open(path, out);
    rename_or_fail(root + "/.keep", v);
    return s;
  };
  std::shared_ptr<const StoreReader> r = catalog.Find("v");
  EXPECT_TRUE(r == nullptr) << "served the store outside the root";
  r = catalog.Find("v");  // the file stat-ed then, unchanged since
  ASSERT_NE(r, nullptr);
  EXPECT_EQ(r->header().dims[0], 32u) << "served the store outside the root";

  // An ordinary replacement in that moment: the new store, and no re-open at the next lookup.
  WritePhantomStore(root + "/.next", 40);
  WritePhantomStore(v, 16);
  next_open = [&](const std::string& path, std::unique_ptr<StoreReader>* out) {
    rename_or_fail(root + "/.next", v);
    return StoreReader::Open(path, out);
  };
  r = catalog.Find("v");
  ASSERT_NE(r, nullptr);
  EXPECT_EQ(r->header().dims[0], 40u);
  const int opened = opens;
  EXPECT_TRUE(catalog.Find("v") == r);
  EXPECT_EQ(opens, opened);
  std::remove(v.c_str());
  std::remove(outside.c_str());
  rmdir(root.c_str());
}

}  // namespace
}  // namespace gvx
