// RemoteBrickSource: a gvx::BrickSource backed by a gvx-brickstore over gRPC. Open() reads the
// volume's geometry and whole brick index once, every variant's (GetVolume, or GetBrickIndex
// when the index is not inlined, both with all_variants) and checks it (pyramid, counts, index
// CRC-32C); a server that predates variants answers with the mean's alone, and the source then
// has one variant. Open's calls are made for an incoming call (an OpenSession or RenderImage)
// and carry its deadline and cancellation: a client that gives up frees the server thread its
// call holds, however long the brick store takes. Fetch() sends one FetchBricks per variant
// among the keys (one per call, as the renderer asks for one variant at a time), in requests of
// at most the store's --max-keys (Volume.max_keys, read at Open and again when a request is
// refused with INVALID_ARGUMENT: the store may have restarted with a lower limit), and decodes
// the payloads (constant fill, CRC-32C check, lz4/zstd).
//
// BrickStoreConnection holds the channel shared by every volume of a render node and the
// connection state: a call that fails because the store cannot be used (UNAVAILABLE,
// DEADLINE_EXCEEDED, UNAUTHENTICATED, PERMISSION_DENIED, CANCELLED, UNKNOWN) marks the store
// disconnected, and further calls are refused without touching the network until an
// exponential backoff (100 ms doubling to 5 s) has passed; the first call that the store answers
// marks it connected again. Probe() is that first call when nothing else is asking. A busy
// store (RESOURCE_EXHAUSTED: its --max-streams streams are running) answered: it stays
// connected, the call is simply made again later, and the log says so at most every 10 s.
//
// Thread-safety: BrickStoreConnection is thread-safe. A RemoteBrickSource's info()/pyramid()/
// entry() are immutable after Open(); Fetch() may run on a background thread (one at a time
// per source is the intended use, concurrent calls are safe); CancelFetches() may be called from
// any thread.
//
// A store replaced under the same id (re-processed and written again): every fetch carries the
// header CRC of the store Open read, and the brick store refuses it with FAILED_PRECONDITION
// once another store is there, so bricks of two stores are never mixed; replaced() then says so.
#pragma once

#include <grpcpp/grpcpp.h>

#include <atomic>
#include <chrono>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "gvx/brickstore/v1/brickstore.grpc.pb.h"
#include "server/core/brick_source.h"
#include "server/service/log_throttle.h"

namespace gvx {

class BrickStoreConnection {
 public:
  using Clock = std::chrono::steady_clock;
  BrickStoreConnection(const std::string& target, std::shared_ptr<grpc::ChannelCredentials> creds,
                       std::string token);

  brickstore::v1::BrickStore::Stub* stub() { return stub_.get(); }
  // Adds the bearer token (if any) and a deadline.
  void Prepare(grpc::ClientContext* ctx, std::chrono::milliseconds deadline) const;
  // A context for a call made on behalf of the incoming call `caller` (null: none): Prepare's,
  // with the caller's deadline when that is sooner, and cancelled when the caller is (gRPC's
  // propagation from a server call).
  std::unique_ptr<grpc::ClientContext> PrepareFor(const grpc::ServerContextBase* caller,
                                                  std::chrono::milliseconds deadline) const;
  bool connected() const { return connected_.load(); }
  // False while the backoff after a failure has not yet passed: do not call now.
  bool MayTry();
  // Records the outcome of a call. Only failures that make the store unusable count as
  // "disconnected" (not RESOURCE_EXHAUSTED, nor the request's own errors).
  void Report(const grpc::Status& s);
  // Report for a call made with PrepareFor(caller, ...): a call that ended because its caller
  // gave up (cancelled, or out of its own deadline) says nothing about the store, and is not
  // recorded.
  void ReportFor(const grpc::ServerContextBase* caller, const grpc::ClientContext& ctx,
                 const grpc::Status& s);
  // A cheap ListVolumes when disconnected and the backoff allows; returns connected().
  bool Probe();

 private:
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<brickstore::v1::BrickStore::Stub> stub_;
  std::string token_;
  std::atomic<bool> connected_{false};
  std::mutex mu_;
  bool ever_reported_ = false;
  Clock::time_point next_try_{};
  std::chrono::milliseconds backoff_{100};
  LogThrottle busy_log_{std::chrono::seconds(10)};  // RESOURCE_EXHAUSTED answers
};

class RemoteBrickSource : public BrickSource {
 public:
  // Reads the volume's description for the incoming call `caller` (null: none), within its
  // deadline (and at most 30 s for GetVolume, 60 s for GetBrickIndex). On failure `*grpc_code`
  // is the status code of the call (or INTERNAL for a malformed answer) and the Status says why
  // (no patient data). The geometry is checked before the index is read, and a GetBrickIndex
  // stream longer than the index it gives is cancelled at the chunk that passes it (INTERNAL),
  // so at most the index and one message are held. An index larger than `max_index_bytes`
  // (the size follows from the geometry: 32 bytes a brick of each variant) is refused before
  // any of it is asked for or allocated: *index_too_large is then true (false otherwise),
  // *grpc_code INTERNAL, and the Status gives the sizes. The index is received into the
  // source's entries as it comes, so it is held once (and one message of it) while it is read,
  // and once after Open; an Open that fails frees it and sets nothing in *out.
  static Status Open(BrickStoreConnection* conn, const std::string& volume_id,
                     const grpc::ServerContextBase* caller, uint64_t max_index_bytes,
                     std::unique_ptr<RemoteBrickSource>* out, grpc::StatusCode* grpc_code,
                     bool* index_too_large);

  const VolumeInfo& info() const override { return info_; }
  const PyramidGeometry& pyramid() const override { return pyr_; }
  const BrickEntry& entry(uint64_t index) const override { return entries_[index]; }
  Status Fetch(const std::vector<BrickKey>& keys, uint8_t* out, std::vector<bool>* ok) override;

  // The store's header CRC-32C at Open (brickstore.proto, Volume.header_crc32c; 0 from brick
  // stores that predate it). Every fetch asks for exactly this store.
  uint32_t header_crc32c() const { return header_crc_; }
  // True once the brick store answered a fetch with FAILED_PRECONDITION: another store is now
  // under this id, and this source's index no longer describes it (its fetches then fail).
  bool replaced() const { return replaced_.load(); }
  // True once the brick store answered a fetch with NOT_FOUND: no store is under this id now.
  bool removed() const { return removed_.load(); }
  // The header CRC-32C of the store under `volume_id` now (GetVolume without the index, 2 s
  // deadline, or the sooner deadline of the incoming call `caller`); the status code of the
  // call in *grpc_code.
  static Status CurrentHeaderCrc(BrickStoreConnection* conn, const std::string& volume_id,
                                 const grpc::ServerContextBase* caller, uint32_t* crc,
                                 grpc::StatusCode* grpc_code);

  const std::string& volume_id() const { return id_; }
  const brickstore::v1::VolumeSummary& summary() const { return summary_; }
  // Payload bytes received so far (as stored, i.e. compressed).
  uint64_t bytes_fetched() const { return bytes_.load(); }
  bool connected() const { return conn_->connected(); }
  // Cancels the FetchBricks calls in flight (TryCancel) and makes later fetches fail at once:
  // for a volume being freed, whose fetch thread must not wait out a stalled store's 10 s. A
  // call it cancelled is not reported to the connection (the store did nothing wrong).
  void CancelFetches();

 private:
  BrickStoreConnection* conn_ = nullptr;
  std::string id_;
  VolumeInfo info_;
  PyramidGeometry pyr_;
  std::vector<BrickEntry> entries_;
  brickstore::v1::VolumeSummary summary_;
  std::atomic<uint64_t> bytes_{0};
  std::atomic<uint32_t> max_keys_{4096};  // keys per FetchBricks request (the server's --max-keys)
  std::mutex limit_mu_;                    // next_limit_read_, refused_log_
  std::chrono::steady_clock::time_point next_limit_read_{};  // MaxKeysWentDown's next read
  LogThrottle refused_log_{std::chrono::seconds(10)};  // refusals that were not the limit
  uint32_t header_crc_ = 0;
  std::atomic<bool> replaced_{false}, removed_{false};
  std::mutex calls_mu_;                      // calls_, cancelled_
  std::vector<grpc::ClientContext*> calls_;  // the FetchBricks calls in flight
  bool cancelled_ = false;                   // CancelFetches was called
  // One FetchBricks for the keys keys[pick[i]], all of variant `v`; fills out / ok at pick[i];
  // the call's status code in *code (CANCELLED when CancelFetches stopped it).
  Status FetchVariant(BrickVariant v, const std::vector<BrickKey>& keys,
                      const std::vector<size_t>& pick, uint8_t* out, std::vector<bool>* ok,
                      size_t* arrived, grpc::StatusCode* code);
  // After a FetchBricks of `sent` keys was refused with INVALID_ARGUMENT (`refusal`): reads the
  // store's --max-keys again (GetVolume without the index) into max_keys_. True when it is now
  // below `sent` (one log line), so the keys go again in smaller requests; false when the
  // request was refused for something else (logged at most every 10 s), the store did not
  // answer, or it was read less than a second ago, so that a refusal that persists is not
  // asked about again and again.
  bool MaxKeysWentDown(size_t sent, const Status& refusal);
};

}  // namespace gvx
