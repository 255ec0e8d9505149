// BrickStoreService: the gvx.brickstore.v1.BrickStore gRPC service over a VolumeCatalog.
// FetchBricks checks the whole request first (auth, id, that the store under the id is the one
// whose header CRC the client expects, key count, every key in range), then reads bricks on a
// shared TaskPool a bounded window ahead of the stream and writes them in the order asked, as
// stored (compressed bytes pass through; StoreReader::ReadStored verifies each CRC). Concurrent
// streams (FetchBricks and GetBrickIndex together) are capped; beyond the cap a call gets
// RESOURCE_EXHAUSTED at once instead of queueing, so streams whose clients do not read can hold
// at most max_streams of the server's threads, and each stream write is bounded in time
// (write_stall_timeout_ms, BoundedWriter), so that such a client gives its slot back: unary
// answers are bounded the same way by the interceptor the server installs (Interceptors()).
//
// Thread-safety: gRPC calls the handlers from many threads; the service's own state is the
// catalog (thread-safe), the pool (thread-safe) and atomic counters. Logs carry volume ids,
// counts and durations only: never tokens, metadata or voxel data.
#pragma once

#include <atomic>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "brickstore/server/task_pool.h"
#include "brickstore/server/volume_catalog.h"
#include "brickstore/server/write_stall.h"
#include "gvx/brickstore/v1/brickstore.grpc.pb.h"

namespace gvx {

// The "modality" string of a store's metadata JSON ("CT", "MR", ...), or "" when it has none
// (or the JSON is not an object, or the string is longer than kMaxModalityBytes): the
// VolumeSummary's modality.
constexpr size_t kMaxModalityBytes = 64;
std::string MetadataModality(const std::string& metadata_json);

// The server's receive limit. Requests are small; the largest is a FetchBricksRequest, whose
// keys take at most kMaxKeyWireBytes each on the wire (the field's tag and length byte, then
// four uint32 fields of a tag byte and a varint of up to 5 bytes), plus the volume id (up to
// 131 bytes with its tag and length), the variant and expect_header_crc32c (6 bytes each at
// most): the 256 bytes of room below.
constexpr int kMaxRequestBytes = 4 << 20;
constexpr uint32_t kMaxKeyWireBytes = 2 + 4 * (1 + 5);
// The most --max-keys may be, so that a request at the limit, in its largest encoding, is
// received (3.25 MiB of keys) rather than refused by gRPC as too large.
constexpr uint32_t kMaxKeysCap = 1u << 17;
static_assert(uint64_t(kMaxKeysCap) * kMaxKeyWireBytes + 256 <= uint64_t(kMaxRequestBytes),
              "a FetchBricksRequest of kMaxKeysCap keys must fit the receive limit");

struct BrickStoreLimits {
  uint32_t max_keys = 4096;          // keys per FetchBricks request, at most kMaxKeysCap
  uint32_t max_streams = 16;         // concurrent FetchBricks + GetBrickIndex streams
  uint32_t read_window = 32;         // bricks read ahead of the stream, per stream
  // Stored bytes read ahead of the stream, per stream (--read-ahead-mb): a brick is read only
  // while those in the window and it stay within this, and always when the window is empty.
  // 32 bricks of 288^3 float32 would be 3 GB per stream otherwise.
  uint64_t read_ahead_bytes = 128ull << 20;
  size_t max_inline_index_bytes = 16u << 20;  // GetVolume inlines smaller indices
  size_t index_chunk_bytes = 1u << 20;        // GetBrickIndex chunk size
  size_t max_message_bytes = 64u << 20;       // the send limit (--max-message-mb)
  // A stream write (GetBrickIndex, FetchBricks) still blocked this long after it began (the
  // client reads nothing and the stream's flow-control window is full), or a unary answer not
  // sent this long after its handler returned, ends the call with DEADLINE_EXCEEDED
  // (--write-stall-timeout-ms): otherwise the call would hold its server thread (and a stream
  // its max_streams slot) for as long as the client stays connected, answering pings.
  int write_stall_timeout_ms = 30000;
};

class BrickStoreService final : public gvx::brickstore::v1::BrickStore::Service {
 public:
  // `token` empty: no token needed. require_client_cert: every call's peer must have presented
  // a verified client certificate (mutual TLS). `pool` does the reads; both must outlive the
  // service.
  BrickStoreService(VolumeCatalog* catalog, TaskPool* pool, BrickStoreLimits limits,
                    std::string token, bool log_requests, bool require_client_cert = false);

  grpc::Status ListVolumes(grpc::ServerContext* ctx,
                           const gvx::brickstore::v1::ListVolumesRequest* req,
                           gvx::brickstore::v1::ListVolumesResponse* resp) override;
  grpc::Status GetVolume(grpc::ServerContext* ctx, const gvx::brickstore::v1::GetVolumeRequest* req,
                         gvx::brickstore::v1::Volume* resp) override;
  grpc::Status GetBrickIndex(
      grpc::ServerContext* ctx, const gvx::brickstore::v1::GetBrickIndexRequest* req,
      grpc::ServerWriter<gvx::brickstore::v1::BrickIndexChunk>* writer) override;
  grpc::Status FetchBricks(grpc::ServerContext* ctx,
                           const gvx::brickstore::v1::FetchBricksRequest* req,
                           grpc::ServerWriter<gvx::brickstore::v1::BrickPayload>* writer) override;

  // The interceptors the server must install (ServerBuilder::experimental()
  // .SetInterceptorCreators): the bound on every unary call's answer (ListVolumes, GetVolume,
  // the health service's Check), which gRPC sends after the handler has returned.
  std::vector<std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface>>
  Interceptors() const;

 private:
  grpc::Status CheckAuth(grpc::ServerContext* ctx) const;
  // Takes one of the max_streams stream slots (OK), or RESOURCE_EXHAUSTED when all are taken.
  // After OK the caller must give the slot back (a CounterGuard on active_streams_).
  grpc::Status AdmitStream();
  // Resolves an id: INVALID_ARGUMENT for a malformed id, NOT_FOUND for an unknown one.
  grpc::Status Resolve(const std::string& id, std::shared_ptr<const StoreReader>* out);
  // The stream `method`'s BoundedWriter status message, and its log line once it stalled.
  std::string StallWhy(const char* method) const;
  void LogStall(const char* method) const;

  VolumeCatalog* catalog_;
  TaskPool* pool_;
  BrickStoreLimits limits_;
  std::string token_;
  bool log_requests_;
  bool require_client_cert_;
  std::atomic<uint32_t> active_streams_{0};
};

}  // namespace gvx
