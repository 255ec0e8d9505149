// RenderService implementation: sessions, the per-volume render and fetch threads, frame
// encoding and the gRPC methods.
#include "server/service/render_service.h"

#include <png.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <cstring>
#include <deque>
#include <functional>
#include <random>
#include <set>
#include <thread>
#include <vector>

#include "brickstore/server/auth.h"
#include "brickstore/server/write_stall.h"
#include "server/core/transfer_function.h"
#include "server/service/image_encode.h"

namespace gvx {
namespace pb = gvx::render::v1;
namespace bpb = gvx::brickstore::v1;
using Clock = std::chrono::steady_clock;

namespace {
double MsSince(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}
// What a viewer gets when a brick store call failed with `code` because the node cannot use
// the store: UNAVAILABLE, as docs/protocol.md promises, whether the store is down, busy, or
// refuses the node's own credentials (a viewer's UNAUTHENTICATED would wrongly blame the viewer's
// token). OK for the failures that are the request's own (NOT_FOUND, ...).
grpc::Status BrickStoreUnusable(grpc::StatusCode code) {
  if (code == grpc::StatusCode::UNAVAILABLE || code == grpc::StatusCode::DEADLINE_EXCEEDED)
    return grpc::Status(grpc::StatusCode::UNAVAILABLE, "brick store unreachable");
  if (code == grpc::StatusCode::UNAUTHENTICATED || code == grpc::StatusCode::PERMISSION_DENIED)
    return grpc::Status(grpc::StatusCode::UNAVAILABLE,
                        "render node cannot authenticate to the brick store");
  // Its --max-streams streams are running (a large index comes by GetBrickIndex): for a while.
  if (code == grpc::StatusCode::RESOURCE_EXHAUSTED)
    return grpc::Status(grpc::StatusCode::UNAVAILABLE, "brick store busy; try again");
  return grpc::Status::OK;
}
std::string NewSessionId() {
  std::random_device rd;
  static const char* hex = "0123456789abcdef";
  std::string s;
  for (int i = 0; i < 4; ++i) {
    uint32_t v = rd();
    for (int k = 0; k < 8; ++k) s += hex[(v >> (4 * k)) & 15];
  }
  return s;
}
}  // namespace

// A rendered frame waiting for its stream's writer (encoding happens there, off the render
// thread).
struct OutFrame {
  Image img;
  uint64_t seq = 0;
  bool converged = false;
  pb::ImageEncoding encoding = pb::IMAGE_ENCODING_UNSPECIFIED;
  int jpeg_quality = 80;
  uint32_t view_w = 0, view_h = 0;
  pb::FrameStats stats;
};

enum class Phase { kIdle, kMoving, kRefining };

struct Session {
  std::string id, volume_id;
  std::shared_ptr<VolumeRt> vol;
  bool oneshot = false;  // a RenderImage call
  // --- guarded by vol->mu ---
  bool has_pending = false;
  ViewRequest pending;
  ViewRequest cur;
  Phase phase = Phase::kIdle;
  Clock::time_point last_update{}, last_render{};
  uint32_t abandoned_frames = 0;  // since the last frame sent (FrameStats.abandoned_frames)
  bool new_data = false;
  uint64_t bytes_mark = 0;
  Clock::time_point last_emit{};
  bool last_connected = true;
  // --- guarded by out_mu ---
  std::mutex out_mu;
  std::condition_variable out_cv;
  std::deque<OutFrame> out;
  bool work_done = true;  // no pending view and the current one finished
  bool has_error = false;
  grpc::Status error;
  // --- atomics ---
  std::atomic<bool> streaming{false}, reader_done{false}, closed{false};
  std::atomic<uint64_t> frames_sent{0};  // Frame.frame_number: per session, over its streams
  // --- guarded by RenderService::mu_ ---
  Clock::time_point last_active = Clock::now();

  void Push(OutFrame f, bool finished) {
    std::lock_guard<std::mutex> l(out_mu);
    // Latest wins on the way out too: an unsent frame that is not converged is replaced.
    if (!out.empty() && !out.back().converged) out.pop_back();
    out.push_back(std::move(f));
    while (out.size() > 3) out.pop_front();
    if (finished) work_done = true;
    out_cv.notify_all();
  }
  void Fail(grpc::Status s) {
    std::lock_guard<std::mutex> l(out_mu);
    if (!has_error) {
      has_error = true;
      error = std::move(s);
    }
    out_cv.notify_all();
  }
  void Wake() {
    std::lock_guard<std::mutex> l(out_mu);
    out_cv.notify_all();
  }
};

struct VolumeRt {
  std::string id;
  BrickStoreConnection* conn = nullptr;
  std::unique_ptr<RemoteBrickSource> src;
  std::unique_ptr<HostBrickCache> host;  // decoded bricks in host memory, before `src`
  std::unique_ptr<Renderer> renderer;
  BrickSource* bricks() { return host ? static_cast<BrickSource*>(host.get()) : src.get(); }
  bool reduce = false;  // CPU device: half resolution while moving
  int settle_ms = 120;
  // --- guarded by RenderService::vol_mu_ ---
  uint32_t users = 0;                // sessions (and RenderImage calls) holding the volume
  Clock::time_point last_used = Clock::now();  // when `users` last dropped to 0
  std::mutex mu;
  std::condition_variable cv, fetch_cv;
  std::vector<std::shared_ptr<Session>> sessions;
  size_t rr = 0;
  // The sessions rendered since the renderer's usage stamp last advanced (compared, never
  // dereferenced). The sessions' frames of one round share a stamp (ViewParams::same_stamp), so
  // that the LRU keeps every session's bricks: with separate stamps, two views whose bricks did
  // not fit in the cache together evicted each other's for as long as both stayed open. A
  // session's second frame starts the next round.
  std::set<const Session*> round;
  bool stop = false;
  // Fetch hand-off.
  bool job_ready = false, fetch_busy = false, result_ready = false;
  std::vector<uint32_t> job_nodes, res_nodes;
  std::vector<BrickKey> job_keys;
  std::vector<uint8_t> res_buf;
  std::vector<bool> res_ok;
  uint32_t resident = 0;
  // CPU device: milliseconds per pixel of recent moving frames, to pick the reduction.
  double ms_per_px = 0;
  // The session whose full-size frame is being rendered (null otherwise). A new view for it
  // sets `abandon`, which stops that frame (Renderer::SetAbandonFlag): on the CPU a full-size
  // frame takes a good part of a second, and the client's next view should not wait for it.
  const Session* rendering_full = nullptr;
  std::atomic<bool> abandon{false};
  // Another store is under this id on the brick store now, or none is (RemoteBrickSource::
  // replaced / removed, or a newer header or NOT_FOUND seen when a session opened): this
  // runtime's index describes a store that is no longer served.
  std::atomic<bool> replaced{false};
  bool removed = false;  // ... because the store is gone (guarded by mu; set with `replaced`)

  // What the sessions of a replaced (or removed) volume end with. REQUIRES: mu held.
  grpc::Status StaleError() const {
    if (removed)
      return grpc::Status(grpc::StatusCode::NOT_FOUND,
                          "volume " + id + " was removed from the brick store");
    return grpc::Status(grpc::StatusCode::FAILED_PRECONDITION,
                        "volume " + id + " was replaced on the brick store; open it again");
  }
  // Ends every session of the volume with StaleError. REQUIRES: mu held.
  void MarkReplacedLocked(bool gone = false) {
    if (replaced.load()) return;
    removed = gone;
    replaced = true;
    for (auto& ss : sessions) ss->Fail(StaleError());
    std::fprintf(stderr, "gvx-render: volume %s was %s the brick store; its %zu session(s) end%s\n",
                 id.c_str(), gone ? "removed from" : "replaced on", sessions.size(),
                 gone ? "" : ", new sessions load the new store");
    std::fflush(stderr);
  }
  std::thread render_thread, fetch_thread;

  void Start() {
    render_thread = std::thread([this] { RenderLoop(); });
    fetch_thread = std::thread([this] { FetchLoop(); });
  }
  void Stop() {
    {
      std::lock_guard<std::mutex> l(mu);
      stop = true;
      abandon.store(true);  // a frame being rendered stops part-way
      cv.notify_all();
      fetch_cv.notify_all();
    }
    src->CancelFetches();  // the fetch thread may wait in a FetchBricks (up to 10 s)
    if (render_thread.joinable()) render_thread.join();
    if (fetch_thread.joinable()) fetch_thread.join();
  }
  void Detach(const Session* s) {
    std::lock_guard<std::mutex> l(mu);
    sessions.erase(std::remove_if(sessions.begin(), sessions.end(),
                                  [&](const std::shared_ptr<Session>& p) { return p.get() == s; }),
                   sessions.end());
  }

  void FetchLoop() {
    std::unique_lock<std::mutex> l(mu);
    while (!stop) {
      fetch_cv.wait_for(l, std::chrono::milliseconds(200), [&] { return stop || job_ready; });
      if (stop) break;
      if (!job_ready) {
        if (!conn->connected()) {
          l.unlock();
          conn->Probe();
          l.lock();
        }
        continue;
      }
      std::vector<uint32_t> nodes = std::move(job_nodes);
      std::vector<BrickKey> keys = std::move(job_keys);
      job_ready = false;
      l.unlock();
      std::vector<uint8_t> buf(keys.size() * src->brick_bytes());
      std::vector<bool> ok;
      bricks()->Fetch(keys, buf.data(), &ok);  // failures are per brick in `ok`
      l.lock();
      if (src->replaced() || src->removed()) MarkReplacedLocked(!src->replaced());
      res_nodes = std::move(nodes);
      res_buf = std::move(buf);
      res_ok = std::move(ok);
      result_ready = true;
      cv.notify_all();
    }
  }

  // Is session s due for a frame now? Otherwise lowers *wake to when it will be.
  bool Due(Session* s, Clock::time_point now, Clock::time_point* wake) {
    if (s->has_pending) return true;
    if (s->phase == Phase::kMoving) {
      // Still for settle_ms after the update was taken and after its frame went out (a client
      // answering each frame with the next update never waits behind a full-size frame).
      const auto settle = std::max(s->last_update, s->last_render) + std::chrono::milliseconds(settle_ms);
      if (now >= settle || s->new_data) return true;
      *wake = std::min(*wake, settle);
      return false;
    }
    if (s->phase == Phase::kRefining) {
      if (s->new_data) return true;
      if (fetch_busy) return false;  // the result will wake us
      const auto t = s->last_render + std::chrono::milliseconds(conn->connected() ? 20 : 200);
      if (now >= t) return true;
      *wake = std::min(*wake, t);
    }
    return false;
  }

  void RenderLoop() {
    std::unique_lock<std::mutex> l(mu);
    Image img;
    Clock::time_point result_since{};
    while (!stop) {
      // Fetched bricks are uploaded between frames, but a new view from a client goes first
      // (its frame should not wait behind an upload), unless the bricks have waited 50 ms.
      bool view_waiting = false;
      for (auto& ss : sessions) view_waiting = view_waiting || ss->has_pending;
      if (result_ready && result_since == Clock::time_point{}) result_since = Clock::now();
      if (result_ready &&
          (!view_waiting || Clock::now() - result_since > std::chrono::milliseconds(50))) {
        result_since = Clock::time_point{};
        std::vector<uint32_t> nodes = std::move(res_nodes);
        std::vector<uint8_t> buf = std::move(res_buf);
        std::vector<bool> ok = std::move(res_ok);
        result_ready = false;
        l.unlock();
        FrameStats ds;
        Status s = renderer->Deliver(nodes, buf.data(), ok, &ds);
        if (!s.ok()) std::fprintf(stderr, "gvx-render: %s: upload failed: %s\n", id.c_str(), s.message().c_str());
        l.lock();
        resident = std::min(renderer->pool_config().slot_count, resident + ds.uploaded);
        fetch_busy = false;
        for (auto& ss : sessions) ss->new_data = true;
        continue;
      }
      const auto now = Clock::now();
      auto wake = now + std::chrono::seconds(1);
      std::shared_ptr<Session> pick;
      const size_t n = sessions.size();
      // Newest views first, then refinement, round robin among sessions; but a session that is
      // due and has had no frame for kStarve goes before anyone's new view, so that while one
      // client drags (a new view every few ms) the other sessions of its volume, and RenderImage
      // calls, still converge (they used to wait for the drag to end, RenderImage past its
      // deadline).
      constexpr auto kStarve = std::chrono::milliseconds(100);
      for (int pass = 0; pass < 3 && !pick; ++pass)
        for (size_t k = 0; k < n && !pick; ++k) {
          auto& s = sessions[(rr + k) % n];
          const bool take = pass == 0   ? !s->has_pending && now - s->last_render >= kStarve &&
                                              Due(s.get(), now, &wake)
                            : pass == 1 ? s->has_pending
                                        : Due(s.get(), now, &wake);
          if (take) {
            pick = s;
            rr = (rr + k + 1) % std::max<size_t>(n, 1);
          }
        }
      if (!pick || replaced) {  // a replaced volume's sessions have ended
        cv.wait_until(l, wake);
        continue;
      }
      Session* s = pick.get();
      // A frame that shows nothing new (no new view, no new bricks, same connection state) is
      // sent at most once a second: a heartbeat while the brick store is down.
      bool fresh = s->new_data || s->has_pending;
      if (s->has_pending) {
        s->cur = std::move(s->pending);
        s->has_pending = false;
        s->last_update = now;
        s->phase = (s->oneshot || s->cur.quality == pb::QUALITY_FULL) ? Phase::kRefining
                                                                      : Phase::kMoving;
      } else if (s->phase == Phase::kMoving && s->cur.quality != pb::QUALITY_INTERACTIVE &&
                 now >= std::max(s->last_update, s->last_render) + std::chrono::milliseconds(settle_ms)) {
        s->phase = Phase::kRefining;
        fresh = true;
      }
      s->new_data = false;
      ViewParams v = s->cur.view;
      // The frame's pixels stay in the renderer's host buffer (pinned on CUDA) and are copied
      // once, into the frame that goes out, instead of twice (into `img`, then into it).
      v.image_in_backend = true;
      const bool reduced = s->phase == Phase::kMoving && reduce;
      if (reduced) {
        // At least half size; smaller when the last moving frames say half size would take
        // longer than kMovingTargetMs (at most 1/8).
        constexpr double kMovingTargetMs = 40;
        double div = 2;
        if (ms_per_px > 0)
          div = std::sqrt(double(v.width) * v.height * ms_per_px / kMovingTargetMs);
        // Steps, so the size does not jitter from frame to frame.
        for (double step : {2.0, 3.0, 4.0, 6.0, 8.0})
          if (step >= div || step == 8.0) { div = step; break; }
        v.width = std::max(1u, uint32_t(v.width / div));
        v.height = std::max(1u, uint32_t(v.height / div));
      }
      v.same_stamp = !round.empty() && !round.count(s);
      if (!v.same_stamp) round.clear();
      round.insert(s);
      const uint64_t seq = s->cur.sequence;
      rendering_full = s->phase == Phase::kRefining && !s->oneshot ? s : nullptr;
      abandon.store(false);
      l.unlock();

      FrameStats st;
      Status rs = renderer->RenderOnly(v, &img, &st);
      l.lock();
      rendering_full = nullptr;
      if (st.abandoned) ++s->abandoned_frames;
      if (!rs.ok()) {
        s->phase = Phase::kIdle;
        s->Fail(grpc::Status(grpc::StatusCode::INTERNAL, "render failed"));
        std::fprintf(stderr, "gvx-render: %s: render failed: %s\n", id.c_str(), rs.message().c_str());
        continue;
      }
      s->last_render = Clock::now();
      if (reduced) {
        const double m = st.render_ms / (double(v.width) * v.height);
        ms_per_px = ms_per_px > 0 ? 0.5 * (ms_per_px + m) : m;
      }
      const bool full = s->phase == Phase::kRefining;
      const bool converged = full && st.misses == 0 && !st.abandoned;
      bool finished = false;
      if (converged || (s->phase == Phase::kMoving && s->cur.quality == pb::QUALITY_INTERACTIVE)) {
        s->phase = Phase::kIdle;
        finished = !s->has_pending;
      }
      const bool connected = conn->connected();
      fresh = fresh || connected != s->last_connected ||
              Clock::now() - s->last_emit >= std::chrono::seconds(1);
      // An abandoned frame is incomplete: never shown (its session has a newer view waiting).
      const bool emit = !st.abandoned && (converged || s->oneshot ||
                                          (s->cur.quality != pb::QUALITY_FULL && fresh));
      if (emit) {
        s->last_emit = Clock::now();
        s->last_connected = connected;
      }
      if (emit || finished) {
        OutFrame f;
        f.seq = seq;
        f.converged = converged;
        f.encoding = s->cur.encoding;
        f.jpeg_quality = s->cur.jpeg_quality;
        f.view_w = s->cur.view.width;
        f.view_h = s->cur.view.height;
        f.stats.set_render_ms(st.render_ms);
        f.stats.set_misses(st.misses);
        f.stats.set_cache_fill(double(resident) / renderer->pool_config().slot_count);
        const uint64_t total = src->bytes_fetched();
        f.stats.set_bytes_fetched(total - s->bytes_mark);
        s->bytes_mark = total;
        f.stats.set_brickstore_connected(connected);
        f.stats.set_abandoned_frames(s->abandoned_frames);
        if (emit) {
          // `img` keeps its depth and value buffers for the next frame.
          f.img.width = img.width;
          f.img.height = img.height;
          const uint32_t* px = renderer->host_image();
          f.img.rgba.assign(px, px + size_t(img.width) * img.height);
          f.img.depth = img.depth;
          f.img.value = img.value;
          s->abandoned_frames = 0;
          s->Push(std::move(f), finished);
        } else {
          std::lock_guard<std::mutex> ol(s->out_mu);
          s->work_done = true;
          s->out_cv.notify_all();
        }
      }
      // The frame is on its way; now the miss list: refinement and the upstream request.
      if (fetch_busy) continue;
      l.unlock();
      std::vector<std::pair<uint32_t, BrickKey>> req =
          renderer->TakeRequests(renderer->pool_config().max_uploads, &st);
      l.lock();
      if (st.refined > 0) s->new_data = true;  // new children: the next frame asks for them
      if (!req.empty()) {
        job_nodes.clear();
        job_keys.clear();
        for (auto& q : req) {
          job_nodes.push_back(q.first);
          job_keys.push_back(q.second);
        }
        job_ready = true;
        fetch_busy = true;
        fetch_cv.notify_all();
      }
    }
  }
};

// --- frames on the wire -------------------------------------------------------------------------

namespace {

bool IsValueFormat(pb::PixelFormat pf) {
  return pf == pb::PIXEL_FORMAT_GRAY16 || pf == pb::PIXEL_FORMAT_GRAY_FLOAT32;
}

// GRAY16's mapping from the stored value: stored = pixel * slope + intercept (render.proto,
// PixelFormat). Integer stores map exactly; a float store spreads its value range.
void Gray16Mapping(const VolumeInfo& info, double* slope, double* intercept) {
  *slope = 1;
  *intercept = 0;
  if (info.dtype == DType::kInt16) {
    *intercept = -32768;
  } else if (info.dtype == DType::kFloat32) {
    const double span = info.value_max - info.value_min;
    *intercept = std::isfinite(info.value_min) ? info.value_min : 0;
    if (std::isfinite(span) && span > 0) *slope = span / 65535.0;
  }
}

// A 16-bit grey PNG (big-endian samples, as PNG stores them). Here rather than beside
// EncodePng because only RenderImage's value output needs it.
Status EncodePngGray16(const uint16_t* px, uint32_t w, uint32_t h, std::string* out) {
  out->clear();
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
  if (!png) return Status::Error("png_create_write_struct failed");
  png_infop info = png_create_info_struct(png);
  std::vector<uint8_t> row(size_t(w) * 2);
  if (setjmp(png_jmpbuf(png))) {
    png_destroy_write_struct(&png, &info);
    return Status::Error("PNG encoding failed");
  }
  png_set_write_fn(
      png, out,
      [](png_structp p, png_bytep data, png_size_t n) {
        static_cast<std::string*>(png_get_io_ptr(p))->append(reinterpret_cast<const char*>(data), n);
      },
      [](png_structp) {});
  png_set_IHDR(png, info, w, h, 16, PNG_COLOR_TYPE_GRAY, PNG_INTERLACE_NONE,
               PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
  png_set_compression_level(png, 1);
  png_write_info(png, info);
  for (uint32_t y = 0; y < h; ++y) {
    const uint16_t* src = px + size_t(y) * w;
    for (uint32_t x = 0; x < w; ++x) {
      row[2 * x] = uint8_t(src[x] >> 8);
      row[2 * x + 1] = uint8_t(src[x]);
    }
    png_write_row(png, row.data());
  }
  png_write_end(png, nullptr);
  png_destroy_write_struct(&png, &info);
  return Status::Ok();
}

// The value image of a MIP/MinIP/slice frame. A pixel was hit when its colour is opaque (the
// marcher writes alpha 1 exactly where it took a value, 0 elsewhere).
grpc::Status BuildValueImage(const OutFrame& f, pb::ImageEncoding enc, pb::PixelFormat pf,
                             const VolumeInfo& info, pb::Frame* out) {
  const size_t n = f.img.rgba.size();
  if (f.img.value.size() != n)
    return grpc::Status(grpc::StatusCode::INTERNAL, "the render core returned no values");
  std::string* bytes = out->mutable_image();
  out->set_rescale_slope(info.rescale_slope);
  out->set_rescale_intercept(info.rescale_intercept);
  auto hit = [&](size_t i) { return (f.img.rgba[i] >> 24) != 0; };
  if (pf == pb::PIXEL_FORMAT_GRAY_FLOAT32) {
    out->set_value_slope(1);
    out->set_value_intercept(0);
    std::vector<float> v(n);
    for (size_t i = 0; i < n; ++i) v[i] = hit(i) ? f.img.value[i] : std::nanf("");
    bytes->assign(reinterpret_cast<const char*>(v.data()), n * 4);  // little-endian hosts
    return grpc::Status::OK;
  }
  double slope, icpt;
  Gray16Mapping(info, &slope, &icpt);
  out->set_value_slope(slope);
  out->set_value_intercept(icpt);
  std::vector<uint16_t> g(n);
  for (size_t i = 0; i < n; ++i) {
    if (!hit(i)) {
      g[i] = 0;
      continue;
    }
    const double q = std::nearbyint((double(f.img.value[i]) - icpt) / slope);
    g[i] = uint16_t(std::isfinite(q) ? std::min(65535.0, std::max(0.0, q)) : 0.0);
  }
  if (enc == pb::IMAGE_ENCODING_PNG) {
    if (!EncodePngGray16(g.data(), f.img.width, f.img.height, bytes).ok())
      return grpc::Status(grpc::StatusCode::INTERNAL, "encoding failed");
  } else {
    bytes->resize(n * 2);
    for (size_t i = 0; i < n; ++i) {
      (*bytes)[2 * i] = char(g[i] & 255);
      (*bytes)[2 * i + 1] = char(g[i] >> 8);
    }
  }
  return grpc::Status::OK;
}

// `info`: the volume, for the value formats (GRAY16, GRAY_FLOAT32); may be null otherwise.
grpc::Status BuildFrame(OutFrame& f, uint64_t number, pb::PixelFormat pf, const VolumeInfo* info,
                        pb::Frame* out) {
  auto t0 = Clock::now();
  out->set_frame_number(number);
  out->set_sequence(f.seq);
  out->set_converged(f.converged);
  out->set_width(f.img.width);
  out->set_height(f.img.height);
  out->set_view_width(f.view_w);
  out->set_view_height(f.view_h);
  pb::ImageEncoding enc = f.encoding;
  if (enc == pb::IMAGE_ENCODING_UNSPECIFIED)
    enc = f.converged ? pb::IMAGE_ENCODING_PNG : pb::IMAGE_ENCODING_JPEG;
  if (pf == pb::PIXEL_FORMAT_UNSPECIFIED) pf = pb::PIXEL_FORMAT_RGBA8;
  if (enc == pb::IMAGE_ENCODING_JPEG) pf = pb::PIXEL_FORMAT_RGBA8;  // decodes to RGB(A)
  out->set_encoding(enc);
  out->set_pixel_format(pf);
  const uint32_t* px = f.img.rgba.data();
  const size_t n = f.img.rgba.size();
  std::string* bytes = out->mutable_image();
  Status s = Status::Ok();
  if (IsValueFormat(pf)) {
    if (!info || enc == pb::IMAGE_ENCODING_JPEG)
      return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT,
                          "GRAY16/GRAY_FLOAT32 are for RenderImage, PNG or RAW");
    if (pf == pb::PIXEL_FORMAT_GRAY_FLOAT32 && enc != pb::IMAGE_ENCODING_RAW)
      return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, "GRAY_FLOAT32 needs RAW encoding");
    grpc::Status vs = BuildValueImage(f, enc, pf, *info, out);
    if (!vs.ok()) return vs;
  } else if (enc == pb::IMAGE_ENCODING_JPEG) {
    s = EncodeJpeg(px, f.img.width, f.img.height, f.jpeg_quality, bytes);
  } else if (enc == pb::IMAGE_ENCODING_PNG) {
    if (pf == pb::PIXEL_FORMAT_RGBA_FLOAT32)
      return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, "RGBA_FLOAT32 needs RAW encoding");
    s = EncodePng(px, f.img.width, f.img.height, pf == pb::PIXEL_FORMAT_GRAY8 ? 1 : 4, bytes);
  } else {  // RAW
    if (pf == pb::PIXEL_FORMAT_RGBA8) {
      bytes->assign(reinterpret_cast<const char*>(px), n * 4);
    } else if (pf == pb::PIXEL_FORMAT_GRAY8) {
      bytes->resize(n);
      for (size_t i = 0; i < n; ++i) (*bytes)[i] = char(uint8_t(px[i]));
    } else {  // RGBA_FLOAT32: the 8-bit colours as floats (the core renders 8-bit colour)
      std::vector<float> fl(n * 4);
      for (size_t i = 0; i < n; ++i)
        for (int c = 0; c < 4; ++c) fl[i * 4 + c] = float((px[i] >> (8 * c)) & 255) / 255.0f;
      bytes->assign(reinterpret_cast<const char*>(fl.data()), fl.size() * 4);
    }
  }
  if (!s.ok()) return grpc::Status(grpc::StatusCode::INTERNAL, "encoding failed");
  if (!f.img.depth.empty()) {
    // +inf where nothing was hit, as the render core writes it and render.proto says.
    out->set_depth(reinterpret_cast<const char*>(f.img.depth.data()), f.img.depth.size() * 4);
  }
  *out->mutable_stats() = f.stats;
  out->mutable_stats()->set_encode_ms(MsSince(t0));
  return grpc::Status::OK;
}

}  // namespace

// --- the service ----------------------------------------------------------------------------------

RenderService::RenderService(BrickStoreConnection* conn, RenderNodeOptions opt)
    : conn_(conn), opt_(std::move(opt)) {
  opt_.max_volumes = std::max(1u, opt_.max_volumes);
  opt_.renderer.cache_gb = opt_.cache_gb / opt_.max_volumes;  // each volume's share
}

RenderService::~RenderService() { Shutdown(); }

void RenderService::Shutdown() {
  std::map<std::string, std::shared_ptr<VolumeRt>> vols;
  {
    std::lock_guard<std::mutex> l(vol_mu_);
    vols.swap(volumes_);
  }
  for (auto& v : vols) v.second->Stop();
}

grpc::Status RenderService::CheckAuth(grpc::ServerContext* ctx) const {
  return CheckCallAuth(ctx, opt_.token, opt_.require_client_cert);
}

grpc::Status RenderService::ListVolumes(grpc::ServerContext* ctx,
                                        const bpb::ListVolumesRequest* req,
                                        bpb::ListVolumesResponse* resp) {
  grpc::Status a = CheckAuth(ctx);
  if (!a.ok()) return a;
  std::unique_ptr<grpc::ClientContext> cctx =
      conn_->PrepareFor(ctx, std::chrono::milliseconds(10000));
  grpc::Status s = conn_->stub()->ListVolumes(cctx.get(), *req, resp);
  conn_->ReportFor(ctx, *cctx, s);
  if (!s.ok()) {
    grpc::Status down = BrickStoreUnusable(s.error_code());
    if (!down.ok()) return down;
  }
  return s;
}

// An open of one volume id in progress (GetVolumeRt); guarded by vol_mu_.
struct PendingOpen {
  bool done = false;
  std::shared_ptr<VolumeRt> vol;  // what it loaded; null when it failed
};

grpc::Status RenderService::WaitForOpenLocked(const grpc::ServerContext* ctx,
                                              const PendingOpen& open,
                                              std::unique_lock<std::mutex>* l) {
  while (!open.done) {
    if (ctx->IsCancelled()) return grpc::Status(grpc::StatusCode::CANCELLED, "cancelled");
    if (std::chrono::system_clock::now() >= ctx->deadline())
      return grpc::Status(grpc::StatusCode::DEADLINE_EXCEEDED,
                          "the volume was still being opened at the call's deadline");
    // Woken when the open is done; a cancel or the deadline wakes nothing, so look every 100 ms.
    open_cv_.wait_for(*l, std::chrono::milliseconds(100));
  }
  return grpc::Status::OK;
}

grpc::Status RenderService::GetVolumeRt(const grpc::ServerContext* ctx, const std::string& id,
                                        std::shared_ptr<VolumeRt>* out) {
  for (;;) {
    std::shared_ptr<VolumeRt> loaded, retired;
    {
      std::unique_lock<std::mutex> l(vol_mu_);
      // One open per id at a time: calls that want an id being opened wait for that open and
      // share what it loaded (the index is read once); if it failed, the next call tries.
      auto o = opening_.find(id);
      if (o != opening_.end()) {
        const std::shared_ptr<PendingOpen> open = o->second;
        grpc::Status w = WaitForOpenLocked(ctx, *open, &l);
        if (!w.ok()) return w;
        auto it = volumes_.find(id);
        const std::shared_ptr<VolumeRt>& v = open->vol;
        if (v && it != volumes_.end() && it->second == v && !v->replaced) {
          ++v->users;
          *out = v;
          return grpc::Status::OK;
        }
        continue;  // it failed, or what it loaded is gone already: open it again
      }
      auto it = volumes_.find(id);
      if (it != volumes_.end()) {
        if (it->second->replaced) retired = UnloadLocked(it);
        else loaded = it->second;
      }
    }
    // Its cache goes now, before the new store's is allocated (the node stays within
    // --cache-gb).
    if (retired) FreeVolume(std::move(retired), "replaced on the brick store");
    if (loaded) {
      // Is the store under this id still the one loaded? One GetVolume without the index. A
      // brick store that cannot be reached leaves the loaded volume in use (its cache serves it).
      uint32_t crc = 0;
      grpc::StatusCode code;
      const bool answered = RemoteBrickSource::CurrentHeaderCrc(conn_, id, ctx, &crc, &code).ok();
      const bool gone = code == grpc::StatusCode::NOT_FOUND;
      const bool same = !gone && (!answered || crc == 0 || crc == loaded->src->header_crc32c());
      {
        std::lock_guard<std::mutex> l(vol_mu_);
        auto it = volumes_.find(id);
        if (same && it != volumes_.end() && it->second == loaded && !loaded->replaced) {
          ++loaded->users;
          *out = loaded;
          return grpc::Status::OK;
        }
        if (!same) {
          {
            std::lock_guard<std::mutex> vl(loaded->mu);
            loaded->MarkReplacedLocked(gone);
          }
          if (it != volumes_.end() && it->second == loaded) retired = UnloadLocked(it);
        }
      }
      if (retired) FreeVolume(std::move(retired), "replaced on the brick store");
      if (gone) return grpc::Status(grpc::StatusCode::NOT_FOUND, "unknown volume");
    }
    std::shared_ptr<PendingOpen> mine;
    {
      std::lock_guard<std::mutex> l(vol_mu_);
      if (opening_.count(id) || volumes_.count(id)) continue;  // another call came first
      mine = opening_[id] = std::make_shared<PendingOpen>();
    }
    grpc::Status st = LoadVolume(ctx, id, out);
    std::lock_guard<std::mutex> l(vol_mu_);
    mine->done = true;
    if (st.ok()) mine->vol = *out;
    opening_.erase(id);
    open_cv_.notify_all();
    return st;
  }
}

grpc::Status RenderService::LoadVolume(const grpc::ServerContext* ctx, const std::string& id,
                                       std::shared_ptr<VolumeRt>* out) {
  // The volume's description from the brick store, without holding vol_mu_ (a slow or stalled
  // store must not hold up calls on volumes already loaded) and before any loaded volume is
  // freed for it (an unknown id costs nothing); within the caller's deadline, so that callers
  // who gave up do not keep the server threads.
  std::unique_ptr<RemoteBrickSource> src;
  grpc::StatusCode code;
  bool too_large;
  const uint64_t max_index_bytes = opt_.max_index_mb << 20;
  Status s = RemoteBrickSource::Open(conn_, id, ctx, max_index_bytes, &src, &code, &too_large);
  // The store was replaced between Open's GetVolume and its GetBrickIndex (which names the
  // header it expects): the new one is complete, so read it again.
  for (int again = 0; again < 2 && code == grpc::StatusCode::FAILED_PRECONDITION; ++again)
    s = RemoteBrickSource::Open(conn_, id, ctx, max_index_bytes, &src, &code, &too_large);
  if (too_large) {
    // Not the store's fault, nor a state that passes: this node's limit. The sizes only (no
    // patient data), in the log and for the client.
    const std::string limit = std::to_string(opt_.max_index_mb);
    std::fprintf(stderr, "gvx-render: volume %s: %s, more than --max-index-mb %s; not loaded\n",
                 id.c_str(), s.message().c_str(), limit.c_str());
    std::fflush(stderr);
    return grpc::Status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                        "the volume is too large for this node: " + s.message() +
                            ", more than its --max-index-mb (" + limit + ")");
  }
  if (!s.ok()) {
    if (code == grpc::StatusCode::NOT_FOUND || code == grpc::StatusCode::INVALID_ARGUMENT)
      return grpc::Status(code, "unknown volume");
    grpc::Status down = BrickStoreUnusable(code);
    if (!down.ok()) return down;
    std::fprintf(stderr, "gvx-render: volume %s: %s\n", id.c_str(), s.message().c_str());
    return grpc::Status(grpc::StatusCode::INTERNAL, "cannot load the volume's index");
  }
  std::unique_lock<std::mutex> l(vol_mu_);
  for (;;) {
    auto it = volumes_.find(id);
    if (it != volumes_.end()) {  // not while this call holds the id's open (GetVolumeRt)
      ++it->second->users;
      *out = it->second;
      return grpc::Status::OK;
    }
    if (volumes_.size() + unloading_ < opt_.max_volumes) break;
    // A slot is needed: free the volume unused the longest, if one has no sessions. It is
    // stopped with vol_mu_ released (calls on the other volumes go on meanwhile), so then look
    // again: another call may have loaded this id, or taken the slot.
    auto victim = volumes_.end();
    for (auto i = volumes_.begin(); i != volumes_.end(); ++i)
      if (i->second->users == 0 &&
          (victim == volumes_.end() || i->second->last_used < victim->second->last_used))
        victim = i;
    if (victim != volumes_.end()) {
      std::shared_ptr<VolumeRt> freed = UnloadLocked(victim);
      l.unlock();
      FreeVolume(std::move(freed), "its cache share was needed for another volume");
      l.lock();
      continue;
    }
    if (unloading_ == 0)
      return grpc::Status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                          "the node has its maximum of " + std::to_string(opt_.max_volumes) +
                              " volumes open (--max-volumes), each with sessions; close the "
                              "sessions of another volume first");
    // A volume without sessions is being freed by another call: its slot may be this one's.
    const uint64_t freed = volumes_freed_;
    unload_cv_.wait(l, [&] { return volumes_freed_ != freed; });
  }
  auto v = std::make_shared<VolumeRt>();
  v->id = id;
  v->conn = conn_;
  v->settle_ms = opt_.settle_ms;
  v->src = std::move(src);
  if (opt_.host_cache_gb > 0)
    v->host.reset(new HostBrickCache(
        v->src.get(), uint64_t(opt_.host_cache_gb / opt_.max_volumes * double(1ull << 30))));
  s = Renderer::Create(v->bricks(), opt_.renderer, &v->renderer);
  if (!s.ok()) {
    std::fprintf(stderr, "gvx-render: volume %s: %s\n", id.c_str(), s.message().c_str());
    return grpc::Status(grpc::StatusCode::FAILED_PRECONDITION, "cannot create a renderer: " + s.message());
  }
  v->renderer->SetAbandonFlag(&v->abandon);
  v->reduce = v->renderer->device_name().find("cpu") != std::string::npos ||
              v->renderer->device_name().find("CPU") != std::string::npos;
  v->Start();
  std::fprintf(stderr, "gvx-render: volume %s loaded on %s (%u brick slots, %.2f GB), %zu of %u loaded\n",
               id.c_str(), v->renderer->device_name().c_str(), v->renderer->pool_config().slot_count,
               opt_.renderer.cache_gb, volumes_.size() + 1, opt_.max_volumes);
  std::fflush(stderr);
  v->users = 1;
  volumes_[id] = v;
  *out = v;
  return grpc::Status::OK;
}

std::shared_ptr<VolumeRt> RenderService::UnloadLocked(
    std::map<std::string, std::shared_ptr<VolumeRt>>::iterator it) {
  std::shared_ptr<VolumeRt> v = it->second;
  volumes_.erase(it);
  ++unloading_;
  return v;
}

void RenderService::FreeVolume(std::shared_ptr<VolumeRt> v, const char* why) {
  // No session renders on it any more (none is left, or its store was replaced and they have
  // ended): its fetch is cancelled and its threads joined. Sessions not yet freed keep the
  // stopped runtime: their calls use only its src and refuse views (replaced); nothing touches
  // the renderer once its threads have stopped.
  v->Stop();
  v->renderer.reset();  // before the host cache it reads from
  v->host.reset();
  std::lock_guard<std::mutex> l(vol_mu_);
  --unloading_;
  ++volumes_freed_;
  unload_cv_.notify_all();
  std::fprintf(stderr, "gvx-render: volume %s freed (%s), %zu loaded\n", v->id.c_str(), why,
               volumes_.size());
  std::fflush(stderr);
}

void RenderService::ReleaseVolume(VolumeRt* v) {
  std::lock_guard<std::mutex> l(vol_mu_);
  if (v->users > 0 && --v->users == 0) v->last_used = Clock::now();
}

grpc::Status RenderService::NewSession(const grpc::ServerContext* ctx, const std::string& volume_id,
                                       bool oneshot, std::shared_ptr<Session>* out) {
  {
    std::lock_guard<std::mutex> l(mu_);
    if (sessions_.size() >= opt_.max_sessions)
      return grpc::Status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                          "the node holds its maximum of " + std::to_string(opt_.max_sessions) +
                              " sessions");
  }
  std::shared_ptr<VolumeRt> vol;
  grpc::Status st = GetVolumeRt(ctx, volume_id, &vol);
  if (!st.ok()) return st;
  auto s = std::make_shared<Session>();
  s->id = NewSessionId();
  s->volume_id = volume_id;
  s->vol = vol;
  s->oneshot = oneshot;
  bool full;
  {
    std::lock_guard<std::mutex> l(mu_);
    full = sessions_.size() >= opt_.max_sessions;
    if (!full) sessions_[s->id] = s;
  }
  if (full) {
    ReleaseVolume(vol.get());
    return grpc::Status(grpc::StatusCode::RESOURCE_EXHAUSTED, "the node is full");
  }
  {
    std::lock_guard<std::mutex> l(vol->mu);
    s->bytes_mark = vol->src->bytes_fetched();
    vol->sessions.push_back(s);
  }
  *out = s;
  return grpc::Status::OK;
}

std::shared_ptr<Session> RenderService::FindSession(const std::string& id) {
  std::lock_guard<std::mutex> l(mu_);
  auto it = sessions_.find(id);
  return it == sessions_.end() ? nullptr : it->second;
}

void RenderService::FreeSession(const std::string& id, const char* why) {
  std::shared_ptr<Session> s;
  size_t left;
  {
    std::lock_guard<std::mutex> l(mu_);
    auto it = sessions_.find(id);
    if (it == sessions_.end()) return;
    s = it->second;
    sessions_.erase(it);
    left = sessions_.size();
  }
  s->vol->Detach(s.get());
  ReleaseVolume(s->vol.get());
  s->closed = true;
  s->Wake();
  if (!s->oneshot || opt_.log_requests) {
    std::fprintf(stderr, "gvx-render: session on %s closed (%s), %zu open\n", s->volume_id.c_str(),
                 why, left);
    std::fflush(stderr);
  }
}

grpc::Status RenderService::OpenSession(grpc::ServerContext* ctx,
                                        const pb::OpenSessionRequest* req,
                                        pb::OpenSessionResponse* resp) {
  grpc::Status a = CheckAuth(ctx);
  if (!a.ok()) return a;
  std::shared_ptr<Session> s;
  grpc::Status st = NewSession(ctx, req->volume_id(), false, &s);
  if (!st.ok()) return st;
  // A client that gave up meanwhile (its deadline passed while the volume loaded, or while the
  // check of a loaded volume's store waited on a stalled brick store; or it cancelled) never
  // learns the session's id: it would hold a session slot until --session-idle-s. One that
  // gives up after this check, before gRPC has sent the answer, or that takes none of the
  // answer until AnswerSendBound ends the call, is OpenAnswerWatch's.
  const bool late = std::chrono::system_clock::now() >= ctx->deadline();
  if (late || ctx->IsCancelled()) {
    FreeSession(s->id, "its client gave up before the session was opened");
    return grpc::Status(late ? grpc::StatusCode::DEADLINE_EXCEEDED : grpc::StatusCode::CANCELLED,
                        "the call ended before the session was opened");
  }
  const RemoteBrickSource& src = *s->vol->src;
  const VolumeInfo& info = src.info();
  resp->set_session_id(s->id);
  *resp->mutable_volume() = src.summary();
  for (double m : info.patient_matrix) resp->add_patient_matrix(m);
  resp->set_value_min(info.value_min);
  resp->set_value_max(info.value_max);
  resp->set_window_center(info.window_center);
  resp->set_window_width(info.has_window ? info.window_width : 0);
  for (const std::string& p : PresetNames()) resp->add_presets(p);
  resp->set_rescale_slope(info.rescale_slope);
  resp->set_rescale_intercept(info.rescale_intercept);
  for (const std::string& n : info.notes) resp->add_notes(n);
  size_t open;
  {
    std::lock_guard<std::mutex> l(mu_);
    open = sessions_.size();
  }
  std::fprintf(stderr, "gvx-render: session opened on %s, %zu open\n", req->volume_id().c_str(), open);
  std::fflush(stderr);
  return grpc::Status::OK;
}

grpc::Status RenderService::ApplyUpdate(Session* s, const pb::ViewUpdate& u, bool want_value) {
  ViewRequest r;
  grpc::Status st = ConvertView(u, s->vol->src->info(), opt_.limits, &r);
  if (!st.ok()) return st;
  r.view.want_value = want_value;
  if (s->oneshot) r.quality = pb::QUALITY_FULL;
  VolumeRt* v = s->vol.get();
  std::lock_guard<std::mutex> l(v->mu);
  if (v->replaced) return v->StaleError();
  s->pending = std::move(r);  // latest wins: an older pending view is dropped here
  s->has_pending = true;
  if (v->rendering_full == s) v->abandon.store(true);  // its full-size frame is out of date
  {
    std::lock_guard<std::mutex> ol(s->out_mu);
    s->work_done = false;
  }
  v->cv.notify_all();
  return grpc::Status::OK;
}

namespace {
// The last frame of a stream the node ends with an error while the client may still be sending
// (see Interact): no image, the status in error_code / error_message.
pb::Frame ErrorFrame(uint64_t number, const grpc::Status& st) {
  pb::Frame last;
  last.set_frame_number(number);
  last.set_error_code(uint32_t(st.error_code()));
  last.set_error_message(st.error_message());
  return last;
}

struct CountGuard {
  std::atomic<uint32_t>* n;
  ~CountGuard() { n->fetch_sub(1); }
};

// The status of an Interact stream's frame write that stalled (BoundedWriter's `why`).
std::string FrameStallWhy(int limit_ms) {
  return "a frame could not be sent for " + std::to_string(limit_ms) +
         " ms: the client reads no frames (--write-stall-timeout-ms)";
}

// OpenSession's answer, like RenderImage's, is sent by gRPC after the handler has returned. The
// handler frees the session of a client that gave up before it returned; one whose deadline
// passes (or who cancels) after that, while the answer waits to be sent (the client gives it no
// flow-control window, or the moment merely falls between the two), never learns the session's
// id, and the session would hold its slot until --session-idle-s. This interceptor sees the
// send: at PRE_SEND_MESSAGE it notes the session id the answer carries, and at
// POST_SEND_MESSAGE, if the send failed (gRPC ended the call at its deadline or on the client's
// cancel, or AnswerSendBound cancelled it at --write-stall-timeout-ms, and the answer never went
// out whole), it frees that session. An answer that did go
// out but reached a client whose own clock had already given up (the bytes in flight) cannot be
// told apart here; that session goes at --session-idle-s as before.
//
// Thread-safety: Intercept runs on the call's server thread; `unsent` is called from there.
class OpenAnswerWatch final : public grpc::experimental::Interceptor {
 public:
  explicit OpenAnswerWatch(const std::function<void(const std::string&)>* unsent)
      : unsent_(unsent) {}

  void Intercept(grpc::experimental::InterceptorBatchMethods* methods) override {
    using Hook = grpc::experimental::InterceptionHookPoints;
    if (methods->QueryInterceptionHookPoint(Hook::PRE_SEND_MESSAGE)) {
      // The synchronous API hands the answer over unserialized (SendMessagePtr).
      const auto* answer = static_cast<const pb::OpenSessionResponse*>(methods->GetSendMessage());
      if (answer) session_id_ = answer->session_id();
    }
    if (methods->QueryInterceptionHookPoint(Hook::POST_SEND_MESSAGE) && !session_id_.empty() &&
        !methods->GetSendMessageStatus())
      (*unsent_)(session_id_);
    methods->Proceed();
  }

 private:
  const std::function<void(const std::string&)>* unsent_;  // owned by the factory
  std::string session_id_;  // the answer's, once it is being sent
};

class OpenAnswerWatchFactory final
    : public grpc::experimental::ServerInterceptorFactoryInterface {
 public:
  explicit OpenAnswerWatchFactory(std::function<void(const std::string&)> unsent)
      : method_(std::string("/") + pb::Render::service_full_name() + "/OpenSession"),
        unsent_(std::move(unsent)) {}
  grpc::experimental::Interceptor* CreateServerInterceptor(
      grpc::experimental::ServerRpcInfo* info) override {
    if (method_ != info->method()) return nullptr;
    return new OpenAnswerWatch(&unsent_);
  }

 private:
  const std::string method_;
  const std::function<void(const std::string&)> unsent_;
};
}  // namespace

std::vector<std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface>>
RenderService::Interceptors() {
  std::vector<std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface>> v;
  v.push_back(std::make_unique<AnswerSendBoundFactory>(opt_.write_stall_timeout_ms, "gvx-render",
                                                      pb::Render::service_full_name()));
  v.push_back(std::make_unique<OpenAnswerWatchFactory>([this](const std::string& id) {
    FreeSession(id, "its answer did not reach its client: the call ended before it was sent");
  }));
  return v;
}

bool RenderService::ReadFirstView(grpc::ServerContext* ctx,
                                  grpc::ServerReaderWriter<pb::Frame, pb::ViewUpdate>* stream,
                                  pb::ViewUpdate* first, grpc::Status* status) {
  // Read on a helper thread: the synchronous API's Read has no timeout, and only a cancel ends
  // it, so the handler waits for it with one.
  std::mutex mu;
  std::condition_variable cv;
  bool done = false, got = false;
  std::thread reader([&] {
    const bool ok = stream->Read(first);
    std::lock_guard<std::mutex> l(mu);
    got = ok;
    done = true;
    cv.notify_all();
  });
  *status = grpc::Status::OK;
  std::unique_lock<std::mutex> l(mu);
  const int limit_ms = opt_.first_view_timeout_ms;
  if (!cv.wait_for(l, std::chrono::milliseconds(limit_ms), [&] { return done; })) {
    *status = grpc::Status(grpc::StatusCode::DEADLINE_EXCEEDED,
                           "no ViewUpdate came within " + std::to_string(limit_ms) +
                               " ms of the stream's start (--first-view-timeout-ms)");
    // As for the node's other errors on a stream: the status goes out in a last frame, and a
    // client that closes its side then gets the status itself; one that does not is cancelled.
    // The frame's write is bounded as every frame's is: a client that sends nothing and gives
    // the stream no flow-control window would block it, and hold this thread, for as long as
    // it stays connected.
    l.unlock();
    const int stall_ms = opt_.write_stall_timeout_ms;
    BoundedWriter writer(ctx, stream, stall_ms,
                         status->error_message() + "; the frame saying so could not be sent for " +
                             std::to_string(stall_ms) +
                             " ms: the client reads nothing (--write-stall-timeout-ms)");
    writer.Write(ErrorFrame(0, *status));
    l.lock();
    if (!cv.wait_for(l, std::chrono::seconds(2), [&] { return done; })) ctx->TryCancel();
    if (writer.Stalled()) {
      std::fprintf(stderr,
                   "gvx-render: an Interact stream sent no ViewUpdate in %d ms, and its last "
                   "frame could not be sent for %d ms (its client reads nothing); stream ended "
                   "(--write-stall-timeout-ms)\n",
                   limit_ms, stall_ms);
      std::fflush(stderr);
      *status = writer.StallStatus();  // what the client got with the cancel
    } else if (opt_.log_requests) {
      std::fprintf(stderr, "gvx-render: an Interact stream sent no ViewUpdate in %d ms; ended\n",
                   limit_ms);
    }
  }
  l.unlock();
  reader.join();
  return status->ok() && got;
}

void RenderService::LogRefusedStream() {
  std::lock_guard<std::mutex> l(log_mu_);
  const uint64_t refused = refused_log_.Count();
  if (refused == 0) return;
  std::fprintf(stderr,
               "gvx-render: %llu Interact stream(s) refused: %u running, the maximum "
               "(2 x --max-sessions)\n",
               (unsigned long long)refused, MaxStreams());
  std::fflush(stderr);
}

grpc::Status RenderService::Interact(grpc::ServerContext* ctx,
                                     grpc::ServerReaderWriter<pb::Frame, pb::ViewUpdate>* stream) {
  grpc::Status a = CheckAuth(ctx);
  if (!a.ok()) return a;
  // Each running handler holds a server thread: refused at once beyond MaxStreams(), as the
  // brick store's AdmitStream refuses streams, so that the other calls keep theirs.
  if (streams_.fetch_add(1) >= MaxStreams()) {
    streams_.fetch_sub(1);
    LogRefusedStream();
    return grpc::Status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                        "the node runs its maximum of " + std::to_string(MaxStreams()) +
                            " Interact streams (2 x --max-sessions); end another stream first");
  }
  CountGuard guard{&streams_};
  pb::ViewUpdate first;
  grpc::Status first_st;
  if (!ReadFirstView(ctx, stream, &first, &first_st)) return first_st;
  if (first.session_id().empty())
    return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT,
                        "the first ViewUpdate of a stream must carry session_id");
  std::shared_ptr<Session> s = FindSession(first.session_id());
  if (!s || s->oneshot) return grpc::Status(grpc::StatusCode::NOT_FOUND, "unknown session");
  bool expected = false;
  if (!s->streaming.compare_exchange_strong(expected, true))
    return grpc::Status(grpc::StatusCode::FAILED_PRECONDITION,
                        "the session already has an Interact stream");
  {
    std::lock_guard<std::mutex> l(s->out_mu);
    s->has_error = false;
    s->out.clear();
  }
  s->reader_done = false;
  grpc::Status st = ApplyUpdate(s.get(), first);
  if (!st.ok()) {
    s->streaming = false;
    return st;
  }
  std::thread reader([&] {
    pb::ViewUpdate u;
    while (stream->Read(&u)) {
      if (!u.session_id().empty() && u.session_id() != s->id) {
        s->Fail(grpc::Status(grpc::StatusCode::INVALID_ARGUMENT,
                             "a stream drives one session; session_id changed"));
        break;
      }
      grpc::Status e = ApplyUpdate(s.get(), u);
      if (!e.ok()) {
        s->Fail(e);
        break;
      }
    }
    s->reader_done = true;
    s->Wake();
  });
  grpc::Status result = grpc::Status::OK;
  bool client_gone = false;
  BoundedWriter writer(ctx, stream, opt_.write_stall_timeout_ms,
                       FrameStallWhy(opt_.write_stall_timeout_ms));
  for (;;) {
    OutFrame f;
    {
      std::unique_lock<std::mutex> l(s->out_mu);
      s->out_cv.wait_for(l, std::chrono::milliseconds(100), [&] {
        return !s->out.empty() || s->has_error || s->closed.load() ||
               (s->reader_done.load() && s->work_done);
      });
      if (ctx->IsCancelled()) {
        client_gone = true;
        break;
      }
      if (s->has_error) {
        result = s->error;
        break;
      }
      if (s->out.empty()) {
        if (s->closed) {
          result = grpc::Status(grpc::StatusCode::CANCELLED, "session closed");
          break;
        }
        if (s->reader_done && s->work_done) break;
        continue;
      }
      f = std::move(s->out.front());
      s->out.pop_front();
    }
    pb::Frame frame;
    grpc::Status e = BuildFrame(f, ++s->frames_sent, pb::PIXEL_FORMAT_RGBA8, nullptr, &frame);
    if (!e.ok()) {
      result = e;
      break;
    }
    if (!writer.Write(frame)) {
      client_gone = true;
      break;
    }
  }
  if (!result.ok() && !client_gone && !s->reader_done) {
    // The node's own error (the volume replaced, a failed render) while the client may still
    // be sending: its reader is blocked in Read, which only a cancel ends, and a cancelled
    // call reaches the client as CANCELLED. So the status goes out first in a last frame, and
    // a client that then closes its side (gvx_client does) gets the status itself.
    writer.Write(ErrorFrame(++s->frames_sent, result));
    for (int i = 0; i < 40 && !s->reader_done; ++i)
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  if (!s->reader_done) ctx->TryCancel();
  reader.join();
  s->streaming = false;
  {
    std::lock_guard<std::mutex> l(mu_);
    s->last_active = Clock::now();
  }
  if (writer.Stalled()) {
    // The client is there but reads nothing: as for one that went away, its session goes.
    std::fprintf(stderr,
                 "gvx-render: an Interact stream's frame could not be sent for %d ms (its client "
                 "reads no frames); stream ended (--write-stall-timeout-ms)\n",
                 opt_.write_stall_timeout_ms);
    std::fflush(stderr);
    FreeSession(s->id, "frame write stalled");
    return writer.StallStatus();  // what the client got with the cancel
  } else if (client_gone || ctx->IsCancelled()) {
    FreeSession(s->id, "client gone");
  }
  return result;
}

grpc::Status RenderService::CloseSession(grpc::ServerContext* ctx,
                                         const pb::CloseSessionRequest* req,
                                         pb::CloseSessionResponse*) {
  grpc::Status a = CheckAuth(ctx);
  if (!a.ok()) return a;
  FreeSession(req->session_id(), "CloseSession");
  return grpc::Status::OK;
}

grpc::Status RenderService::RenderImage(grpc::ServerContext* ctx, const pb::RenderImageRequest* req,
                                        pb::RenderImageResponse* resp) {
  grpc::Status a = CheckAuth(ctx);
  if (!a.ok()) return a;
  if (req->encoding() == pb::IMAGE_ENCODING_JPEG)
    return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, "RenderImage is lossless: PNG or RAW");
  if (!pb::ImageEncoding_IsValid(req->encoding()) || !pb::PixelFormat_IsValid(req->pixel_format()))
    return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, "unknown encoding or pixel format");
  const pb::PixelFormat pf = req->pixel_format();
  const bool want_value = IsValueFormat(pf);
  const pb::RenderMode mode = req->view().mode();
  if (want_value && mode != pb::RENDER_MODE_MIP && mode != pb::RENDER_MODE_MINIP &&
      mode != pb::RENDER_MODE_SLICE)
    return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT,
                        "GRAY16 and GRAY_FLOAT32 are the values of MIP, MINIP and SLICE views "
                        "(DVR and ISO have colours only)");
  const bool is_float = pf == pb::PIXEL_FORMAT_GRAY_FLOAT32 || pf == pb::PIXEL_FORMAT_RGBA_FLOAT32;
  pb::ImageEncoding enc = req->encoding();
  if (enc == pb::IMAGE_ENCODING_UNSPECIFIED)
    enc = is_float ? pb::IMAGE_ENCODING_RAW : pb::IMAGE_ENCODING_PNG;
  if (enc == pb::IMAGE_ENCODING_PNG && is_float)
    return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT,
                        "RGBA_FLOAT32 and GRAY_FLOAT32 need RAW encoding (PNG holds no floats)");
  std::shared_ptr<Session> s;
  grpc::Status st = NewSession(ctx, req->volume_id(), true, &s);
  if (!st.ok()) return st;
  pb::ViewUpdate view = req->view();
  view.set_encoding(enc);
  st = ApplyUpdate(s.get(), view, want_value);
  if (!st.ok()) {
    FreeSession(s->id, "bad view");
    return st;
  }
  auto deadline = std::chrono::system_clock::now() + std::chrono::seconds(300);
  if (req->timeout_ms()) deadline = std::min(deadline, std::chrono::system_clock::now() +
                                                           std::chrono::milliseconds(req->timeout_ms()));
  deadline = std::min(deadline, ctx->deadline());
  OutFrame best;
  bool have = false, converged = false;
  {
    std::unique_lock<std::mutex> l(s->out_mu);
    for (;;) {
      while (!s->out.empty()) {
        best = std::move(s->out.front());
        s->out.pop_front();
        have = true;
        converged = best.converged;
      }
      if (converged || s->has_error || ctx->IsCancelled() ||
          std::chrono::system_clock::now() >= deadline)
        break;
      s->out_cv.wait_for(l, std::chrono::milliseconds(50));
    }
    if (s->has_error) st = s->error;
  }
  FreeSession(s->id, "RenderImage done");
  // gRPC sends the answer after this returns; AnswerSendBound (Interceptors()) bounds that send.
  if (!st.ok()) return st;
  if (ctx->IsCancelled()) return grpc::Status(grpc::StatusCode::CANCELLED, "cancelled");
  if (!converged && (!req->timeout_ms() || !have))
    return grpc::Status(grpc::StatusCode::DEADLINE_EXCEEDED, "refinement did not finish in time");
  for (const std::string& n : s->vol->src->info().notes) resp->add_notes(n);
  return BuildFrame(best, 1, pf, &s->vol->src->info(), resp->mutable_frame());
}

void RenderService::ExpireIdle() {
  // Sessions of a replaced volume have ended (their streams got FAILED_PRECONDITION): freed at
  // once, so the old store's cache goes with them.
  std::vector<std::pair<std::string, const char*>> ids;
  {
    std::lock_guard<std::mutex> l(mu_);
    const auto limit = Clock::now() - std::chrono::seconds(opt_.session_idle_s);
    for (auto& kv : sessions_) {
      const Session& s = *kv.second;
      if (s.oneshot || s.streaming) continue;
      if (s.vol->replaced) ids.emplace_back(kv.first, "volume replaced");
      else if (s.last_active < limit) ids.emplace_back(kv.first, "idle");
    }
  }
  for (auto& id : ids) FreeSession(id.first, id.second);
  // Volumes without sessions keep their cache for the next one, until a slot is needed or
  // they have been unused for session_idle_s. A replaced one that a fetch found (so still in
  // volumes_, unlike one found by an open) is of no use to anyone: retired now.
  std::vector<std::pair<std::shared_ptr<VolumeRt>, const char*>> freed;
  {
    std::lock_guard<std::mutex> l(vol_mu_);
    const auto limit = Clock::now() - std::chrono::seconds(opt_.session_idle_s);
    for (auto it = volumes_.begin(); it != volumes_.end();) {
      auto next = std::next(it);
      if (it->second->replaced)
        freed.emplace_back(UnloadLocked(it), "replaced on the brick store");
      else if (it->second->users == 0 && it->second->last_used < limit)
        freed.emplace_back(UnloadLocked(it), "idle");
      it = next;
    }
  }
  for (auto& f : freed) FreeVolume(std::move(f.first), f.second);
}

}  // namespace gvx
