// gvx-phantom --dims X,Y,Z [--dtype uint16] [--fov-mm F] [--seed S] [--quiet] -o NAME.raw
// Generates the CT-like torso phantom out-of-core (a few slices at a time) into NAME.raw and
// its sidecar NAME.raw.json, both written atomically (temporary file, then rename). The
// thread pool generates the next chunk of slices while a writer thread writes the last one.
// Progress on stderr is gvx-prefilter's (progress.h: a bar on a terminal, else a line at each
// tenth of the slices), then the final fsync is named; --quiet prints nothing but errors.
#include <strings.h>
#include <unistd.h>

#include <algorithm>
#include <cctype>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <new>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "brickstore/core/atomic_file.h"
#include "brickstore/core/cli_args.h"
#include "brickstore/core/brick_format.h"
#include "brickstore/core/json_writer.h"
#include "brickstore/core/phantom.h"
#include "brickstore/core/progress.h"
#include "brickstore/core/store_writer.h"

namespace {

// The usage text: on stdout with exit 0 when asked for (--help), else on stderr with exit 2.
int Usage(bool asked = false) {
  std::fprintf(asked ? stdout : stderr,
               "usage: gvx-phantom --dims X,Y,Z [--dtype uint8|int16|uint16|float32]\n"
               "         [--fov-mm F] [--seed S] [--quiet] -o NAME.raw\n"
               "--fov-mm F: the field of view across x, 0.001 to 1e6 mm (default 500)\n");
  return asked ? 0 : 2;
}

// A usage error: a line that names the problem, then the usage text (exit 2).
int UsageError(const std::string& problem) {
  std::fprintf(stderr, "gvx-phantom: %s\n", problem.c_str());
  return Usage();
}

}  // namespace

int main(int argc, char** argv) {
  gvx::PhantomOptions opt;
  std::string out;
  bool quiet = false, have_dims = false;
  std::set<std::string> given;  // options with a value: a second one would replace the first
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    const bool takes_value = a == "--dims" || a == "--dtype" || a == "--fov-mm" ||
                             a == "--seed" || a == "-o" || a == "--output";
    if (takes_value && !given.insert(a == "--output" ? "-o" : a).second)
      return UsageError(a + " given twice");
    if (a == "--dims" && i + 1 < argc) {
      // Parsed whole and bounded by what gvx-prefilter's raw reader takes (1 to 2^20 a side):
      // sscanf's %u read "-5" as 4294967291 (the run was killed for memory) and let "4x" or
      // trailing text through.
      const char* v = argv[++i];
      const char* p = v;
      bool good = true;
      for (int k = 0; k < 3 && good; ++k) {
        char* end = nullptr;
        errno = 0;
        const unsigned long long d = std::isdigit(static_cast<unsigned char>(*p))
                                         ? std::strtoull(p, &end, 10) : 0;
        good = d >= 1 && d <= (1u << 20) && errno == 0 && *end == (k < 2 ? ',' : '\0');
        if (good) opt.dims[k] = uint32_t(d);
        p = good ? end + 1 : p;
      }
      if (!good) {
        std::fprintf(stderr, "gvx-phantom: --dims wants X,Y,Z, whole numbers from 1 to %u, not "
                     "'%s'\n", 1u << 20, v);
        return 2;
      }
      have_dims = true;
    } else if (a == "--dtype" && i + 1 < argc) {
      if (!gvx::ParseDType(argv[++i], &opt.dtype)) {
        std::fprintf(stderr, "gvx-phantom: unsupported dtype '%s'\n", argv[i]);
        return 2;
      }
    } else if ((a == "--fov-mm" || a == "--seed") && i + 1 < argc) {
      // Parsed whole and decimal only: "abc" or "3x" is a usage error, not 0 or 3, and so are
      // " 5", "0x10" and "inf", which strtod alone takes.
      const char* v = argv[++i];
      const bool seed = a == "--seed";
      double x = 0;
      const bool decimal = gvx::DecimalNumber(v, &x);
      const bool in_range = seed ? x >= 0 && x <= 4294967295.0 && x == std::floor(x)
                                 : x >= 1e-3 && x <= 1e6;
      if (!decimal || !in_range) {
        // The field of view is held to 1 um .. 1 km: 1e300 made the spacing's product overflow
        // (the sidecar said "spacing": null) and 1e-300 made it 0, both written with exit 0
        // and unreadable by gvx-prefilter.
        std::fprintf(stderr, "gvx-phantom: %s wants %s, not '%s'\n", a.c_str(),
                     seed ? "a whole number from 0 to 2^32 - 1" : "a number of mm from 0.001 to 1e6", v);
        return 2;
      }
      if (seed) opt.seed = uint32_t(x);
      else opt.fov_mm = x;
    }
    else if ((a == "-o" || a == "--output") && i + 1 < argc) out = argv[++i];
    else if (a == "--quiet" || a == "-q") quiet = true;
    else if (a == "-h" || a == "--help") return Usage(true);
    else if (takes_value) return UsageError(a + " needs a value");
    else if (!a.empty() && a[0] == '-') return UsageError("unknown option " + a);
    else return UsageError("unexpected argument '" + a + "'");
  }
  if (!have_dims) return UsageError("no --dims given");
  if (out.empty()) return UsageError("no output given (-o NAME.raw)");
  // Before the long work: -o or its sidecar where no file can go (a folder, a FIFO) used to
  // fail after the whole volume was generated; an existing brick store, and a .json (the
  // sidecar of a volume beside it: -o scan.raw.json, or scan.json of scan.raw), were replaced
  // by raw voxels, exit 0, and the store or the scan lost.
  if (out.size() >= 5 && strcasecmp(out.c_str() + out.size() - 5, ".json") == 0) {
    std::fprintf(stderr, "gvx-phantom: -o %s names a .json file, where sidecars go; name the "
                 "volume NAME.raw\n", out.c_str());
    return 2;
  }
  for (const std::string& p : {out, out + ".json"}) {
    if (const gvx::Status rs = gvx::CheckReplaceable(p); !rs.ok()) {
      std::fprintf(stderr, "gvx-phantom: %s\n", rs.message().c_str());
      return 2;
    }
    char magic[8] = {};
    if (FILE* f = std::fopen(p.c_str(), "rb")) {
      const size_t n = std::fread(magic, 1, sizeof magic, f);
      std::fclose(f);
      if (n == sizeof magic && std::memcmp(magic, gvx::kStoreMagic, sizeof magic) == 0) {
        std::fprintf(stderr, "gvx-phantom: %s is a brick store; choose another name\n", p.c_str());
        return 2;
      }
    }
  }
  gvx::PhantomSource src(opt);
  const gvx::VolumeInfo& info = src.info();
  gvx::InstallTemporaryCleanupHandlers();
  const size_t slice = size_t(info.dims[0]) * info.dims[1] * gvx::DTypeSize(info.dtype);
  const uint32_t chunk = uint32_t(std::max<size_t>(1, std::min<size_t>(16, (128u << 20) / slice)));
  // Two buffers: the pool generates chunk i+1 while this writer thread writes chunk i. A slice
  // of the widest volumes is terabytes (2^20 x 2^20 voxels): that is refused with a message,
  // where an uncaught bad_alloc used to abort the run (exit 134, a core dump).
  std::vector<uint8_t> bufs[2];
  const double buf_bytes = double(slice) * chunk;
  const double machine_bytes = double(sysconf(_SC_PHYS_PAGES)) * double(sysconf(_SC_PAGESIZE));
  bool fits = !(machine_bytes > 0 && 2 * buf_bytes > machine_bytes);
  try {
    for (auto& b : bufs)
      if (fits) b.resize(slice * chunk);
  } catch (const std::bad_alloc&) {
    fits = false;
  }
  if (!fits) {
    std::fprintf(stderr, "gvx-phantom: out of memory: the generator holds 2 x %u slices of %ux%u "
                 "%s, %.3g GB, and this machine has %.3g GB\n", chunk, info.dims[0], info.dims[1],
                 gvx::DTypeName(info.dtype), 2 * buf_bytes / 1e9, machine_bytes / 1e9);
    return 1;
  }
  // The raw volume goes to a temporary beside `out` (removed on failure and on signals) and is
  // renamed once its sidecar is in place.
  gvx::AtomicFile raw;
  gvx::Status opened = raw.Open(out);
  if (!opened.ok()) { std::fprintf(stderr, "gvx-phantom: %s\n", opened.message().c_str()); return 1; }
  // A bar on a terminal, else a line at each tenth of the slices generated (progress.h).
  gvx::Progress progress(!quiet, "gvx-phantom", "phantom");
  std::thread writer;
  int cur = 0;
  for (uint32_t z = 0; z < info.dims[2] && raw.ok(); z += chunk) {
    const uint32_t n = std::min(chunk, info.dims[2] - z);
    src.ReadSlices(z, n, bufs[cur].data());
    if (writer.joinable()) writer.join();
    if (!raw.ok()) break;  // a failed write: stop generating, Commit() reports it
    // The writer thread is the file's only user while it runs (joined before the next one).
    writer = std::thread([&raw, &bufs, b = cur, bytes = slice * n] { raw.Write(bufs[b].data(), bytes); });
    cur ^= 1;
    progress.Update(z + n, info.dims[2]);
  }
  if (writer.joinable()) writer.join();
  if (raw.ok()) progress.Stage("syncing the volume to disk");
  // The volume's bytes reach the disk (the long part of its commit: seconds for a large one)
  // before its sidecar replaces an earlier one, so that a failed write (a full disk) or a
  // signal meanwhile leaves an earlier volume and its sidecar as they were, not the old volume
  // with the new sidecar or with none. Only the two renames below lie between them.
  const bool synced = raw.Sync();
  progress.Done();
  if (!synced) {
    const gvx::Status s = raw.Commit();  // reports the error and removes the temporary
    std::fprintf(stderr, "gvx-phantom: %s\n", s.message().c_str());
    return 1;
  }
  gvx::JsonWriter j;
  j.BeginObject();
  j.Key("dims").BeginArray().UInt(info.dims[0]).UInt(info.dims[1]).UInt(info.dims[2]).EndArray();
  j.Key("dtype").String(gvx::DTypeName(info.dtype));
  j.Key("spacing").BeginArray().Number(info.Spacing(0)).Number(info.Spacing(1)).Number(info.Spacing(2)).EndArray();
  j.Key("origin").BeginArray().Number(info.Origin(0)).Number(info.Origin(1)).Number(info.Origin(2)).EndArray();
  j.Key("direction").BeginArray();
  for (int k = 0; k < 9; ++k) j.Number(k % 4 == 0 ? 1 : 0);
  j.EndArray();
  j.Key("byte_order").String("little");
  j.Key("modality").String(info.modality);
  j.Key("description").String(info.description);
  j.Key("rescale").BeginObject().Key("slope").Number(info.rescale_slope).Key("intercept").Number(info.rescale_intercept).EndObject();
  j.Key("window").BeginObject().Key("center").Number(info.window_center).Key("width").Number(info.window_width).EndObject();
  j.EndObject();
  gvx::Status s;
  {
    // A signal between the two renames would leave the new sidecar beside the earlier volume:
    // it is held until both are done (a few milliseconds with the directory syncs).
    gvx::ScopedInterruptDeferral both_or_neither;
    s = gvx::WriteFileAtomically(out + ".json", j.str() + "\n");
    if (s.ok()) {
      s = raw.Commit();
      if (!s.ok()) std::remove((out + ".json").c_str());  // no sidecar without its volume
    }
  }
  if (!s.ok()) {
    std::fprintf(stderr, "gvx-phantom: %s\n", s.message().c_str());
    return 1;
  }
  if (!quiet)
    std::fprintf(stderr, "gvx-phantom: wrote %s (%ux%ux%u %s) and %s.json\n", out.c_str(),
                 info.dims[0], info.dims[1], info.dims[2], gvx::DTypeName(info.dtype), out.c_str());
  return 0;
}
