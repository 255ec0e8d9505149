// gvx-jpeg-bench: times the render service's JPEG encoder on one frame (a PNG, e.g. rendered
// by gvx-snap) as one plain strip and in strips on pools of several sizes, and prints a table.
// Also times the copy of the RGBA frame the render thread hands to the stream (a fresh vector,
// as `OutFrame.img = img` does). Writes the one-strip and the strip-joined JPEG for decoders
// to read (bench/render_service_bench.py --jpeg-breakdown times Pillow on them).
//
//   gvx-jpeg-bench FRAME.png [--quality 80] [--threads 1,2,4] [--reps 30] [--out-dir DIR]
#include <png.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <fstream>
#include <string>
#include <thread>
#include <vector>

#include "brickstore/core/thread_pool.h"
#include "server/service/image_encode.h"

namespace {

using Clock = std::chrono::steady_clock;

bool ReadPng(const char* path, std::vector<uint32_t>* px, uint32_t* w, uint32_t* h) {
  png_image img;
  std::memset(&img, 0, sizeof img);
  img.version = PNG_IMAGE_VERSION;
  if (!png_image_begin_read_from_file(&img, path)) return false;
  img.format = PNG_FORMAT_RGBA;  // bytes R, G, B, A: gvx::Image's packing on little endian
  *w = img.width;
  *h = img.height;
  px->resize(size_t(img.width) * img.height);
  const bool ok = png_image_finish_read(&img, nullptr, px->data(), 0, nullptr) != 0;
  png_image_free(&img);
  return ok;
}

bool WriteFile(const std::string& path, const std::string& data) {
  std::ofstream f(path, std::ios::binary);
  f.write(data.data(), std::streamsize(data.size()));
  return bool(f);
}

double CpuMs() {
  timespec t;
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
  return t.tv_sec * 1e3 + t.tv_nsec * 1e-6;
}

// Wall-clock median and minimum, and the CPU time of all threads per call (mean): on a
// machine whose cores are busy with other work the wall clock cannot show the parallel gain,
// the CPU time still shows what the strips cost in all.
struct Timing {
  double p50 = 0, min = 0, cpu = 0;
};
template <class F>
Timing Time(int reps, F&& f) {
  std::vector<double> ms;
  f();  // warm: thread-local compressors, page faults
  const double c0 = CpuMs();
  for (int i = 0; i < reps; ++i) {
    const auto t0 = Clock::now();
    f();
    ms.push_back(std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
  }
  const double cpu = (CpuMs() - c0) / reps;
  std::sort(ms.begin(), ms.end());
  return {ms[ms.size() / 2], ms[0], cpu};
}

}  // namespace

int main(int argc, char** argv) {
  const char* in = nullptr;
  int quality = 80, reps = 30;
  std::string out_dir, threads_arg;
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    auto next = [&]() -> const char* {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "gvx-jpeg-bench: %s needs a value\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--quality") quality = std::atoi(next());
    else if (a == "--reps") reps = std::max(1, std::atoi(next()));
    else if (a == "--threads") threads_arg = next();
    else if (a == "--out-dir") out_dir = next();
    else if (!a.empty() && a[0] != '-' && !in) in = argv[i];
    else {
      std::fprintf(stderr,
                   "usage: gvx-jpeg-bench FRAME.png [--quality Q] [--threads 1,2,..] [--reps N] "
                   "[--out-dir DIR]\n");
      return 2;
    }
  }
  if (!in) {
    std::fprintf(stderr, "gvx-jpeg-bench: no input PNG\n");
    return 2;
  }
  std::vector<uint32_t> px;
  uint32_t w = 0, h = 0;
  if (!ReadPng(in, &px, &w, &h)) {
    std::fprintf(stderr, "gvx-jpeg-bench: %s: not a readable PNG\n", in);
    return 1;
  }
  const int hw = int(std::max(1u, std::thread::hardware_concurrency()));
  std::vector<int> threads;
  if (threads_arg.empty()) {
    threads = {1};
    for (int t = 2; t < hw; t *= 2) threads.push_back(t);
    if (hw > 1) threads.push_back(hw);
  } else {
    for (size_t p = 0; p < threads_arg.size();) {
      size_t q = threads_arg.find(',', p);
      if (q == std::string::npos) q = threads_arg.size();
      threads.push_back(std::max(1, std::atoi(threads_arg.substr(p, q - p).c_str())));
      p = q + 1;
    }
  }

  std::printf("frame %s: %ux%u, quality %d, 4:2:0, fast DCT; %d hardware threads; median of %d\n",
              in, w, h, quality, hw, reps);
  std::printf("%-34s %8s %7s %10s %9s %8s %8s\n", "step", "threads", "strips", "p50 ms", "min ms",
              "cpu ms", "KB");
  {
    std::vector<uint32_t> copy;
    Timing t = Time(reps, [&] { std::vector<uint32_t>(px).swap(copy); });
    std::printf("%-34s %8d %7s %10.2f %9.2f %8.2f %8.0f\n", "copy RGBA frame (new vector)", 1, "-",
                t.p50, t.min, t.cpu, px.size() * 4 / 1024.0);
  }
  std::string one, joined;
  {
    gvx::ThreadPool pool(1);
    Timing t = Time(reps, [&] { gvx::EncodeJpegStrips(px.data(), w, h, quality, 1, &pool, &one); });
    std::printf("%-34s %8d %7d %10.2f %9.2f %8.2f %8.1f\n", "JPEG one strip (before)", 1, 1, t.p50,
                t.min, t.cpu, one.size() / 1024.0);
  }
  for (int n : threads) {
    gvx::ThreadPool pool(n);
    const int strips = gvx::JpegStripsFor(w, h, n);
    std::string out;
    Timing t = Time(reps, [&] { gvx::EncodeJpegStrips(px.data(), w, h, quality, strips, &pool, &out); });
    std::printf("%-34s %8d %7d %10.2f %9.2f %8.2f %8.1f\n", "JPEG strips + restart markers", n,
                strips, t.p50, t.min, t.cpu, out.size() / 1024.0);
    if (strips > 1) joined = out;
  }
  {
    std::string out;
    Timing t = Time(reps, [&] { gvx::EncodePng(px.data(), w, h, 4, &out); });
    std::printf("%-34s %8d %7s %10.2f %9.2f %8.2f %8.1f\n", "PNG (converged frame, zlib 1)", 1, "-",
                t.p50, t.min, t.cpu, out.size() / 1024.0);
  }
  if (!out_dir.empty()) {
    if (joined.empty())  // too small for the policy to cut: 4 strips anyway (MCU rows allowing)
      gvx::EncodeJpegStrips(px.data(), w, h, quality, 4, nullptr, &joined);
    if (!WriteFile(out_dir + "/one_strip.jpg", one) || !WriteFile(out_dir + "/strips.jpg", joined)) {
      std::fprintf(stderr, "gvx-jpeg-bench: cannot write into %s\n", out_dir.c_str());
      return 1;
    }
  }
  return 0;
}
