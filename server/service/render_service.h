// RenderService: gvx.render.v1.Render on top of the render core. One gvx::Renderer per loaded
// volume, shared by every session on that volume (so they share its brick cache); at most
// max_volumes are loaded, each with cache_gb / max_volumes of the node's budget; a volume
// without sessions stays loaded (warm) until its slot is needed or it has been unused for
// session_idle_s. Each volume's Renderer is driven by that
// volume's render thread; a fetch thread per volume runs the FetchBricks calls in the
// background, one batch (one frame's miss list) at a time, and hands the decoded bricks back
// to the render thread, which delivers them before its next frame. Rendering never waits on
// the network.
//
// Per session (see docs/protocol.md, "Render service behaviour"):
//   idle --ViewUpdate--> moving (JPEG; half resolution on the CPU device)
//        --no update for settle_ms--> refining (full size, JPEG while misses remain)
//        --a full-size frame with no misses--> converged PNG frame --> idle
// A reader thread per Interact stream keeps only the newest ViewUpdate (latest wins); the
// stream's handler thread encodes and writes frames (the newest unsent frame replaces an older
// unsent one that is not converged; at most 3 wait, the oldest dropped beyond that).
//
// Server threads. Every running Interact handler holds one of gRPC's synchronous server
// threads, so at most MaxStreams() = 2 x max_sessions run at once (more are refused with
// RESOURCE_EXHAUSTED), and one that names no session within first_view_timeout_ms is ended:
// idle streams cannot take the threads that the other calls need (gvx_render_main.cc sizes the
// thread quota as 3 x max_sessions + 32: the streams, the RenderImage calls, and room for the
// short calls and health checks). A stream whose client stops reading is ended once one frame's
// Write has been blocked for write_stall_timeout_ms (flow control holds it back), so that such
// a client cannot hold a thread and a session for ever either (the last frame that tells a
// stream its first ViewUpdate did not come is bounded the same way); and a unary call
// (RenderImage, OpenSession, ...) whose answer has not gone out write_stall_timeout_ms after the
// handler returned is cancelled (see Interceptors()), freeing its thread. The brick store calls
// that open a volume carry the deadline and cancellation of the call that opens it, so opens that
// wait on a stalled brick store hold their threads no longer than their clients wait.
//
// Thread-safety: the gRPC methods may be called from any number of threads. Lock order:
// RenderService::mu_ -> a volume's mu -> a session's out_mu; RenderService::vol_mu_ -> a
// volume's mu (vol_mu_ and mu_ are never held together).
#pragma once

#include <grpcpp/grpcpp.h>
#include <grpcpp/support/server_interceptor.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "gvx/render/v1/render.grpc.pb.h"
#include "server/core/renderer.h"
#include "server/service/log_throttle.h"
#include "server/service/remote_brick_source.h"
#include "server/service/view_convert.h"

namespace gvx {

struct RenderNodeOptions {
  RendererOptions renderer;      // device; its cache_gb is set to cache_gb / max_volumes
  double cache_gb = 4.0;         // the node's brick cache budget, over all volumes
  uint32_t max_volumes = 4;      // volumes loaded at once; each gets cache_gb / max_volumes
  // Decoded bricks kept in host memory over all volumes (HostBrickCache between the renderer and
  // the brick store; each volume gets host_cache_gb / max_volumes); 0: none.
  double host_cache_gb = 2.0;
  // The largest brick index (MiB, every variant's) of a volume the node opens: it is held once
  // (received in place) from its open for as long as the volume is loaded, at most max_volumes
  // at once and one more for each open in progress. Its size follows from the volume's
  // geometry, checked before any of it is read; a larger one's open is RESOURCE_EXHAUSTED.
  // 4096 MiB holds the index of about 10,000^3 voxels in bricks of 32 with max/min pyramids
  // (docs/protocol.md, "Limits").
  uint64_t max_index_mb = 4096;
  uint32_t max_sessions = 16;    // sessions (and running RenderImage calls) per node
  ViewLimits limits;
  std::string token;             // bearer token clients must send ("" = none)
  bool require_client_cert = false;  // mutual TLS: calls need a verified client certificate
  int settle_ms = 120;           // no update for this long: the view is still, refine
  int session_idle_s = 600;      // sessions without a stream expire after this long
  // An Interact stream whose first ViewUpdate has not come this long after it opened is ended
  // (DEADLINE_EXCEEDED): until then it holds a server thread and names no session.
  int first_view_timeout_ms = 10000;
  // A frame's Write on an Interact stream still blocked this long after it began (the client
  // reads no frames and the stream's flow-control window is full) ends the stream with
  // DEADLINE_EXCEEDED and frees its session: otherwise the stream would hold its server thread
  // and its session slot for as long as the client stays connected. Likewise a RenderImage
  // answer not sent this long after the handler returned (gRPC sends it afterwards, on the
  // call's server thread): the call is cancelled with DEADLINE_EXCEEDED.
  int write_stall_timeout_ms = 30000;
  bool log_requests = false;
};

struct VolumeRt;
struct Session;
struct PendingOpen;

class RenderService final : public render::v1::Render::Service {
 public:
  RenderService(BrickStoreConnection* conn, RenderNodeOptions opt);
  ~RenderService() override;

  grpc::Status ListVolumes(grpc::ServerContext* ctx, const brickstore::v1::ListVolumesRequest* req,
                           brickstore::v1::ListVolumesResponse* resp) override;
  grpc::Status OpenSession(grpc::ServerContext* ctx, const render::v1::OpenSessionRequest* req,
                           render::v1::OpenSessionResponse* resp) override;
  grpc::Status Interact(grpc::ServerContext* ctx,
                        grpc::ServerReaderWriter<render::v1::Frame, render::v1::ViewUpdate>* stream)
      override;
  grpc::Status CloseSession(grpc::ServerContext* ctx, const render::v1::CloseSessionRequest* req,
                            render::v1::CloseSessionResponse* resp) override;
  grpc::Status RenderImage(grpc::ServerContext* ctx, const render::v1::RenderImageRequest* req,
                           render::v1::RenderImageResponse* resp) override;

  // Interact streams that may run at once: one per session, and as many again that have not yet
  // named theirs (a session's new stream while its old one ends, clients still connecting).
  uint32_t MaxStreams() const { return 2 * opt_.max_sessions; }
  // The interceptors the server must install (ServerBuilder::experimental()
  // .SetInterceptorCreators), which see the sends gRPC makes after a handler has returned:
  // - the bound on every unary call's answer (RenderImage, OpenSession, ListVolumes,
  //   CloseSession, the health service's Check): once the handler has returned one, a send
  //   still blocked write_stall_timeout_ms later (the client gives it no flow-control window)
  //   cancels the call with DEADLINE_EXCEEDED, freeing its server thread;
  // - OpenSession's answer: a send that fails (the call ended at its deadline, on the client's
  //   cancel, or at that bound, before the answer went out) frees the session, whose id the
  //   client never got, instead of leaving it to hold a slot until session_idle_s.
  // They call into this service: it must outlive the server.
  std::vector<std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface>>
  Interceptors();
  // Frees sessions that have had no stream for session_idle_s. Called periodically by main.
  void ExpireIdle();
  // Stops every volume's threads (after the gRPC server has shut down).
  void Shutdown();

 private:
  grpc::Status CheckAuth(grpc::ServerContext* ctx) const;
  // The volume's runtime, loaded if needed (freeing an unused one when max_volumes are
  // loaded; RESOURCE_EXHAUSTED when every loaded volume has sessions), for the incoming call
  // `ctx`: its brick store calls carry that call's deadline and cancellation. One call at a
  // time loads an id; the others wait for it (within their own deadline) and share the volume
  // it loaded, or try in turn if it failed. Counts one user: the caller owes a ReleaseVolume.
  grpc::Status GetVolumeRt(const grpc::ServerContext* ctx, const std::string& id,
                           std::shared_ptr<VolumeRt>* out);
  // GetVolumeRt's load: reads the volume from the brick store, takes a slot (freeing the
  // volume without sessions unused the longest if need be) and starts its runtime.
  // REQUIRES: this call holds the id's entry in opening_.
  grpc::Status LoadVolume(const grpc::ServerContext* ctx, const std::string& id,
                          std::shared_ptr<VolumeRt>* out);
  // Waits until `open` is done, or the call is cancelled or out of time (that status).
  // REQUIRES: *l holds vol_mu_.
  grpc::Status WaitForOpenLocked(const grpc::ServerContext* ctx, const PendingOpen& open,
                                 std::unique_lock<std::mutex>* l);
  void ReleaseVolume(VolumeRt* v);
  // Takes a volume out of volumes_ (the next session on its id loads it again) for FreeVolume,
  // which the caller owes once it has released vol_mu_; until then the volume still counts
  // against max_volumes (unloading_), so the node stays within --cache-gb. REQUIRES: vol_mu_
  // held; the volume has no users, or its store was replaced on the brick store and
  // MarkReplacedLocked has ended its sessions.
  std::shared_ptr<VolumeRt> UnloadLocked(std::map<std::string, std::shared_ptr<VolumeRt>>::iterator it);
  // Stops a volume from UnloadLocked (its FetchBricks in flight cancelled, its threads joined)
  // and frees its renderer and host cache; sessions not yet freed keep the stopped runtime.
  // REQUIRES: vol_mu_ not held (the calls on other volumes must not wait for the stop).
  void FreeVolume(std::shared_ptr<VolumeRt> v, const char* why);
  grpc::Status NewSession(const grpc::ServerContext* ctx, const std::string& volume_id,
                          bool oneshot, std::shared_ptr<Session>* out);
  std::shared_ptr<Session> FindSession(const std::string& id);
  void FreeSession(const std::string& id, const char* why);
  // want_value: also the per-pixel value (RenderImage's GRAY16 / GRAY_FLOAT32).
  grpc::Status ApplyUpdate(Session* s, const render::v1::ViewUpdate& u, bool want_value = false);
  // The stream's first ViewUpdate into *first, waiting at most first_view_timeout_ms. False with
  // *status OK: the client closed its side first; false with an error: the stream is to end
  // with it (the client sent nothing in time).
  bool ReadFirstView(grpc::ServerContext* ctx,
                     grpc::ServerReaderWriter<render::v1::Frame, render::v1::ViewUpdate>* stream,
                     render::v1::ViewUpdate* first, grpc::Status* status);
  // One log line for a refused Interact stream, at most every 10 s (with the count since).
  void LogRefusedStream();

  BrickStoreConnection* conn_;
  RenderNodeOptions opt_;
  std::mutex mu_;  // sessions_
  std::map<std::string, std::shared_ptr<Session>> sessions_;
  // volumes_ and their users/last_used, unloading_, volumes_freed_, opening_; held while a
  // volume's renderer is created, never while one is stopped or read from the brick store.
  std::mutex vol_mu_;
  std::map<std::string, std::shared_ptr<VolumeRt>> volumes_;
  uint32_t unloading_ = 0;      // volumes out of volumes_ that FreeVolume has not yet freed
  uint64_t volumes_freed_ = 0;  // FreeVolume calls done (unload_cv_ is notified at each)
  std::condition_variable unload_cv_;
  std::map<std::string, std::shared_ptr<PendingOpen>> opening_;  // ids being loaded
  std::condition_variable open_cv_;  // notified when an open in opening_ is done
  std::atomic<uint32_t> streams_{0};  // running Interact handlers
  std::mutex log_mu_;                 // refused_log_
  LogThrottle refused_log_{std::chrono::seconds(10)};  // refused Interact streams
};

}  // namespace gvx
