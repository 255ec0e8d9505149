// gvx-snap STORE -o out.png [--device auto|cuda|cpu] [--size WxH]
//          [--view anterior|posterior|left|right|superior|inferior] [--camera EYE,CENTER,UP]
//          [--ortho] [--mode dvr|mip|minip|iso|slice] [--preset NAME] [--window W --level L]
//          [--iso HU] [--slab MM] [--slab-mode mip|minip|avg] [--quality Q] [--cache-gb X]
//          [--depth OUT.raw] [--reference] [--max-frames N] [--stats] [--repeat N] [--no-shading]
//          [--descent direct|paper] [--no-skip-invisible] [--no-extremes]
//          [--clip-box X0,Y0,Z0,X1,Y1,Z1] [--clip-plane NX,NY,NZ,OFFSET] [--near MM] [--far MM]
// Renders one converged image of a store, without any server. --reference uses the
// double-precision brute-force renderer instead of the octree ray marcher. --repeat N renders
// the converged view N more times (a benchmark of the warm frame; --stats gives their median).
// The store's notes (what its reader assumed, e.g. 1 mm pixels for DICOM without PixelSpacing)
// go to stderr as "gvx-snap: note: ..." lines before the render, and into --stats as "notes";
// a build without nlohmann_json (GVX_HAVE_METADATA_NOTES undefined) cannot read them and says so.
#include <algorithm>
#include <chrono>
#include <climits>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <new>
#include <string>
#include <utility>
#include <vector>

#include <sys/resource.h>
#include <sys/stat.h>
#include <unistd.h>

#include "brickstore/core/atomic_file.h"
#include "brickstore/core/cli_args.h"
#ifdef GVX_HAVE_METADATA_NOTES
#include "brickstore/metadata/metadata_notes.h"
#endif
#include "server/core/reference.h"
#include "server/core/renderer.h"
#include "server/tools/image_io.h"

namespace {

// The usage: on stdout for --help (exit 0), on stderr for a usage error (exit 2).
int Usage(std::FILE* to = stderr) {
  std::fprintf(to,
               "usage: gvx-snap STORE -o OUT.png [--device auto|cuda|cpu] [--size WxH]\n"
               "  [--view anterior|posterior|left|right|superior|inferior]\n"
               "  [--camera EX,EY,EZ,CX,CY,CZ,UX,UY,UZ] [--ortho]\n"
               "  [--mode dvr|mip|minip|iso|slice] [--preset NAME] [--window W --level L]\n"
               "  [--iso HU] [--slab MM] [--slab-mode mip|minip|avg] [--quality Q]\n"
               "  [--cache-gb X] [--depth OUT.raw] [--reference] [--max-frames N] [--stats]\n"
               "  [--repeat N] [--no-shading]\n"
               "  [--descent direct|paper] [--no-skip-invisible] [--no-extremes]\n"
               "  [--clip-box X0,Y0,Z0,X1,Y1,Z1] [--clip-plane NX,NY,NZ,OFFSET] [--near MM] [--far MM]\n"
               "-o, --output: .png (RGB), .pam (RGBA, netpbm P7) or .ppm (RGB), written\n"
               "  atomically into a folder that must exist; -o, --depth and its .json may not\n"
               "  be the STORE\n"
               "--device: auto (default) takes CUDA where there is a GPU, else the CPU\n"
               "--size: 1..8192 a side (default 512x512)\n"
               "--view (default anterior) or --camera (patient LPS mm), not both\n"
               "--preset: ct-bone (default for CT), ct-soft-tissue, ct-vessels, ct-lung,\n"
               "  mr-default, grayscale (default otherwise); DVR only\n"
               "--window W --level L: MIP/MinIP/slice window in modality units, W > 0\n"
               "  (default: the store's)\n"
               "--iso HU: iso mode's surface (default 300; iso mode is refused for a store\n"
               "  with a negative rescale slope); --slab MM >= 0: slice thickness\n"
               "--quality Q > 0: level of detail, larger is finer (default 1)\n"
               "--cache-gb X: brick cache, GB, in (0, 4096] (default 1)\n"
               "--max-frames N (default 400)\n"
               "--depth OUT.raw: float32 mm from the eye, with OUT.raw.json\n"
               "--reference: the double-precision brute-force renderer; holds the volume as\n"
               "  doubles (8 bytes a voxel), refused where that does not fit in memory\n"
               "--stats: one JSON line on stdout; --repeat N: N warm frames of the converged\n"
               "  view, their median in --stats (not with --reference)\n"
               "--clip-box: keep the box between two corners (patient LPS mm); it must keep\n"
               "  some of the volume; one box at most\n"
               "--clip-plane: keep the half-space NX*x + NY*y + NZ*z >= OFFSET (LPS mm);\n"
               "  one plane at most\n"
               "--near, --far: draw only what lies between these distances in front of the eye\n"
               "  (mm, planes perpendicular to the view direction)\n"
               "--no-extremes: MIP/MinIP sample the mean pyramid even where the store has\n"
               "  max/min pyramids\n"
               "an option the mode does not read (--preset outside DVR, --window in DVR, ...)\n"
               "  is a warning on stderr and changes nothing\n"
               "the store's notes (what its reader assumed where the scan did not say, e.g.\n"
               "  1 mm pixels for DICOM without PixelSpacing) are printed on stderr as\n"
               "  'gvx-snap: note:' lines before the render, and are --stats' \"notes\"\n"
               "-h, --help: this text, on stdout\n"
               "exit: 0 converged image written, 3 written but not converged (cache or\n"
               "  --max-frames too small, or bricks the store could not deliver), 2 bad usage,\n"
               "  1 failure (store, device, memory, write)\n");
  return 2;
}

// --mode's names, indexed by gvx::RenderMode.
constexpr const char* kModeNames[] = {"dvr", "mip", "minip", "iso", "slice"};

bool ParseMode(const std::string& s, gvx::RenderMode* m) {
  for (uint32_t i = 0; i < sizeof kModeNames / sizeof kModeNames[0]; ++i)
    if (s == kModeNames[i]) {
      *m = gvx::RenderMode(i);
      return true;
    }
  return false;
}

// A value that is none of an option's choices: a usage error naming the option and the choices.
int Unknown(const std::string& opt, const std::string& value, const std::string& choices) {
  std::fprintf(stderr, "gvx-snap: %s: unknown value '%s' (one of %s)\n", opt.c_str(), value.c_str(),
               choices.c_str());
  return 2;
}

// The folder that `path` names a file in ("." for a bare name).
std::string FolderOf(const std::string& path) {
  const size_t slash = path.rfind('/');
  return slash == std::string::npos ? "." : slash == 0 ? "/" : path.substr(0, slash);
}

// `path` with its folder resolved (symbolic links, ".", ".."), so that two spellings of one
// file compare equal; `path` itself when the folder cannot be resolved.
std::string ResolvedPath(const std::string& path) {
  const size_t slash = path.rfind('/');
  const std::string base = slash == std::string::npos ? path : path.substr(slash + 1);
  char buf[PATH_MAX];
  if (!realpath(FolderOf(path).c_str(), buf)) return path;
  return std::string(buf) + "/" + base;
}

// Whether the folder that `path` names a file in exists and may be written, checked before the
// render so that a long render does not end on "cannot create"; the message says why not.
bool FolderWritable(const std::string& opt, const std::string& path) {
  const std::string dir = FolderOf(path);
  struct stat st;
  if (stat(dir.c_str(), &st) != 0 || !S_ISDIR(st.st_mode)) {
    std::fprintf(stderr, "gvx-snap: %s %s: there is no folder %s\n", opt.c_str(), path.c_str(),
                 dir.c_str());
    return false;
  }
  if (access(dir.c_str(), W_OK | X_OK) != 0) {
    std::fprintf(stderr, "gvx-snap: %s %s: folder %s is not writable\n", opt.c_str(),
                 path.c_str(), dir.c_str());
    return false;
  }
  return true;
}

// The memory this process may use: the machine's, or the address-space limit where one is set.
double MemoryLimitBytes() {
  double bytes = double(sysconf(_SC_PHYS_PAGES)) * double(sysconf(_SC_PAGESIZE));
  struct rlimit rl;
  if (getrlimit(RLIMIT_AS, &rl) == 0 && rl.rlim_cur != RLIM_INFINITY)
    bytes = std::min(bytes, double(rl.rlim_cur));
  return bytes;
}

// The whole of `t` as one finite decimal number, else exits with a usage error naming the option.
double Number(const std::string& opt, const std::string& t) {
  double x = 0;
  if (!gvx::DecimalNumber(t, &x)) {
    std::fprintf(stderr, "gvx-snap: %s wants a number, not '%s'\n", opt.c_str(), t.c_str());
    std::exit(2);
  }
  return x;
}

// A number of `t` that is >= lo (> lo unless lo_closed) and at most 1e30 (the marcher's floats
// carry it), else exits with a usage error naming the option and `want`.
double InRange(const std::string& opt, const std::string& t, double lo, bool lo_closed,
               const char* want) {
  const double x = Number(opt, t);
  if (!(lo_closed ? x >= lo : x > lo) || !(x <= 1e30)) {
    std::fprintf(stderr, "gvx-snap: %s must be %s and at most 1e30, not %s\n", opt.c_str(), want,
                 t.c_str());
    std::exit(2);
  }
  return x;
}

// Exactly n comma-separated finite numbers, each parsed whole, into out; false otherwise.
bool Numbers(const std::string& t, int n, double* out) {
  size_t at = 0;
  for (int i = 0; i < n; ++i) {
    const size_t comma = i + 1 < n ? t.find(',', at) : t.size();
    if (comma == std::string::npos) return false;
    if (!gvx::DecimalNumber(t.substr(at, comma - at), &out[i])) return false;
    at = comma + 1;
  }
  return true;
}

// "WxH": two whole numbers of 1..8192 digits only (no sign, space or trailing text), else false.
bool ParseSize(const std::string& t, uint32_t* w, uint32_t* h) {
  const size_t x = t.find('x');
  if (x == std::string::npos) return false;
  uint32_t v[2];
  const std::string part[2] = {t.substr(0, x), t.substr(x + 1)};
  for (int k = 0; k < 2; ++k) {
    if (part[k].empty() || part[k].size() > 5) return false;
    v[k] = 0;
    for (char c : part[k]) {
      if (c < '0' || c > '9') return false;
      v[k] = v[k] * 10 + uint32_t(c - '0');
    }
    if (v[k] < 1 || v[k] > 8192) return false;
  }
  *w = v[0];
  *h = v[1];
  return true;
}

// A whole number in [lo, 1e6], else exits with a usage error.
int WholeNumber(const std::string& opt, const std::string& t, int lo) {
  const double n = Number(opt, t);
  if (!(n >= lo && n <= 1e6) || n != std::floor(n)) {
    std::fprintf(stderr, "gvx-snap: %s must be a whole number >= %d\n", opt.c_str(), lo);
    std::exit(2);
  }
  return int(n);
}

// The store's notes, printed once before the render: a radiologist must not take an assumed
// spacing for a measured one. Returns the "notes" value of --stats: the JSON array, or null
// where this build cannot read them. Control characters are printed as '?', so that each note
// stays one line and a crafted store cannot send terminal escape sequences.
std::string PrintStoreNotes(const std::string& metadata_json) {
#ifdef GVX_HAVE_METADATA_NOTES
  const std::vector<std::string> notes = gvx::MetadataNotes(metadata_json);
  for (std::string n : notes) {
    for (char& c : n)
      if (static_cast<unsigned char>(c) < 0x20 || c == 0x7f) c = '?';
    std::fprintf(stderr, "gvx-snap: note: %s\n", n.c_str());
  }
  return gvx::NotesJsonArray(notes);
#else
  // No JSON parser in this build; a store that may have notes is not rendered as if it had none.
  if (metadata_json.find("\"notes\"") != std::string::npos)
    std::fprintf(stderr, "gvx-snap: note: the store may hold notes (what its reader assumed, "
                 "such as the pixel spacing) that this build cannot read (no nlohmann_json)\n");
  return "null";
#endif
}

}  // namespace

int main(int argc, char** argv) {
  std::string store, out, view_name = "anterior", preset, depth_path, device = "auto";
  gvx::ViewParams view;
  gvx::RendererOptions ropt;
  bool reference = false, stats_json = false, have_camera = false, have_level = false;
  bool have_box = false, have_window = false, have_view = false;
  bool have_iso = false, have_slab = false, have_slab_mode = false, have_preset = false;
  double box[6], plane[4], near_mm = 0, far_mm = 0;
  int max_frames = 400, repeat = 0;
  double window = 0, level = 0;
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    auto next = [&]() -> std::string {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "gvx-snap: %s needs a value\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "-o" || a == "--output") out = next();
    else if (a == "--device") {
      device = next();
      if (device != "auto" && device != "cuda" && device != "cpu")
        return Unknown(a, device, "auto, cuda or cpu");
    }
    else if (a == "--size") {
      uint32_t w = 0, h = 0;
      const std::string t = next();
      if (!ParseSize(t, &w, &h)) {
        std::fprintf(stderr, "gvx-snap: --size wants WxH, each 1..8192, not '%s'\n", t.c_str());
        return 2;
      }
      view.width = w;
      view.height = h;
    } else if (a == "--view") { view_name = next(); have_view = true; }
    else if (a == "--camera") {
      double v[9];
      if (!Numbers(next(), 9, v)) {
        std::fprintf(stderr, "gvx-snap: --camera wants 9 numbers EYE,CENTER,UP\n");
        return 2;
      }
      for (int k = 0; k < 3; ++k) {
        view.camera.eye[k] = v[k];
        view.camera.center[k] = v[3 + k];
        view.camera.up[k] = v[6 + k];
      }
      have_camera = true;
    } else if (a == "--ortho") view.camera.ortho = true;
    else if (a == "--mode") {
      const std::string m = next();
      if (!ParseMode(m, &view.mode)) return Unknown(a, m, "dvr, mip, minip, iso or slice");
    } else if (a == "--preset") { preset = next(); have_preset = true; }
    else if (a == "--window") { window = InRange(a, next(), 0, false, "> 0"); have_window = true; }
    else if (a == "--level") {
      level = InRange(a, next(), -1e30, true, "within 1e30");
      have_level = true;
    }
    else if (a == "--iso") {
      view.iso_value = InRange(a, next(), -1e30, true, "within 1e30");
      have_iso = true;
    } else if (a == "--slab") {
      view.slab_mm = InRange(a, next(), 0, true, ">= 0 (mm)");
      have_slab = true;
    } else if (a == "--slab-mode") {
      have_slab_mode = true;
      std::string m = next();
      if (m == "mip") view.slab_mode = gvx::SlabMode::kMip;
      else if (m == "minip") view.slab_mode = gvx::SlabMode::kMinIp;
      else if (m == "avg") view.slab_mode = gvx::SlabMode::kAverage;
      else return Unknown(a, m, "mip, minip or avg");
    } else if (a == "--quality") view.quality = InRange(a, next(), 0, false, "> 0");
    else if (a == "--cache-gb") {
      // The bound of gvx-render's --cache-gb (kMaxCacheGb), with its message.
      const std::string t = next();
      ropt.cache_gb = Number(a, t);
      if (!(ropt.cache_gb > 0) || ropt.cache_gb > gvx::kMaxCacheGb) {
        std::fprintf(stderr, "gvx-snap: --cache-gb wants a number in (0, %g], not %s\n",
                     gvx::kMaxCacheGb, t.c_str());
        return 2;
      }
    }
    else if (a == "--descent") {
      const std::string d = next();
      if (d != "direct" && d != "paper") return Unknown(a, d, "direct or paper");
      ropt.refine_to_target = d == "direct";
    } else if (a == "--no-skip-invisible") ropt.skip_invisible = false;
    else if (a == "--no-extremes") ropt.extremes = false;
    else if (a == "--depth") { depth_path = next(); view.want_depth = true; }
    else if (a == "--reference") reference = true;
    else if (a == "--max-frames") max_frames = WholeNumber(a, next(), 1);
    else if (a == "--stats") stats_json = true;
    else if (a == "--repeat") repeat = WholeNumber(a, next(), 0);
    else if (a == "--no-shading") view.shading = false;
    else if (a == "--clip-box") {
      // One box: a second would silently replace the first, not cut the volume again.
      if (have_box) {
        std::fprintf(stderr, "gvx-snap: --clip-box: one box only (a second would replace the first)\n");
        return 2;
      }
      if (!Numbers(next(), 6, box)) {
        std::fprintf(stderr, "gvx-snap: --clip-box wants 6 numbers X0,Y0,Z0,X1,Y1,Z1 (mm)\n");
        return 2;
      }
      have_box = true;
    } else if (a == "--near" || a == "--far") {
      (a == "--near" ? near_mm : far_mm) = InRange(a, next(), 0, false, "a distance > 0 (mm)");
    } else if (a == "--clip-plane") {
      // The renderer keeps one plane: a second would silently replace the first, not add a cut.
      if (view.clip_plane) {
        std::fprintf(stderr, "gvx-snap: --clip-plane: one plane only (the renderer has one)\n");
        return 2;
      }
      if (!Numbers(next(), 4, plane)) {
        std::fprintf(stderr, "gvx-snap: --clip-plane wants 4 numbers NX,NY,NZ,OFFSET\n");
        return 2;
      }
      const gvx::Status cs = gvx::SetPatientClipPlane(plane, plane[3], &view);
      if (!cs.ok()) { std::fprintf(stderr, "gvx-snap: --clip-plane: %s\n", cs.message().c_str()); return 2; }
    }
    else if (a == "-h" || a == "--help") { Usage(stdout); return 0; }
    else if (!a.empty() && a[0] == '-') { std::fprintf(stderr, "gvx-snap: unknown option %s\n", a.c_str()); return Usage(); }
    else if (store.empty()) store = a;
    else {
      std::fprintf(stderr, "gvx-snap: one STORE only: '%s' and '%s' given\n", store.c_str(),
                   a.c_str());
      return Usage();
    }
  }
  if (store.empty() || out.empty()) {
    std::fprintf(stderr, "gvx-snap: %s\n", store.empty() ? "no STORE given" : "no -o OUT given");
    return Usage();
  }
  if (have_view && have_camera) {
    std::fprintf(stderr, "gvx-snap: --view and --camera both set the camera: give one\n");
    return 2;
  }
  if (reference && repeat > 0) {
    std::fprintf(stderr, "gvx-snap: --repeat times warm frames of the octree renderer; "
                 "--reference has none\n");
    return 2;
  }
  // WriteImage picks the format by name and writes PNG for any other name: a .jpg or a name
  // without a suffix would hold a PNG.
  if (!gvx::IsImageName(out)) {
    std::fprintf(stderr, "gvx-snap: -o %s: the name must end in .png, .pam or .ppm\n", out.c_str());
    return 2;
  }
  // The depth file is written after the image and would replace it (its .json cannot be the
  // image: the image's name ends in .png, .pam or .ppm).
  if (!FolderWritable("-o", out) || (!depth_path.empty() && !FolderWritable("--depth", depth_path)))
    return 2;
  for (const std::string& p : {out, depth_path, depth_path.empty() ? "" : depth_path + ".json"}) {
    if (p.empty()) continue;
    if (const gvx::Status rs = gvx::CheckReplaceable(p); !rs.ok()) {
      std::fprintf(stderr, "gvx-snap: %s\n", rs.message().c_str());
      return 2;
    }
  }
  // The store is read until the render ends; an output renamed over it would replace it.
  for (const auto& [opt, p] : {std::pair<const char*, std::string>{"-o", out},
                               {"--depth", depth_path},
                               {"--depth's sidecar", depth_path.empty() ? "" : depth_path + ".json"}}) {
    if (!p.empty() && gvx::SameFile(p, store)) {
      std::fprintf(stderr, "gvx-snap: %s %s is the STORE: it would be overwritten\n", opt,
                   p.c_str());
      return 2;
    }
  }
  if (!depth_path.empty() && ResolvedPath(depth_path) == ResolvedPath(out)) {
    std::fprintf(stderr, "gvx-snap: --depth %s would overwrite the -o image\n", depth_path.c_str());
    return 2;
  }
  if (const gvx::Status ns = gvx::SetNearFar(near_mm, far_mm, &view.camera); !ns.ok()) {
    std::fprintf(stderr, "gvx-snap: --near/--far: %s\n", ns.message().c_str());
    return 2;
  }
  ropt.device = device;
  std::unique_ptr<gvx::StoreBrickSource> src;
  gvx::Status s = gvx::StoreBrickSource::Open(store, &src);
  if (!s.ok()) { std::fprintf(stderr, "gvx-snap: %s\n", s.message().c_str()); return 1; }
  const gvx::VolumeInfo& info = src->info();
  if (!have_camera && !gvx::NamedView(view_name, info, &view.camera)) {
    return Unknown("--view", view_name, "anterior, posterior, left, right, superior or inferior");
  }
  if (have_box) {
    const gvx::Status bs = gvx::SetPatientClipBox(info, box, box + 3, &view);
    if (!bs.ok()) { std::fprintf(stderr, "gvx-snap: --clip-box: %s\n", bs.message().c_str()); return 2; }
    // Nothing of the volume inside (the box misses it, or is flat): the image would be empty.
    for (int k = 0; k < 3; ++k)
      if (!(view.clip_hi[k] > view.clip_lo[k])) {
        std::fprintf(stderr, "gvx-snap: --clip-box: the box is empty: it has no thickness along "
                     "%c or lies outside the volume\n", "xyz"[k]);
        return 2;
      }
  }
  if (have_window || have_level) {
    if (!(window > 0)) { std::fprintf(stderr, "gvx-snap: --window must be > 0 (and --level needs it)\n"); return 2; }
    view.has_window = true;
    view.window_width = window;
    view.window_center = level;
  }
  if (preset.empty()) preset = info.rescale_intercept != 0 || info.value_min < 0 ? "ct-bone" : "grayscale";
  if (!gvx::GetPreset(preset, info, &view.tf)) {
    std::string names;
    for (auto& n : gvx::PresetNames()) names += ", " + n;
    return Unknown("--preset", preset, names.substr(2));
  }
  if (const gvx::Status vs = gvx::CheckView(view); !vs.ok()) {
    std::fprintf(stderr, "gvx-snap: %s\n", vs.message().c_str());
    return 2;
  }
  // Iso surfaces are found in stored units, where a negative rescale slope turns "at least the
  // iso value" around: the octree renderer refuses them (after the store was opened and the
  // renderer made, exit 1), and --reference drew the volume's whole box as the surface (exit 0).
  // Refused here for both, as bad usage for this store.
  if (view.mode == gvx::RenderMode::kIso && info.rescale_slope < 0) {
    std::fprintf(stderr, "gvx-snap: --mode iso: not supported for this store, whose rescale slope "
                 "is negative (%g)\n", info.rescale_slope);
    return 2;
  }
  {
    // Options the chosen mode does not read: rendered all the same (a script may pass one set
    // of options to every mode), with a note so that a typo'd mode is not mistaken for a look.
    using gvx::RenderMode;
    const RenderMode m = view.mode;
    const bool windowed = m == RenderMode::kMip || m == RenderMode::kMinIp || m == RenderMode::kSlice;
    const struct { bool given, used; const char* what; } notes[] = {
        {have_preset, m == RenderMode::kDvr, "--preset (DVR's transfer function)"},
        {have_window || have_level, windowed, "--window/--level (MIP, MinIP and slice)"},
        {have_iso, m == RenderMode::kIso, "--iso (iso mode's surface)"},
        {have_slab, m == RenderMode::kSlice, "--slab (slice mode)"},
        {have_slab_mode, m == RenderMode::kSlice && view.slab_mm > 0, "--slab-mode (slice mode with --slab > 0)"},
        {!view.shading, m == RenderMode::kDvr || m == RenderMode::kIso, "--no-shading (DVR and iso)"},
    };
    for (const auto& n : notes)
      if (n.given && !n.used)
        // "warning:", not "note:": the note lines are the store's (what its reader assumed).
        std::fprintf(stderr, "gvx-snap: warning: %s has no effect in %s mode\n", n.what,
                     kModeNames[uint32_t(m)]);
  }
  if (reference) {
    // The reference renders from the whole level 0 as doubles (LoadDense): 8 bytes a voxel,
    // 1 GiB for 512^3, 64 GiB for 2048^3. Refused here, rather than ended by bad_alloc or the
    // OOM killer half way, when it cannot fit in 3/4 of the memory this process may use.
    const double need = 8.0 * info.dims[0] * double(info.dims[1]) * info.dims[2];
    const double have = MemoryLimitBytes();
    if (need > 0.75 * have) {
      std::fprintf(stderr, "gvx-snap: --reference needs %.2f GiB for the volume as doubles; this "
                   "process may use %.2f GiB (render without --reference)\n",
                   need / double(1ull << 30), have / double(1ull << 30));
      return 1;
    }
  }
  const std::string notes_json = PrintStoreNotes(src->reader().metadata_json());
  std::unique_ptr<gvx::Renderer> r;
  s = gvx::Renderer::Create(src.get(), ropt, &r);
  if (!s.ok()) { std::fprintf(stderr, "gvx-snap: %s\n", s.message().c_str()); return 1; }
  gvx::Image img;
  gvx::FrameStats st;
  auto t0 = std::chrono::steady_clock::now();
  int frames = 0;
  if (reference) {
    try {
      gvx::DenseVolume vol;
      s = gvx::LoadDense(src.get(), &vol);
      if (s.ok()) gvx::RenderReference(*r, vol, view, &img);
    } catch (const std::bad_alloc&) {
      s = gvx::Status::Error("--reference: out of memory for the volume as doubles");
    }
    st.converged = true;
  } else {
    s = r->RenderConverged(view, &img, &st, max_frames);
    frames = int(st.frames_rendered);
  }
  if (!s.ok()) { std::fprintf(stderr, "gvx-snap: %s\n", s.message().c_str()); return 1; }
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  // The converged view again, all bricks resident: the time of a warm frame.
  std::vector<double> repeat_ms;
  if (!reference && st.converged) {
    gvx::Image again;
    gvx::FrameStats rs;
    for (int i = 0; i < repeat && s.ok(); ++i) {
      s = r->RenderFrame(view, &again, &rs);
      repeat_ms.push_back(rs.render_ms);
    }
    if (!s.ok()) { std::fprintf(stderr, "gvx-snap: %s\n", s.message().c_str()); return 1; }
  }
  double repeat_median = 0;
  if (!repeat_ms.empty()) {
    std::sort(repeat_ms.begin(), repeat_ms.end());
    const size_t n = repeat_ms.size();
    repeat_median = n % 2 ? repeat_ms[n / 2] : 0.5 * (repeat_ms[n / 2 - 1] + repeat_ms[n / 2]);
  }
  // A signal while the files are written removes their temporaries (AtomicFile registers them).
  gvx::InstallTemporaryCleanupHandlers();
  s = gvx::WriteImage(img, out);
  if (s.ok() && !depth_path.empty()) s = gvx::WriteDepth(img, depth_path);
  if (!s.ok()) { std::fprintf(stderr, "gvx-snap: %s\n", s.message().c_str()); return 1; }
  if (stats_json) {
    std::printf("{\"device\": \"%s\", \"frames\": %d, \"converged\": %s, \"seconds\": %.3f, "
                "\"last_render_ms\": %.3f, \"slots\": %u, \"reference\": %s, "
                "\"variant\": \"%s\", \"repeats\": %zu, \"repeat_render_ms\": %.3f, "
                "\"failed_bricks\": %u, \"notes\": %s}\n",
                reference ? "reference" : r->device_name().c_str(), frames,
                st.converged ? "true" : "false", secs, st.render_ms, r->pool_config().slot_count,
                reference ? "true" : "false",
                gvx::VariantName(reference ? gvx::BrickVariant::kMean : st.variant),
                repeat_ms.size(), repeat_median, reference ? 0u : r->failing_bricks(),
                notes_json.c_str());
  } else {
    std::fprintf(stderr, "gvx-snap: %s (%ux%u) on %s, %d frames, %s, %.2f s\n", out.c_str(),
                 img.width, img.height, reference ? "reference" : r->device_name().c_str(),
                 frames, st.converged ? "converged" : "NOT converged", secs);
    // Bricks the store cannot deliver keep a view from converging whatever the cache: say so,
    // rather than send the user after a larger --cache-gb.
    if (!st.converged && !reference && r->failing_bricks() > 0)
      std::fprintf(stderr, "gvx-snap: %u bricks could not be read from the store (gvx-inspect "
                   "--verify names them); the image shows coarser data there\n",
                   r->failing_bricks());
    else if (!st.converged && !reference)
      std::fprintf(stderr, "gvx-snap: the brick cache holds %u bricks; where the view needs more, "
                   "it shows coarser data (a larger --cache-gb, or --max-frames if it was still "
                   "refining)\n", r->pool_config().slot_count);
  }
  return st.converged ? 0 : 3;
}
