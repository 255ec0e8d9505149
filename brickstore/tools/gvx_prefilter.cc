// gvx-prefilter INPUT -o OUT.gvx [--brick N] [--codec none|lz4|zstd] [--level L]
//                [--memory-gb X] [--threads N] [--no-extremes] [--keep-phi] [--vdb-grid NAME]
//                [--series NUMBER] [--quiet]
// Pre-filters a scan into a brick store: the mean pyramid and, unless --no-extremes, the max and
// min pyramids for MIP/MinIP (a version-2 store; --no-extremes writes version 1). Exit 0 on
// success; 1 on bad input or a failed write (message names the file and the problem, nothing is
// left behind, an earlier store at OUT is kept); 2 on bad usage.
#include <unistd.h>

#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <new>
#include <set>
#include <string>

#include "brickstore/core/atomic_file.h"
#include "brickstore/core/cli_args.h"
#include "brickstore/core/prefilter.h"
#include "brickstore/core/thread_pool.h"
#include "brickstore/readers/input.h"

namespace {

// The usage text: on stdout with exit 0 when asked for (--help), else on stderr with exit 2,
// after a line that names the problem.
int Usage(bool asked = false) {
  std::fprintf(asked ? stdout : stderr,
               "usage: gvx-prefilter INPUT -o OUT.gvx [--brick N] [--codec none|lz4|zstd]\n"
               "         [--level L] [--memory-gb X] [--threads N] [--no-extremes]\n"
               "         [--keep-phi] [--vdb-grid NAME] [--series NUMBER] [--quiet]\n"
               "--brick N: 4..256 voxels (default 32); --level L: zstd level 1..22\n"
               "--no-extremes: the mean pyramid only (no max/min pyramids for MIP/MinIP)\n"
               "INPUT: a raw file with INPUT.json, .nii/.nii.gz, .nrrd/.nhdr, .mha/.mhd,\n"
               "       .vdb, or a DICOM folder\n");
  return asked ? 0 : 2;
}

int UsageError(const std::string& problem) {
  std::fprintf(stderr, "gvx-prefilter: %s\n", problem.c_str());
  return Usage();
}

}  // namespace

int main(int argc, char** argv) {
  std::string input, output;
  gvx::PrefilterOptions opt;
  gvx::InputOptions in_opt;
  opt.progress = true;
  int threads = 0;
  std::set<std::string> given;  // options with a value: a second one would replace the first
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    auto next = [&]() -> const char* {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "gvx-prefilter: %s needs a value\n", a.c_str());
        std::exit(2);
      }
      if (!given.insert(a == "--output" ? "-o" : a).second) {
        std::fprintf(stderr, "gvx-prefilter: %s given twice\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    // A number option's value, parsed whole (no trailing text) and within [lo, hi]; else exit 2.
    // Decimal only: digits, a sign, a point and an exponent (strtod alone also takes leading
    // spaces, hexadecimal such as "0x10", and "inf").
    auto number = [&](double lo, double hi, bool whole) -> double {
      const char* v = next();
      double x = 0;
      if (!gvx::DecimalNumber(v, &x) || x < lo || x > hi || (whole && x != std::floor(x))) {
        std::fprintf(stderr, "gvx-prefilter: %s wants %s in [%g, %g], not '%s'\n", a.c_str(),
                     whole ? "a whole number" : "a number", lo, hi, v);
        std::exit(2);
      }
      return x;
    };
    if (a == "-o" || a == "--output") output = next();
    else if (a == "--brick") opt.brick_size = uint32_t(number(4, 256, true));
    else if (a == "--codec") {
      std::string c = next();
      if (c == "none") opt.codec = gvx::Codec::kNone;
      else if (c == "lz4") opt.codec = gvx::Codec::kLz4;
      else if (c == "zstd") opt.codec = gvx::Codec::kZstd;
      else { std::fprintf(stderr, "gvx-prefilter: unknown codec '%s'\n", c.c_str()); return 2; }
    } else if (a == "--level") opt.codec_level = int(number(1, 22, true));
    else if (a == "--memory-gb") opt.memory_gb = number(1e-3, 1 << 20, false);
    else if (a == "--threads") threads = int(number(1, 4096, true));
    else if (a == "--no-extremes") opt.extremes = false;
    else if (a == "--keep-phi") in_opt.keep_phi = true;
    else if (a == "--vdb-grid") in_opt.vdb_grid = next();
    else if (a == "--series") in_opt.dicom_series = next();
    else if (a == "--quiet" || a == "-q") opt.progress = false;
    else if (a == "-h" || a == "--help") return Usage(true);
    else if (!a.empty() && a[0] == '-') return UsageError("unknown option " + a);
    else if (input.empty()) input = a;
    else return UsageError("one INPUT only: '" + input + "' and '" + a + "'");
  }
  if (input.empty()) return UsageError("no INPUT given");
  if (output.empty()) return UsageError("no output given (-o OUT.gvx)");
  if (opt.memory_gb <= 0) { std::fprintf(stderr, "gvx-prefilter: --memory-gb must be > 0\n"); return 2; }
  if (threads > 0) gvx::ThreadPool::SetDefaultThreads(threads);
  gvx::InstallTemporaryCleanupHandlers();

  // The store must not replace the scan it is made from, nor any file the scan is read from.
  if (const gvx::Status ns = gvx::CheckOutputIsNotInput(input, output); !ns.ok()) {
    std::fprintf(stderr, "gvx-prefilter: %s\n", ns.message().c_str());
    return 2;
  }
  if (const gvx::Status rs = gvx::CheckReplaceable(output); !rs.ok()) {
    std::fprintf(stderr, "gvx-prefilter: %s\n", rs.message().c_str());
    return 2;
  }

  // The output's folder is tried before the input is opened (a large DICOM folder can take
  // minutes to read): a temporary is created there and removed again, so a missing or
  // unwritable folder, or a read-only file system, is named at once, as the write would name it.
  {
    std::string probe;
    int slot = -1;
    const int fd = gvx::CreateTemporaryFile(output, 0600, &probe, &slot);
    if (fd < 0) {
      std::fprintf(stderr, "gvx-prefilter: %s: cannot create output: %s\n", output.c_str(),
                   std::strerror(errno));
      return 1;
    }
    close(fd);
    unlink(probe.c_str());
    gvx::UnregisterTemporaryFile(slot);
  }

  std::unique_ptr<gvx::SlabSource> src;
  gvx::PrefilterStats stats;
  gvx::Status s;
  try {
    s = gvx::OpenInput(input, in_opt, &src);
    if (!s.ok()) {
      std::fprintf(stderr, "gvx-prefilter: %s\n", s.message().c_str());
      return 1;
    }
    // Printed with --quiet too: an assumed spacing must not pass for a measured one.
    for (const std::string& note : src->info().notes)
      std::fprintf(stderr, "gvx-prefilter: note: %s\n", note.c_str());
    s = gvx::Prefilter(*src, output, opt, &stats);
  } catch (const std::bad_alloc&) {
    // A reader that decodes its format whole at open (.nii.gz, compressed MetaImage) asks for
    // the whole image's memory; the writer's temporary is gone with the unwound stack.
    std::fprintf(stderr, "gvx-prefilter: %s: out of memory (a .nii.gz or compressed MetaImage "
                 "is decoded whole: decompress it first)\n", input.c_str());
    return 1;
  }
  if (!s.ok()) {
    std::fprintf(stderr, "gvx-prefilter: %s\n", s.message().c_str());
    return 1;
  }
  const gvx::VolumeInfo& info = src->info();
  std::fprintf(stderr,
               "gvx-prefilter: %ux%ux%u %s -> %s: %llu bricks (%llu constant), %.1f MB stored, "
               "%.2f s, %.0f MB/s\n",
               info.dims[0], info.dims[1], info.dims[2], gvx::DTypeName(info.dtype),
               output.c_str(), (unsigned long long)stats.total_bricks,
               (unsigned long long)stats.constant_bricks, stats.file_bytes / 1e6, stats.seconds,
               stats.input_bytes / 1e6 / (stats.seconds > 0 ? stats.seconds : 1));
  if (stats.variants > 1)
    std::fprintf(stderr,
                 "gvx-prefilter: max/min pyramids: %llu bricks (%llu constant), %.1f MB of "
                 "payload (included above)\n",
                 (unsigned long long)stats.extreme_bricks,
                 (unsigned long long)stats.extreme_constant_bricks,
                 stats.extreme_stored_bytes / 1e6);
  return 0;
}
