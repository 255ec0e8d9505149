// gvx-inspect STORE [--json | --verify | --extract LEVEL [--variant mean|max|min] -o level.raw]
// Prints a store's metadata (human or JSON), extracts one level of one pyramid as raw voxels
// (x fastest, native dtype, written atomically), or verifies every payload (its checksum, and
// that it decodes to exactly one brick). A store that fails any check, or whose sizes this
// machine cannot allocate, is exit status 1 with a message, never a crash.
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <nlohmann/json.hpp>
#include <string>
#include <mutex>
#include <new>
#include <exception>
#include <vector>

#include "brickstore/core/atomic_file.h"
#include "brickstore/core/cli_args.h"
#include "brickstore/core/store_reader.h"
#include "brickstore/core/thread_pool.h"

namespace {

// The usage: on stdout for --help (exit 0), on stderr for a usage error (exit 2).
int Usage(std::FILE* to = stderr) {
  std::fprintf(to,
               "usage: gvx-inspect STORE [--json | --verify |\n"
               "         --extract LEVEL [--variant mean|max|min] -o OUT.raw]\n"
               "with no option: a summary of the store; --json: its metadata and geometry\n"
               "--verify: reads every brick (checksum, and that it decodes to one brick)\n"
               "--extract LEVEL: one level (0 = full resolution) of the --variant pyramid\n"
               "  (default mean) as raw voxels (x fastest, native dtype), written atomically\n"
               "  to -o, --output\n"
               "one of --json, --verify and --extract at a time\n"
               "-h, --help: this text, on stdout\n"
               "exit: 0 done, 2 bad usage, 1 failure (store, memory, write)\n");
  return 2;
}

// The deepest metadata Describe takes: nlohmann copies and dumps a value recursively, so a
// crafted store's 100,000 nested arrays overflowed the stack. The writer's is 3 deep.
constexpr int kMaxMetadataDepth = 64;

// Whether JSON text nests arrays and objects at most `limit` deep (brackets inside strings
// skipped; an unbalanced text is left to the parser to refuse).
bool NestsAtMost(const std::string& s, int limit) {
  int depth = 0;
  bool in_string = false;
  for (size_t i = 0; i < s.size(); ++i) {
    const char c = s[i];
    if (in_string) {
      if (c == '\\') ++i;
      else if (c == '"') in_string = false;
    } else if (c == '"') {
      in_string = true;
    } else if (c == '[' || c == '{') {
      if (++depth > limit) return false;
    } else if (c == ']' || c == '}') {
      --depth;
    }
  }
  return true;
}

nlohmann::json Describe(const gvx::StoreReader& r) {
  // Metadata that is not a JSON object (not JSON, too deep, an array or a number) is left out,
  // with a word: the header holds everything the summary needs. An array made `meta["dims"]`
  // throw ("failed (exception)").
  nlohmann::json meta;
  if (NestsAtMost(r.metadata_json(), kMaxMetadataDepth))
    meta = nlohmann::json::parse(r.metadata_json(), nullptr, false);
  if (!meta.is_object()) {
    std::fprintf(stderr, "gvx-inspect: warning: the store's metadata is not a JSON object (nested "
                 "at most %d deep); described from the header alone\n", kMaxMetadataDepth);
    meta = nlohmann::json::object();
  }
  const gvx::PyramidGeometry& p = r.pyramid();
  nlohmann::json j = meta;
  const gvx::VolumeInfo& v = r.info();
  j["dims"] = {v.dims[0], v.dims[1], v.dims[2]};
  j["dtype"] = gvx::DTypeName(v.dtype);
  j["spacing"] = {v.Spacing(0), v.Spacing(1), v.Spacing(2)};
  j["patient_matrix"] = std::vector<double>(v.patient_matrix, v.patient_matrix + 16);
  j["brick_size"] = p.brick_size;
  j["apron"] = p.apron;
  j["levels"] = nlohmann::json::array();
  for (uint32_t l = 0; l < p.num_levels; ++l) {
    const auto& g = p.levels[l];
    j["levels"].push_back({{"dims", {g.dims[0], g.dims[1], g.dims[2]}},
                           {"bricks", {g.bricks[0], g.bricks[1], g.bricks[2]}}});
  }
  j["version"] = r.header().version;
  j["variants"] = nlohmann::json::array();
  for (uint32_t v = 0; v < r.variants(); ++v)
    j["variants"].push_back(gvx::VariantName(gvx::BrickVariant(v)));
  // The mean pyramid's bricks, then the max and min pyramids' own (levels >= 1; their level-0
  // entries are the mean's).
  auto count = [&](uint64_t from, uint64_t to) {
    uint64_t constant = 0, stored = 0, stored_bytes = 0;
    for (uint64_t i = from; i < to; ++i) {
      const gvx::BrickEntry& e = r.entry(i);
      if (e.flags & gvx::kConstant) ++constant;
      else { ++stored; stored_bytes += e.stored_bytes; }
    }
    return nlohmann::json{{"total", to - from}, {"constant", constant}, {"stored", stored},
                          {"stored_bytes", stored_bytes}};
  };
  j["brick_counts"] = count(0, p.total_bricks);
  if (r.variants() > 1) {
    nlohmann::json x = {{"total", 0}, {"constant", 0}, {"stored", 0}, {"stored_bytes", 0}};
    for (uint32_t v = 1; v < r.variants(); ++v) {
      nlohmann::json c = count(v * p.total_bricks + p.levels[0].count(), (v + 1) * p.total_bricks);
      for (const char* k : {"total", "constant", "stored", "stored_bytes"})
        x[k] = x[k].get<uint64_t>() + c[k].get<uint64_t>();
    }
    j["extreme_brick_counts"] = x;
  } else {
    j.erase("extreme_brick_counts");
  }
  j["file_bytes"] = r.file_bytes();
  j["value_range"] = {v.value_min, v.value_max};
  return j;
}

int Extract(const gvx::StoreReader& r, uint32_t level, gvx::BrickVariant variant,
            const std::string& out) {
  const gvx::PyramidGeometry& p = r.pyramid();
  if (level >= p.num_levels) {
    std::fprintf(stderr, "gvx-inspect: level %u out of range (store has %u levels)\n", level,
                 p.num_levels);
    return 1;
  }
  if (uint32_t(variant) >= r.variants()) {
    std::fprintf(stderr, "gvx-inspect: the store has no %s pyramid (written --no-extremes?)\n",
                 gvx::VariantName(variant));
    return 1;
  }
  const auto& g = p.levels[level];
  const size_t bpv = gvx::DTypeSize(r.info().dtype);
  const uint32_t N = p.brick_size, A = p.apron, S = p.stored_side();
  // A temporary beside `out`, renamed at the end; removed on failure and by the signal handlers
  // (main installs them).
  gvx::AtomicFile file;
  gvx::Status opened = file.Open(out);
  if (!opened.ok()) { std::fprintf(stderr, "gvx-inspect: %s\n", opened.message().c_str()); return 1; }
  const size_t row_bytes = size_t(g.dims[0]) * bpv;
  // One brick row (in z) at a time: N slices of the level.
  std::vector<uint8_t> slab(size_t(g.dims[0]) * g.dims[1] * N * bpv);
  for (uint32_t bz = 0; bz < g.bricks[2]; ++bz) {
    const uint32_t z0 = bz * N, nz = std::min(N, g.dims[2] - z0);
    std::string err;
    std::mutex mu;
    gvx::ParallelFor(0, int64_t(g.bricks[0]) * g.bricks[1], [&](int64_t b) {
      uint32_t bx = uint32_t(b % g.bricks[0]), by = uint32_t(b / g.bricks[0]);
      std::vector<uint8_t> brick(r.brick_bytes());
      const gvx::BrickKey key = gvx::BrickKey{level, bx, by, bz, variant}.Canonical();
      gvx::Status s = r.ReadBrick(key, brick.data());
      if (!s.ok()) { std::lock_guard<std::mutex> l(mu); err = s.message(); return; }
      const uint32_t x0 = bx * N, y0 = by * N;
      const uint32_t nx = std::min(N, g.dims[0] - x0), ny = std::min(N, g.dims[1] - y0);
      for (uint32_t k = 0; k < nz; ++k)
        for (uint32_t j = 0; j < ny; ++j) {
          const uint8_t* src = brick.data() + ((size_t(k + A) * S + (j + A)) * S + A) * bpv;
          uint8_t* dst = slab.data() + ((size_t(k) * g.dims[1] + (y0 + j)) * g.dims[0] + x0) * bpv;
          std::memcpy(dst, src, nx * bpv);
        }
    });
    if (!err.empty()) {
      std::fprintf(stderr, "gvx-inspect: %s\n", err.c_str());
      return 1;
    }
    file.Write(slab.data(), row_bytes * g.dims[1] * nz);
  }
  gvx::Status s = file.Commit();
  if (!s.ok()) { std::fprintf(stderr, "gvx-inspect: %s\n", s.message().c_str()); return 1; }
  return 0;
}

}  // namespace

int Main(int argc, char** argv) {
  std::string store, out;
  bool json = false, verify = false;
  int extract = -1;
  gvx::BrickVariant variant = gvx::BrickVariant::kMean;
  bool have_variant = false;
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    auto next = [&]() -> const char* {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "gvx-inspect: %s needs a value\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--json") json = true;
    else if (a == "--variant") {
      std::string v = next();
      have_variant = true;
      if (v == "mean") variant = gvx::BrickVariant::kMean;
      else if (v == "max") variant = gvx::BrickVariant::kMax;
      else if (v == "min") variant = gvx::BrickVariant::kMin;
      else {
        std::fprintf(stderr, "gvx-inspect: --variant: unknown value '%s' (one of mean, max or min)\n",
                     v.c_str());
        return 2;
      }
    }
    else if (a == "--verify") verify = true;
    else if (a == "--extract") {
      // A whole, non-negative level number: "x" or "-1" is a usage error, not level 0.
      const char* v = next();
      char* end = nullptr;
      const unsigned long l = std::strtoul(v, &end, 10);
      if (!*v || *end || v[0] == '-' || l > 64) {
        std::fprintf(stderr, "gvx-inspect: --extract wants a level number (0 = full resolution), not '%s'\n", v);
        return 2;
      }
      extract = int(l);
    }
    else if (a == "-o" || a == "--output") out = next();
    else if (a == "-h" || a == "--help") { Usage(stdout); return 0; }
    else if (!a.empty() && a[0] == '-') {
      std::fprintf(stderr, "gvx-inspect: unknown option %s\n", a.c_str());
      return Usage();
    }
    else if (store.empty()) store = a;
    else {
      std::fprintf(stderr, "gvx-inspect: one STORE only: '%s' and '%s' given\n", store.c_str(),
                   a.c_str());
      return Usage();
    }
  }
  if (store.empty()) {
    std::fprintf(stderr, "gvx-inspect: no STORE given\n");
    return Usage();
  }
  // Each does one thing: the rest would be dropped without a word (--verify beside --extract
  // verified nothing, --json beside --verify printed no JSON).
  if (int(json) + int(verify) + int(extract >= 0) > 1) {
    std::fprintf(stderr, "gvx-inspect: give one of --json, --verify or --extract\n");
    return 2;
  }
  if (extract >= 0 && out.empty()) {
    std::fprintf(stderr, "gvx-inspect: --extract needs -o OUT.raw\n");
    return 2;
  }
  if (extract < 0 && (have_variant || !out.empty())) {
    std::fprintf(stderr, "gvx-inspect: %s goes with --extract\n", have_variant ? "--variant" : "-o");
    return 2;
  }
  std::unique_ptr<gvx::StoreReader> r;
  gvx::Status s = gvx::StoreReader::Open(store, &r);
  if (!s.ok()) { std::fprintf(stderr, "gvx-inspect: %s\n", s.message().c_str()); return 1; }
  if (extract >= 0) {
    // The store is read to the end of the extraction; renamed over it, the level replaced it.
    if (gvx::SameFile(out, store)) {
      std::fprintf(stderr, "gvx-inspect: -o %s is the STORE: it would be overwritten\n",
                   out.c_str());
      return 2;
    }
    gvx::InstallTemporaryCleanupHandlers();
    return Extract(*r, uint32_t(extract), variant, out);
  }
  if (verify) {
    // ReadBrick checks the CRC and then decodes: a payload whose CRC matches but that is not
    // one brick (a zstd frame of another size, a short lz4 block) fails here too.
    std::vector<uint8_t> brick(r->brick_bytes());
    uint64_t n = 0;
    for (uint64_t i = 0; i < r->entries().size(); ++i) {
      const gvx::BrickKey k = r->pyramid().KeyOf(i);
      if (k.level == 0 && k.variant != gvx::BrickVariant::kMean) continue;  // the mean's
      s = r->ReadBrick(k, brick.data());
      if (!s.ok()) { std::fprintf(stderr, "gvx-inspect: %s\n", s.message().c_str()); return 1; }
      ++n;
    }
    std::printf("%s: %llu bricks verified\n", store.c_str(), (unsigned long long)n);
    return 0;
  }
  nlohmann::json j = Describe(*r);
  if (json) {
    std::printf("%s\n", j.dump(2).c_str());
  } else {
    const auto& v = r->info();
    std::printf("%s\n  dims %ux%ux%u %s, spacing %.4g x %.4g x %.4g mm\n", store.c_str(),
                v.dims[0], v.dims[1], v.dims[2], gvx::DTypeName(v.dtype), v.Spacing(0),
                v.Spacing(1), v.Spacing(2));
    std::printf("  %u levels, brick %u (+%u apron), %s bricks (%s constant), %.1f MB\n",
                r->pyramid().num_levels, r->pyramid().brick_size, r->pyramid().apron,
                j["brick_counts"]["total"].dump().c_str(),
                j["brick_counts"]["constant"].dump().c_str(), r->file_bytes() / 1e6);
    if (r->variants() > 1)
      std::printf("  version %u: max and min pyramids, %s more bricks (%s constant)\n",
                  r->header().version, j["extreme_brick_counts"]["total"].dump().c_str(),
                  j["extreme_brick_counts"]["constant"].dump().c_str());
    else
      std::printf("  version %u: mean pyramid only (MIP/MinIP sample the mean)\n",
                  r->header().version);
    char window[96] = "";
    if (v.has_window) std::snprintf(window, sizeof window, ", window %g/%g", v.window_center, v.window_width);
    std::printf("  value range [%g, %g]%s (stored units; x %g %+g gives modality units)\n",
                v.value_min, v.value_max, window, v.rescale_slope, v.rescale_intercept);
  }
  return 0;
}

int main(int argc, char** argv) {
  try {
    return Main(argc, argv);
  } catch (const std::bad_alloc&) {
    // Sizes from a header (a level's extent, a brick) that this machine cannot hold.
    std::fprintf(stderr, "gvx-inspect: out of memory for this store's sizes\n");
  } catch (const std::exception&) {
    // what() is not printed: it may quote the file's bytes.
    std::fprintf(stderr, "gvx-inspect: failed (exception)\n");
  }
  return 1;
}
