// gvx-bench: the render core's benchmark (a program that prints tables, not a test).
//
//   gvx-bench [--store PATH] [--phantom N] [--cache-gb X] [--host-cache-gb X] [--sizes WxH,...]
//             [--orbit K] [--max-uploads N] [--no-dense] [--no-cold-jump] [--out DIR]
//
// Renders a store (by default a generated N^3 uint16 CT phantom, N = 2048) with the CUDA back
// end along a scripted orbit and after a camera jump, and prints: fps p50/p95 when converged,
// time to converge after the jump, miss-list bytes per frame, LRU update + miss compaction
// time, upload GB/s. Side by side in the same run: a plain dense 3D-texture ray marcher (whole
// level 0 resident, no octree, same step, transfer function and shading), and the LRU the paper
// improves on (read the whole usage buffer back and sort it on the host), at 1M slots.
//
// Every renderer reads bricks through one HostBrickCache (--host-cache-gb, the host-memory
// tier). The jump table times, per size:
//   - "after orbit": the orbit's renderer jumps to a far-side view; part of that view's
//     working set is still on the GPU from the orbit;
//   - "GPU cold, bricks in host memory": a renderer with an empty GPU pool (only the root node;
//     one frame looking away from the volume first, so that CUDA buffers and the transfer
//     function are set up) jumps to the same view, whose bricks were put into the host cache
//     beforehand by another renderer (freed since). Timed from the jump's first frame to the
//     first frame with no misses (wall time: render, LRU, miss list, refinement, fetch from the
//     host cache, upload). Once with the direct descent (the default) and, side by side, once
//     with the paper's coarse-to-fine descent and no invisible-node skipping (the previous
//     behaviour).
// Builds with the CUDA toolkit alone (GVX_CORE_ONLY=ON).
#include <cuda_runtime.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <numeric>
#include <random>
#include <string>
#include <vector>

#include "brickstore/core/phantom.h"
#include "brickstore/core/prefilter.h"
#include "brickstore/core/thread_pool.h"
#include "server/core/ray_marcher.h"
#include "server/core/renderer.h"
#include "server/cuda/device_lru.cuh"

namespace gvx {
namespace {

#define CK(x)                                                                          \
  do {                                                                                 \
    cudaError_t e_ = (x);                                                              \
    if (e_ != cudaSuccess) {                                                           \
      std::fprintf(stderr, "CUDA error %s at %s:%d\n", cudaGetErrorString(e_), __FILE__, __LINE__); \
      std::exit(1);                                                                    \
    }                                                                                  \
  } while (0)

double Now() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

double Percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  size_t i = size_t(std::min<double>(v.size() - 1, std::floor(q * (v.size() - 1) + 0.5)));
  return v[i];
}

// ---- the dense baseline: level 0 as one 3D texture, same marching and shading ---------------

__global__ void DenseKernel(RenderParams p, cudaTextureObject_t tex) {
  const uint32_t x = blockIdx.x * blockDim.x + threadIdx.x;
  const uint32_t y = blockIdx.y * blockDim.y + threadIdx.y;
  if (x >= p.width || y >= p.height) return;
  const Ray ray = GenerateRay(p, float(x) + 0.5f, float(y) + 0.5f);
  const Vec3 o = p.world_to_voxel.Point(ray.origin);
  const Vec3 d = p.world_to_voxel.Vector(ray.dir);
  float t0, t1;
  uint32_t out = 0;
  if (ClipRay(p, o, d, &t0, &t1)) {
    const float dt = p.step_factor * p.min_spacing;
    const float alpha_scale = dt;  // opacity per mm, as the render core
    const Vec3 view_dir = ray.dir * -1.0f;
    float cr = 0, cg = 0, cb = 0, ca = 0;
    for (float t = t0; t < t1; t += dt) {
      const Vec3 ps = o + d * t;
      const float v = tex3D<float>(tex, ps.x, ps.y, ps.z) * p.value_scale;
      const TfValue c = LookupTf(p.tf, v);
      if (c.a > 1e-6f) {
        const float a = 1.0f - powf(1.0f - fminf(c.a, 0.9999f), alpha_scale);
        float lit = 1.0f;
        if (p.shading) {
          const float e = 0.5f;
          Vec3 g = V3(tex3D<float>(tex, ps.x + e, ps.y, ps.z) - tex3D<float>(tex, ps.x - e, ps.y, ps.z),
                      tex3D<float>(tex, ps.x, ps.y + e, ps.z) - tex3D<float>(tex, ps.x, ps.y - e, ps.z),
                      tex3D<float>(tex, ps.x, ps.y, ps.z + e) - tex3D<float>(tex, ps.x, ps.y, ps.z - e));
          lit = Shade(p, g * (p.value_scale / (2 * e)), view_dir);
        }
        const float w = (1.0f - ca) * a;
        cr += w * c.r * lit;
        cg += w * c.g * lit;
        cb += w * c.b * lit;
        ca += w;
        if (ca >= 0.99f) break;
      }
    }
    out = PackRgba(cr, cg, cb, ca);
  }
  p.color[y * p.width + x] = out;
}

struct Dense {
  cudaArray_t array = nullptr;
  cudaTextureObject_t tex = 0;
  size_t bytes = 0;
  float* d_tf = nullptr;
  float* d_sum = nullptr;
};

bool LoadDenseTexture(const StoreReader& r, Dense* out) {
  const PyramidGeometry& pyr = r.pyramid();
  const LevelGeometry& g = pyr.levels[0];
  const VolumeInfo& info = r.info();
  if (info.dtype != DType::kUInt16) return false;
  cudaChannelFormatDesc desc = cudaCreateChannelDesc<uint16_t>();
  cudaExtent ext = make_cudaExtent(g.dims[0], g.dims[1], g.dims[2]);
  if (cudaMalloc3DArray(&out->array, &desc, ext) != cudaSuccess) {
    cudaGetLastError();
    return false;
  }
  out->bytes = size_t(g.dims[0]) * g.dims[1] * g.dims[2] * 2;
  const uint32_t N = pyr.brick_size, A = pyr.apron, S = pyr.stored_side();
  std::vector<uint16_t> slab(size_t(g.dims[0]) * g.dims[1] * N);
  for (uint32_t bz = 0; bz < g.bricks[2]; ++bz) {
    const uint32_t z0 = bz * N, nz = std::min(N, g.dims[2] - z0);
    std::vector<std::vector<uint16_t>> bufs(g.bricks[0] * g.bricks[1]);
    ParallelFor(0, int64_t(g.bricks[0]) * g.bricks[1], [&](int64_t b) {
      const uint32_t bx = uint32_t(b % g.bricks[0]), by = uint32_t(b / g.bricks[0]);
      std::vector<uint16_t> brick(pyr.stored_voxels());
      if (!r.ReadBrick({0, bx, by, bz}, brick.data()).ok()) return;
      for (uint32_t k = 0; k < nz; ++k)
        for (uint32_t j = 0; j < N && by * N + j < g.dims[1]; ++j)
          for (uint32_t i = 0; i < N && bx * N + i < g.dims[0]; ++i)
            slab[(size_t(k) * g.dims[1] + by * N + j) * g.dims[0] + bx * N + i] =
                brick[(size_t(k + A) * S + j + A) * S + i + A];
    });
    cudaMemcpy3DParms cp;
    std::memset(&cp, 0, sizeof cp);
    cp.srcPtr = make_cudaPitchedPtr(slab.data(), g.dims[0] * 2, g.dims[0], g.dims[1]);
    cp.dstArray = out->array;
    cp.dstPos = make_cudaPos(0, 0, z0);
    cp.extent = make_cudaExtent(g.dims[0], g.dims[1], nz);
    cp.kind = cudaMemcpyHostToDevice;
    CK(cudaMemcpy3D(&cp));
  }
  cudaResourceDesc res;
  std::memset(&res, 0, sizeof res);
  res.resType = cudaResourceTypeArray;
  res.res.array.array = out->array;
  cudaTextureDesc td;
  std::memset(&td, 0, sizeof td);
  td.addressMode[0] = td.addressMode[1] = td.addressMode[2] = cudaAddressModeClamp;
  td.filterMode = cudaFilterModeLinear;
  td.readMode = cudaReadModeNormalizedFloat;
  CK(cudaCreateTextureObject(&out->tex, &res, &td, nullptr));
  return true;
}

// ---- views ---------------------------------------------------------------------------------

ViewParams OrbitView(const VolumeInfo& info, uint32_t w, uint32_t h, double azimuth_deg,
                     const TransferFunction& tf) {
  ViewParams v;
  NamedView("anterior", info, &v.camera);
  double c[3], rad;
  VolumeBounds(info, c, &rad);
  const double dist = rad / std::sin(v.camera.fov_deg * M_PI / 360.0) * 1.05;
  const double a = azimuth_deg * M_PI / 180;
  v.camera.eye[0] = c[0] + dist * std::sin(a);
  v.camera.eye[1] = c[1] - dist * std::cos(a);
  v.camera.eye[2] = c[2];
  v.width = w;
  v.height = h;
  v.tf = tf;
  return v;
}

// The jump: from the last orbit view to the far side (posterior-left oblique, from above): most
// of its working set is not resident.
ViewParams JumpView(const VolumeInfo& info, uint32_t w, uint32_t h, const TransferFunction& tf) {
  ViewParams v = OrbitView(info, w, h, 220, tf);
  double c[3], rad;
  VolumeBounds(info, c, &rad);
  v.camera.eye[2] += rad * 0.8;
  return v;
}

// A camera outside the volume looking away from it: a frame with no rays in the box.
ViewParams AwayView(const VolumeInfo& info, uint32_t w, uint32_t h, const TransferFunction& tf) {
  ViewParams v = OrbitView(info, w, h, 0, tf);
  double c[3], rad;
  VolumeBounds(info, c, &rad);
  for (int i = 0; i < 3; ++i) {
    const double away = v.camera.eye[i] - c[i];
    v.camera.center[i] = v.camera.eye[i] + away;
  }
  return v;
}

struct JumpResult {
  bool converged = false;
  uint32_t frames = 0, uploaded = 0, refined = 0, masked = 0;
  double wall_ms = 0, render_ms = 0, lru_ms = 0, fetch_ms = 0, upload_ms = 0, mb = 0;
  uint64_t host_hits = 0, host_misses = 0;
  uint32_t miss_bytes_max = 0;
};

// Frames of `v` until one has no misses (at most max_frames), timed from the first.
JumpResult TimeConvergence(Renderer* r, HostBrickCache* cache, const ViewParams& v,
                           int max_frames = 300) {
  JumpResult j;
  Image img;
  FrameStats fs;
  cache->ResetCounters();
  const double t = Now();
  for (int f = 0; f < max_frames; ++f) {
    if (!r->RenderFrame(v, &img, &fs).ok()) break;
    ++j.frames;
    j.uploaded += fs.uploaded;
    j.refined += fs.refined;
    j.masked += fs.masked;
    j.render_ms += fs.render_ms;
    j.lru_ms += fs.lru_ms;
    j.fetch_ms += fs.fetch_ms;
    j.upload_ms += fs.upload_ms;
    j.mb += fs.bytes_uploaded / 1e6;
    j.miss_bytes_max = std::max(j.miss_bytes_max, fs.miss_list_bytes);
    if (fs.converged) { j.converged = true; break; }
  }
  j.wall_ms = (Now() - t) * 1e3;
  const HostBrickCache::Stats cs = cache->stats();
  j.host_hits = cs.hits;
  j.host_misses = cs.misses;
  return j;
}

// ---- LRU micro-benchmark at n slots --------------------------------------------------------

void BenchLru(uint32_t n) {
  cuda::DeviceLru lru;
  if (!lru.Init(n, n, 16384).ok()) { std::printf("LRU init failed\n"); return; }
  uint8_t* request;
  CK(cudaMalloc(&request, n));
  cudaStream_t s;
  CK(cudaStreamCreate(&s));
  std::mt19937 rng(3);
  std::vector<uint32_t> stamps(n);
  std::vector<uint8_t> req(n, 0);
  for (uint32_t i = 0; i < n; ++i) stamps[i] = (rng() % 2) ? 7 : uint32_t(rng() % 7);
  for (int i = 0; i < 4000; ++i) req[rng() % n] = 1;  // a typical miss list: 4000 requests
  cudaEvent_t e0, e1;
  cudaEventCreate(&e0);
  cudaEventCreate(&e1);
  std::vector<double> gpu_ms, rb_ms, total_ms;
  std::vector<uint32_t> words(16384);
  for (int it = 0; it < 60; ++it) {
    CK(cudaMemcpy(lru.stamp, stamps.data(), size_t(n) * 4, cudaMemcpyHostToDevice));
    CK(cudaMemcpy(request, req.data(), n, cudaMemcpyHostToDevice));
    double t = Now();
    cudaEventRecord(e0, s);
    lru.Update(7, s);
    lru.CompactMisses(request, s);
    cudaEventRecord(e1, s);
    uint32_t unused, count;
    lru.ReadBack(s, &unused, &count, words.data());
    const double wall = (Now() - t) * 1e3;
    float ms;
    cudaEventElapsedTime(&ms, e0, e1);
    if (it >= 10) { gpu_ms.push_back(ms); total_ms.push_back(wall); }
  }
  // Baseline: read the whole usage buffer and request flags back, sort on the host.
  std::vector<uint32_t> h_stamp(n), order(n);
  std::vector<uint8_t> h_req(n);
  uint32_t* pinned;
  uint8_t* pinned_req;
  CK(cudaMallocHost(&pinned, size_t(n) * 4));
  CK(cudaMallocHost(&pinned_req, n));
  for (int it = 0; it < 20; ++it) {
    CK(cudaMemcpy(request, req.data(), n, cudaMemcpyHostToDevice));
    double t = Now();
    CK(cudaMemcpy(pinned, lru.stamp, size_t(n) * 4, cudaMemcpyDeviceToHost));
    CK(cudaMemcpy(pinned_req, request, n, cudaMemcpyDeviceToHost));
    std::iota(order.begin(), order.end(), 0u);
    std::stable_sort(order.begin(), order.end(), [&](uint32_t a, uint32_t b) { return pinned[a] < pinned[b]; });
    uint32_t misses = 0;
    for (uint32_t i = 0; i < n; ++i) misses += pinned_req[i] != 0;
    CK(cudaMemcpy(lru.list, order.data(), size_t(n) * 4, cudaMemcpyHostToDevice));
    if (it >= 4) rb_ms.push_back((Now() - t) * 1e3);
    (void)misses;
  }
  const double g = Percentile(gpu_ms, 0.5), w = Percentile(total_ms, 0.5), b = Percentile(rb_ms, 0.5);
  std::printf("\nLRU update + miss compaction, %u slots, %u nodes, 4000 requests (median)\n", n, n);
  std::printf("| method | time | bytes to host |\n|---|---|---|\n");
  std::printf("| GPU LRU (flag + scan/scatter + select), device time | %.1f us | 8 + 4 x misses |\n", g * 1e3);
  std::printf("| GPU LRU incl. the two read-backs, wall | %.1f us | %u |\n", w * 1e3, 8 + 4 * 4000);
  std::printf("| read-back baseline (copy stamps+flags, host sort) | %.1f us | %u |\n", b * 1e3, n * 5);
  std::printf("| speed-up (device time / wall) | %.0fx / %.0fx | |\n", b / g, b / w);
  cudaFreeHost(pinned);
  cudaFreeHost(pinned_req);
  cudaFree(request);
  lru.Free();
}

}  // namespace
}  // namespace gvx

int main(int argc, char** argv) {
  using namespace gvx;
  std::string store = "/tmp/gvx_bench_2048.gvx", out_dir;
  uint32_t phantom = 2048, orbit = 12, max_uploads = 8192;
  double cache_gb = 4, host_cache_gb = 16;
  bool dense = true, prepare_only = false, cold_jump = true;
  std::vector<std::pair<uint32_t, uint32_t>> sizes = {{1920, 1080}, {1024, 768}};
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    if (a == "--store" && i + 1 < argc) store = argv[++i];
    else if (a == "--phantom" && i + 1 < argc) phantom = uint32_t(std::atoi(argv[++i]));
    else if (a == "--cache-gb" && i + 1 < argc) cache_gb = std::atof(argv[++i]);
    else if (a == "--orbit" && i + 1 < argc) orbit = uint32_t(std::atoi(argv[++i]));
    else if (a == "--no-dense") dense = false;
    else if (a == "--no-cold-jump") cold_jump = false;
    else if (a == "--host-cache-gb" && i + 1 < argc) host_cache_gb = std::atof(argv[++i]);
    else if (a == "--max-uploads" && i + 1 < argc) max_uploads = uint32_t(std::atoi(argv[++i]));
    else if (a == "--prepare-only") prepare_only = true;
    else if (a == "--out" && i + 1 < argc) out_dir = argv[++i];
    else if (a == "--sizes" && i + 1 < argc) {
      sizes.clear();
      std::string s = argv[++i];
      size_t pos = 0;
      while (pos < s.size()) {
        size_t c = s.find(',', pos);
        std::string item = s.substr(pos, c == std::string::npos ? std::string::npos : c - pos);
        unsigned w, h;
        if (std::sscanf(item.c_str(), "%ux%u", &w, &h) == 2) sizes.push_back({w, h});
        if (c == std::string::npos) break;
        pos = c + 1;
      }
    } else {
      const bool asked = a == "-h" || a == "--help";
      std::fprintf(asked ? stdout : stderr,
                   "usage: gvx-bench [--store PATH] [--phantom N] [--cache-gb X] "
                   "[--host-cache-gb X] [--sizes WxH,...] [--orbit K] [--max-uploads N] "
                   "[--no-dense] [--no-cold-jump] [--prepare-only] [--out DIR]\n");
      return asked ? 0 : 2;
    }
  }
  cudaDeviceProp prop;
  if (cudaGetDeviceProperties(&prop, 0) != cudaSuccess) {
    std::fprintf(stderr, "gvx-bench: no CUDA device\n");
    return 1;
  }
  std::printf("device: %s, %d SMs, %.0f GiB\n", prop.name, prop.multiProcessorCount,
              prop.totalGlobalMem / double(1ull << 30));
  struct stat st;
  if (stat(store.c_str(), &st) != 0) {
    PhantomOptions po;
    po.dims[0] = po.dims[1] = po.dims[2] = phantom;
    PhantomSource src(po);
    PrefilterOptions pf;
    pf.brick_size = 32;
    PrefilterStats ps;
    double t = Now();
    Status s = Prefilter(src, store, pf, &ps);
    if (!s.ok()) { std::fprintf(stderr, "%s\n", s.message().c_str()); return 1; }
    std::printf("generated %u^3 uint16 phantom store in %.1f s (%.1f GB)\n", phantom, Now() - t,
                ps.file_bytes / 1e9);
  }
  if (prepare_only) return 0;
  std::unique_ptr<StoreBrickSource> src;
  Status s = StoreBrickSource::Open(store, &src);
  if (!s.ok()) { std::fprintf(stderr, "%s\n", s.message().c_str()); return 1; }
  const VolumeInfo& info = src->info();
  // The host-memory tier: every renderer below reads through it.
  HostBrickCache cache(src.get(), uint64_t(host_cache_gb * double(1ull << 30)));
  TransferFunction tf;
  GetPreset("ct-bone", info, &tf);
  std::printf("store: %ux%ux%u %s, brick %u, %llu bricks\n", info.dims[0], info.dims[1],
              info.dims[2], DTypeName(info.dtype), src->pyramid().brick_size,
              (unsigned long long)src->pyramid().total_bricks);

  struct Row {
    std::string name;
    double p50, p95, converge_ms, miss_bytes_max, lru_us, upload_gbs, mem_gib;
    uint32_t converge_frames;
    double p50_host, kernel_ms, p50_pinned;
  };
  std::vector<Row> rows;
  struct JumpRow {
    std::string size, kind;
    JumpResult j;
  };
  std::vector<JumpRow> jumps;
  std::vector<std::pair<std::string, double>> dense_rows;
  for (auto [w, h] : sizes) {
    RendererOptions ro;
    ro.device = "cuda";
    ro.cache_gb = cache_gb;
    ro.max_uploads_per_frame = max_uploads;
    std::unique_ptr<Renderer> r;
    s = Renderer::Create(&cache, ro, &r);
    if (!s.ok()) { std::fprintf(stderr, "%s\n", s.message().c_str()); return 1; }
    std::vector<double> frame_ms, frame_ms_host, frame_ms_pinned, lru_us, render_ms;
    double miss_max = 0, up_bytes = 0, up_ms = 0;
    Image img;
    FrameStats fs;
    for (uint32_t k = 0; k < orbit; ++k) {
      ViewParams v = OrbitView(info, w, h, 360.0 * k / orbit, tf);
      for (int f = 0; f < 300; ++f) {
        r->RenderFrame(v, &img, &fs);
        miss_max = std::max<double>(miss_max, fs.miss_list_bytes);
        up_bytes += fs.bytes_uploaded;
        up_ms += fs.upload_ms;
        if (fs.converged) break;
      }
      for (int f = 0; f < 8; ++f) {
        double t = Now();
        r->RenderFrame(v, &img, &fs);
        frame_ms_host.push_back((Now() - t) * 1e3);
      }
      v.image_in_backend = true;  // the image left in the back end's pinned buffer
      for (int f = 0; f < 8; ++f) {
        double t = Now();
        r->RenderFrame(v, &img, &fs);
        frame_ms_pinned.push_back((Now() - t) * 1e3);
      }
      v.image_in_backend = false;
      v.image_to_host = false;
      for (int f = 0; f < 8; ++f) {
        double t = Now();
        r->RenderFrame(v, &img, &fs);
        frame_ms.push_back((Now() - t) * 1e3);
        lru_us.push_back(fs.lru_ms * 1e3);
        render_ms.push_back(fs.render_ms);
      }
      v.image_to_host = true;
      if (k == 0 && !out_dir.empty()) {
        std::string p = out_dir + "/gpu_" + std::to_string(w) + "x" + std::to_string(h) + ".rgba";
        if (FILE* f = std::fopen(p.c_str(), "wb")) {
          std::fwrite(img.rgba.data(), 4, img.rgba.size(), f);
          std::fclose(f);
        }
      }
    }
    // The jump after the orbit (part of its working set may still be resident).
    ViewParams jv = JumpView(info, w, h, tf);
    const std::string size_name = std::to_string(w) + "x" + std::to_string(h);
    const JumpResult warm = TimeConvergence(r.get(), &cache, jv);
    jumps.push_back({size_name, "after orbit (partly GPU-resident)", warm});
    up_bytes += warm.mb * 1e6;
    up_ms += warm.upload_ms;
    miss_max = std::max<double>(miss_max, warm.miss_bytes_max);
    const double converge_ms = warm.wall_ms;
    const uint32_t frames = warm.frames;
    if (cold_jump) {
      // Put the jump view's bricks into the host cache with a renderer of its own (the paper's
      // descent without skipping asks for a superset of what the others ask for), then free
      // its GPU pool.
      RendererOptions co = ro;
      co.refine_to_target = false;
      co.skip_invisible = false;
      {
        std::unique_ptr<Renderer> warmer;
        s = Renderer::Create(&cache, co, &warmer);
        if (!s.ok()) { std::fprintf(stderr, "%s\n", s.message().c_str()); return 1; }
        const JumpResult wj = TimeConvergence(warmer.get(), &cache, jv);
        std::printf("%s: host cache warmed for the jump view: %u frames, %u bricks, %.0f ms "
                    "(%llu from the store)\n", size_name.c_str(), wj.frames, wj.uploaded,
                    wj.wall_ms, (unsigned long long)wj.host_misses);
      }
      for (int variant = 0; variant < 2; ++variant) {
        RendererOptions vo = ro;
        if (variant == 1) {
          vo.refine_to_target = false;
          vo.skip_invisible = false;
        }
        std::unique_ptr<Renderer> cold;
        s = Renderer::Create(&cache, vo, &cold);
        if (!s.ok()) { std::fprintf(stderr, "%s\n", s.message().c_str()); return 1; }
        Image away_img;
        FrameStats away_st;
        cold->RenderFrame(AwayView(info, w, h, tf), &away_img, &away_st);
        const JumpResult cj = TimeConvergence(cold.get(), &cache, jv);
        jumps.push_back({size_name, variant == 0 ? "GPU cold, bricks in host memory"
                                                 : "same, paper descent, no skipping",
                         cj});
      }
    }
    const double mem = (r->pool_config().slot_count * double(src->brick_bytes()) +
                        r->pool_config().node_capacity * 21.0) / double(1ull << 30);
    // Converged fps uses the time of a whole frame: render, LRU update, miss read-back and the
    // image copy to the host (what a render node does per frame).
    std::vector<double> fps, fps_host, fps_pinned;
    for (double ms : frame_ms) fps.push_back(1000.0 / ms);
    for (double ms : frame_ms_host) fps_host.push_back(1000.0 / ms);
    for (double ms : frame_ms_pinned) fps_pinned.push_back(1000.0 / ms);
    rows.push_back({std::to_string(w) + "x" + std::to_string(h), Percentile(fps, 0.5),
                    Percentile(fps, 0.05), converge_ms, miss_max, Percentile(lru_us, 0.5),
                    up_ms > 0 ? up_bytes / (up_ms * 1e-3) / 1e9 : 0, mem, frames,
                    Percentile(fps_host, 0.5), Percentile(render_ms, 0.5), Percentile(fps_pinned, 0.5)});
  }
  std::printf("\nGigaVoxels render core, CUDA, DVR ct-bone preset, orbit of %u views, cache %.1f GiB\n",
              orbit, cache_gb);
  std::printf("fps: whole converged frames (render + LRU update + miss list to the host), median and\n"
              "5th percentile over the orbit; 'with image' adds the RGBA8 copy into the caller's image\n"
              "in host memory, 'with image, pinned' the copy into the back end's pinned host buffer only\n"
              "(ViewParams::image_in_backend, what the render node reads its frames from).\n");
  std::printf("| size | fps p50 | fps p95 (5th pct) | fps p50 with image | fps p50 with image, pinned | ray-march kernel p50 | converge after jump | frames | miss list max | LRU+misses (p50) | upload | GPU memory |\n");
  std::printf("|---|---|---|---|---|---|---|---|---|---|---|---|\n");
  for (const Row& r : rows)
    std::printf("| %s | %.0f | %.0f | %.0f | %.0f | %.2f ms | %.0f ms | %u | %.0f B | %.1f us | %.1f GB/s | %.2f GiB |\n",
                r.name.c_str(), r.p50, r.p95, r.p50_host, r.p50_pinned, r.kernel_ms, r.converge_ms,
                r.converge_frames, r.miss_bytes_max, r.lru_us, r.upload_gbs, r.mem_gib);

  std::printf("\nJump to a far-side view (azimuth 220, from above), DVR ct-bone, GPU cache %.1f GiB, "
              "host cache %.1f GiB, at most %u uploads a frame\n", cache_gb, host_cache_gb, max_uploads);
  std::printf("converged: first frame with no misses; wall: from the jump's first frame to that one "
              "(render + LRU + miss list + refinement + fetch from the host cache + upload)\n");
  std::printf("| size | jump | converged after | frames | bricks uploaded | MB uploaded | upload ms | "
              "fetch ms | render ms | host cache hits / misses |\n");
  std::printf("|---|---|---|---|---|---|---|---|---|---|\n");
  for (const JumpRow& j : jumps)
    std::printf("| %s | %s | %s%.0f ms | %u | %u | %.0f | %.0f | %.0f | %.1f | %llu / %llu |\n",
                j.size.c_str(), j.kind.c_str(), j.j.converged ? "" : "NOT converged, ",
                j.j.wall_ms, j.j.frames, j.j.uploaded, j.j.mb, j.j.upload_ms, j.j.fetch_ms,
                j.j.render_ms, (unsigned long long)j.j.host_hits,
                (unsigned long long)j.j.host_misses);
  {
    const HostBrickCache::Stats cs = cache.stats();
    std::printf("host cache at the end: %llu of %llu slots used (%.2f GiB)\n",
                (unsigned long long)cs.resident, (unsigned long long)cs.capacity,
                cs.resident_bytes / double(1ull << 30));
  }

  if (dense) {
    Dense d;
    double t = Now();
    if (LoadDenseTexture(src->reader(), &d)) {
      std::printf("\ndense baseline: level 0 resident as one 3D texture (%.2f GiB), loaded in %.1f s\n",
                  d.bytes / double(1ull << 30), Now() - t);
      std::printf("| size | dense fps p50 | octree fps p50 | ratio | memory ratio |\n|---|---|---|---|---|\n");
      TfTable table = Tabulate(tf, info);
      CK(cudaMalloc(&d.d_tf, table.rgba.size() * 4));
      CK(cudaMalloc(&d.d_sum, table.alpha_sum.size() * 4));
      CK(cudaMemcpy(d.d_tf, table.rgba.data(), table.rgba.size() * 4, cudaMemcpyHostToDevice));
      CK(cudaMemcpy(d.d_sum, table.alpha_sum.data(), table.alpha_sum.size() * 4, cudaMemcpyHostToDevice));
      size_t ri = 0;
      for (auto [w, h] : sizes) {
        RendererOptions ro;
        ro.device = "cpu";
        ro.cache_gb = 0.01;
        std::unique_ptr<Renderer> pr;
        Renderer::Create(src.get(), ro, &pr);  // only for BuildParams
        uint32_t* color;
        CK(cudaMalloc(&color, size_t(w) * h * 4));
        std::vector<uint32_t> host(size_t(w) * h);
        std::vector<double> fps;
        cudaEvent_t e0, e1;
        cudaEventCreate(&e0);
        cudaEventCreate(&e1);
        for (uint32_t k = 0; k < orbit; ++k) {
          ViewParams v = OrbitView(info, w, h, 360.0 * k / orbit, tf);
          RenderParams p = pr->BuildParams(v);
          p.tf = table.View();
          p.tf.rgba = d.d_tf;
          p.tf.alpha_sum = d.d_sum;
          p.color = color;
          dim3 block(16, 8), grid((w + 15) / 16, (h + 7) / 8);
          for (int f = 0; f < 4; ++f) {
            double t0 = Now();
            DenseKernel<<<grid, block>>>(p, d.tex);
            CK(cudaMemcpy(host.data(), color, host.size() * 4, cudaMemcpyDeviceToHost));
            if (f > 0) fps.push_back(1.0 / (Now() - t0));
          }
          if (k == 0 && !out_dir.empty()) {
            std::string pth = out_dir + "/dense_" + std::to_string(w) + "x" + std::to_string(h) + ".rgba";
            if (FILE* f = std::fopen(pth.c_str(), "wb")) {
              std::fwrite(host.data(), 4, host.size(), f);
              std::fclose(f);
            }
          }
        }
        const double dp = Percentile(fps, 0.5);
        std::printf("| %ux%u | %.0f | %.0f | %.2fx | %.0f%% |\n", w, h, dp, rows[ri].p50,
                    rows[ri].p50 / dp, 100.0 * rows[ri].mem_gib / (d.bytes / double(1ull << 30)));
        ++ri;
        cudaFree(color);
      }
    } else {
      std::printf("\ndense baseline: could not allocate level 0 as one texture\n");
    }
  }
  BenchLru(1u << 20);
  return 0;
}
