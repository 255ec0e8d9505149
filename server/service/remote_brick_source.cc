// RemoteBrickSource and BrickStoreConnection implementation.
#include "server/service/remote_brick_source.h"

#include <algorithm>
#include <cstdio>
#include <cstring>
#include <new>

#include "brickstore/core/codec.h"
#include "brickstore/core/crc32c.h"
#include "brickstore/core/store_reader.h"
#include "brickstore/metadata/metadata_notes.h"
#include "brickstore/server/brickstore_service.h"

namespace gvx {
namespace pb = gvx::brickstore::v1;

namespace {
// Failures after which the brick store cannot be used for now: the connection is marked down
// and backs off. Not RESOURCE_EXHAUSTED: a busy store (its --max-streams running) answered,
// and the bricks are asked for again (the renderer retries failed bricks a few frames later).
bool IsTransportFailure(grpc::StatusCode c) {
  return c == grpc::StatusCode::UNAVAILABLE || c == grpc::StatusCode::DEADLINE_EXCEEDED ||
         c == grpc::StatusCode::UNAUTHENTICATED || c == grpc::StatusCode::PERMISSION_DENIED ||
         c == grpc::StatusCode::CANCELLED || c == grpc::StatusCode::UNKNOWN;
}

const char* CodeName(grpc::StatusCode c) {
  switch (c) {
    case grpc::StatusCode::OK: return "OK";
    case grpc::StatusCode::CANCELLED: return "CANCELLED";
    case grpc::StatusCode::UNKNOWN: return "UNKNOWN";
    case grpc::StatusCode::INVALID_ARGUMENT: return "INVALID_ARGUMENT";
    case grpc::StatusCode::DEADLINE_EXCEEDED: return "DEADLINE_EXCEEDED";
    case grpc::StatusCode::NOT_FOUND: return "NOT_FOUND";
    case grpc::StatusCode::ALREADY_EXISTS: return "ALREADY_EXISTS";
    case grpc::StatusCode::PERMISSION_DENIED: return "PERMISSION_DENIED";
    case grpc::StatusCode::UNAUTHENTICATED: return "UNAUTHENTICATED";
    case grpc::StatusCode::RESOURCE_EXHAUSTED: return "RESOURCE_EXHAUSTED";
    case grpc::StatusCode::FAILED_PRECONDITION: return "FAILED_PRECONDITION";
    case grpc::StatusCode::ABORTED: return "ABORTED";
    case grpc::StatusCode::OUT_OF_RANGE: return "OUT_OF_RANGE";
    case grpc::StatusCode::UNIMPLEMENTED: return "UNIMPLEMENTED";
    case grpc::StatusCode::INTERNAL: return "INTERNAL";
    case grpc::StatusCode::UNAVAILABLE: return "UNAVAILABLE";
    case grpc::StatusCode::DATA_LOSS: return "DATA_LOSS";
    default: return "status code out of range";
  }
}

// The keys a FetchBricks request may carry (the store's --max-keys; 4096 from a store that does
// not say).
uint32_t MaxKeysOf(const pb::Volume& v) { return v.max_keys() ? v.max_keys() : 4096; }

// The volume's description without its index (one GetVolume, at most 2 s, or the sooner
// deadline of the incoming call `caller`; null: none), reported to the connection.
grpc::Status VolumeWithoutIndex(BrickStoreConnection* conn, const std::string& volume_id,
                                const grpc::ServerContextBase* caller, pb::Volume* v) {
  std::unique_ptr<grpc::ClientContext> ctx =
      conn->PrepareFor(caller, std::chrono::milliseconds(2000));
  pb::GetVolumeRequest req;
  req.set_volume_id(volume_id);
  req.set_omit_index(true);
  grpc::Status s = conn->stub()->GetVolume(ctx.get(), req, v);
  conn->ReportFor(caller, *ctx, s);
  return s;
}
}  // namespace

BrickStoreConnection::BrickStoreConnection(const std::string& target,
                                           std::shared_ptr<grpc::ChannelCredentials> creds,
                                           std::string token)
    : token_(std::move(token)) {
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(256 << 20);
  // gRPC's own reconnect backoff defaults to 1 s .. 120 s; keep it close to ours so a brick
  // store that comes back is seen within a second or two.
  args.SetInt(GRPC_ARG_INITIAL_RECONNECT_BACKOFF_MS, 100);
  args.SetInt(GRPC_ARG_MIN_RECONNECT_BACKOFF_MS, 100);
  args.SetInt(GRPC_ARG_MAX_RECONNECT_BACKOFF_MS, 2000);
  channel_ = grpc::CreateCustomChannel(target, creds, args);
  stub_ = pb::BrickStore::NewStub(channel_);
}

void BrickStoreConnection::Prepare(grpc::ClientContext* ctx,
                                   std::chrono::milliseconds deadline) const {
  ctx->set_deadline(std::chrono::system_clock::now() + deadline);
  if (!token_.empty()) ctx->AddMetadata("authorization", "Bearer " + token_);
}

std::unique_ptr<grpc::ClientContext> BrickStoreConnection::PrepareFor(
    const grpc::ServerContextBase* caller, std::chrono::milliseconds deadline) const {
  if (!caller) {
    auto ctx = std::make_unique<grpc::ClientContext>();
    Prepare(ctx.get(), deadline);
    return ctx;
  }
  // Propagation links this call to the caller's: the caller's cancel cancels it, and gRPC uses
  // the sooner of the two deadlines. The context is given that sooner deadline too, so that
  // ReportFor can tell whose deadline ran out.
  std::unique_ptr<grpc::ClientContext> ctx = grpc::ClientContext::FromServerContext(*caller);
  Prepare(ctx.get(), deadline);
  ctx->set_deadline(std::min(ctx->deadline(), caller->deadline()));
  return ctx;
}

bool BrickStoreConnection::MayTry() {
  if (connected_.load()) return true;
  std::lock_guard<std::mutex> l(mu_);
  return Clock::now() >= next_try_;
}

void BrickStoreConnection::Report(const grpc::Status& s) {
  std::lock_guard<std::mutex> l(mu_);
  const bool failed = !s.ok() && IsTransportFailure(s.error_code());
  const bool was = connected_.load();
  if (s.error_code() == grpc::StatusCode::RESOURCE_EXHAUSTED) {
    // Busy, not gone: at most one line every 10 s, with the count of calls it refused.
    if (const uint64_t refused = busy_log_.Count())
      std::fprintf(stderr,
                   "gvx-render: brick store busy (RESOURCE_EXHAUSTED): %llu call(s) refused since "
                   "the last such line; asked again\n",
                   (unsigned long long)refused);
  }
  if (failed) {
    next_try_ = Clock::now() + backoff_;
    backoff_ = std::min(backoff_ * 2, std::chrono::milliseconds(5000));
    connected_ = false;
    if (was || !ever_reported_)
      std::fprintf(stderr, "gvx-render: brick store unreachable (%s); retrying with backoff\n",
                   CodeName(s.error_code()));
  } else {
    backoff_ = std::chrono::milliseconds(100);
    connected_ = true;
    if (!was) std::fprintf(stderr, "gvx-render: brick store connected\n");
  }
  ever_reported_ = true;
  std::fflush(stderr);
}

void BrickStoreConnection::ReportFor(const grpc::ServerContextBase* caller,
                                     const grpc::ClientContext& ctx, const grpc::Status& s) {
  if (caller) {
    const grpc::StatusCode c = s.error_code();
    const bool callers_deadline =
        c == grpc::StatusCode::DEADLINE_EXCEEDED && caller->deadline() <= ctx.deadline();
    const bool callers_cancel = c == grpc::StatusCode::CANCELLED &&
                                (caller->IsCancelled() ||
                                 std::chrono::system_clock::now() >= caller->deadline());
    if (callers_deadline || callers_cancel) return;
  }
  Report(s);
}

bool BrickStoreConnection::Probe() {
  if (connected_.load() || !MayTry()) return connected_.load();
  grpc::ClientContext ctx;
  Prepare(&ctx, std::chrono::milliseconds(1000));
  pb::ListVolumesResponse resp;
  Report(stub_->ListVolumes(&ctx, pb::ListVolumesRequest(), &resp));
  return connected_.load();
}

Status RemoteBrickSource::Open(BrickStoreConnection* conn, const std::string& volume_id,
                               const grpc::ServerContextBase* caller, uint64_t max_index_bytes,
                               std::unique_ptr<RemoteBrickSource>* out, grpc::StatusCode* code,
                               bool* index_too_large) {
  *code = grpc::StatusCode::INTERNAL;
  *index_too_large = false;
  pb::Volume v;
  {
    std::unique_ptr<grpc::ClientContext> ctx =
        conn->PrepareFor(caller, std::chrono::milliseconds(30000));
    pb::GetVolumeRequest req;
    req.set_volume_id(volume_id);
    req.set_all_variants(true);
    grpc::Status s = conn->stub()->GetVolume(ctx.get(), req, &v);
    conn->ReportFor(caller, *ctx, s);
    if (!s.ok()) {
      *code = s.error_code();
      return Status::Error("GetVolume: " + s.error_message());
    }
  }
  std::unique_ptr<RemoteBrickSource> r(new RemoteBrickSource());
  r->conn_ = conn;
  r->id_ = volume_id;
  VolumeInfo& info = r->info_;
  if (v.dtype() < 1 || v.dtype() > 4 || v.dims_size() != 3 || v.patient_matrix_size() != 16)
    return Status::Error("malformed Volume message");
  info.dtype = DType(v.dtype());
  for (int a = 0; a < 3; ++a) info.dims[a] = v.dims(a);
  for (int i = 0; i < 16; ++i) info.patient_matrix[i] = v.patient_matrix(i);
  info.value_min = v.value_min();
  info.value_max = v.value_max();
  info.has_window = v.window_width() > 0;
  info.window_center = v.window_center();
  info.window_width = v.window_width();
  info.rescale_slope = v.rescale_slope() != 0 ? v.rescale_slope() : 1.0;
  info.rescale_intercept = v.rescale_intercept();
  // As the store reader checks a store's header (a NaN or reversed value range draws a black
  // image without a word).
  if (const std::string p = ValueRangeProblem(v.value_min(), v.value_max(), v.window_center(),
                                              v.window_width(), v.rescale_slope(),
                                              v.rescale_intercept());
      !p.empty())
    return Status::Error("volume has a " + p);
  // The store reader's bounds, so that a brick store that is not GVX's cannot make this node
  // size its pool or its fetch buffers from an unbounded brick.
  if (!BrickGeometryInBounds(v.brick_size(), v.apron()))
    return Status::Error("volume has a brick size or apron outside what a store can hold");
  if (!ComputePyramid(info.dims, v.brick_size(), v.apron(), &r->pyr_))
    return Status::Error("degenerate volume geometry");
  // A server that predates variants sends neither the count nor all_variants: the mean only.
  const uint32_t variants = v.all_variants() ? std::max<uint32_t>(1, v.variants()) : 1;
  if (variants != kVariantsMeanOnly && variants != kVariantsWithExtremes)
    return Status::Error("volume has an invalid variant count");
  r->pyr_.variants = variants;
  const PyramidGeometry& p = r->pyr_;
  if (uint32_t(v.levels_size()) != p.num_levels || v.brick_count() != p.total_bricks)
    return Status::Error("volume levels do not match its dims and brick size");
  for (uint32_t l = 0; l < p.num_levels; ++l)
    if (v.levels(int(l)).first() != p.levels[l].first)
      return Status::Error("volume level offsets do not match its geometry");
  // The index's size follows from the geometry just checked: a GetBrickIndex stream that sends
  // more is refused at the chunk that passes it (and cancelled), so a brick store that is not
  // GVX's, or a proxy in between, cannot make this node hold more than that and one message.
  const uint64_t expected = p.entry_count() * sizeof(BrickEntry);
  // A volume that large may be real; whether this node holds its index is the node's choice
  // (--max-index-mb), made before a byte of it is asked for or allocated.
  if (expected > max_index_bytes) {
    *index_too_large = true;
    char mib[32];
    std::snprintf(mib, sizeof mib, "%.1f", double(expected) / double(1 << 20));
    return Status::Error("its brick index would take " + std::to_string(expected) + " bytes (" +
                         mib + " MiB: " + std::to_string(p.entry_count()) + " entries of " +
                         std::to_string(sizeof(BrickEntry)) + " bytes, for " +
                         std::to_string(info.dims[0]) + "x" + std::to_string(info.dims[1]) + "x" +
                         std::to_string(info.dims[2]) + " voxels in bricks of " +
                         std::to_string(p.brick_size) + ")");
  }
  // The index is received straight into the entries, allocated once at the size the geometry
  // gives (within max_index_bytes), so that the node holds it once, and one message of it, while
  // it comes (gathered in a string first, it was held twice). A limit set above what the machine
  // has fails this open, not the node. `r` is this call's alone until it is handed out at the
  // end, so an open that fails frees what it received and leaves nothing behind.
  try {
    r->entries_.resize(p.entry_count());
  } catch (const std::bad_alloc&) {
    return Status::Error("out of memory for its brick index of " + std::to_string(expected) +
                         " bytes (--max-index-mb is set above what this machine has)");
  }
  char* const index = reinterpret_cast<char*>(r->entries_.data());
  uint64_t received = 0;
  uint32_t crc = 0;
  // REQUIRES: received + bytes.size() <= expected.
  const auto take = [&](const std::string& bytes) {
    std::memcpy(index + received, bytes.data(), bytes.size());
    crc = Crc32c(bytes.data(), bytes.size(), crc);
    received += bytes.size();
  };
  if (v.index_inline()) {
    if (v.index_entries().size() != expected)
      return Status::Error("brick index has the wrong size");
    take(v.index_entries());
  } else {
    std::unique_ptr<grpc::ClientContext> ctx =
        conn->PrepareFor(caller, std::chrono::milliseconds(60000));
    pb::GetBrickIndexRequest req;
    req.set_volume_id(volume_id);
    req.set_all_variants(true);
    req.set_expect_header_crc32c(v.header_crc32c());  // the index of the store GetVolume saw
    auto reader = conn->stub()->GetBrickIndex(ctx.get(), req);
    pb::BrickIndexChunk chunk;
    std::string refused;
    while (reader->Read(&chunk)) {
      if (chunk.first() != received / sizeof(BrickEntry) || received % sizeof(BrickEntry) != 0) {
        refused = "brick index chunks out of order";
        break;
      }
      if (chunk.index_entries().size() > expected - received) {
        refused = "the brick store's GetBrickIndex stream sent more than the " +
                  std::to_string(expected) + " bytes of the volume's index (" +
                  std::to_string(p.entry_count()) + " entries of " +
                  std::to_string(sizeof(BrickEntry)) + " bytes): " +
                  std::to_string(received + chunk.index_entries().size()) +
                  " bytes received; stream cancelled";
        break;
      }
      take(chunk.index_entries());
    }
    if (!refused.empty()) {
      // Not reported to the connection: the store answered, and the CANCELLED of our own
      // cancel is no sign that it is down.
      ctx->TryCancel();
      reader->Finish();
      return Status::Error(refused);
    }
    grpc::Status s = reader->Finish();
    conn->ReportFor(caller, *ctx, s);
    if (!s.ok()) {
      *code = s.error_code();
      return Status::Error("GetBrickIndex: " + s.error_message());
    }
    if (received != expected) return Status::Error("brick index has the wrong size");
  }
  if (crc != v.index_crc32c()) return Status::Error("brick index fails its CRC-32C");
  if (v.decoded_brick_bytes() != r->brick_bytes())
    return Status::Error("decoded brick size does not match the geometry");
  // The CRC proves the index arrived as sent, not that a GVX brick store sent it: each entry is
  // held to what the store reader holds a store's to (EntryProblem): a constant entry's value
  // becomes every voxel of its brick through FillConstant, whose conversion of a NaN or of a
  // value outside an integer dtype is undefined behaviour, and the ranges and flags decide what
  // the renderer skips and refines.
  for (size_t i = 0; i < r->entries_.size(); ++i)
    if (const std::string p = EntryProblem(r->entries_[i], info.dtype); !p.empty())
      return Status::Error("brick index entry " + std::to_string(i) + " " + p);
  pb::VolumeSummary& sm = r->summary_;
  sm.set_volume_id(volume_id);
  for (int a = 0; a < 3; ++a) sm.add_dims(info.dims[a]);
  sm.set_dtype(v.dtype());
  sm.set_brick_size(v.brick_size());
  sm.set_num_levels(p.num_levels);
  sm.set_brick_count(v.brick_count());
  sm.set_variants(variants);
  sm.set_file_bytes(v.file_bytes());
  r->max_keys_.store(MaxKeysOf(v));
  r->header_crc_ = v.header_crc32c();
  sm.set_modality(MetadataModality(v.metadata_json()));
  info.modality = sm.modality();
  info.notes = MetadataNotes(v.metadata_json());
  *out = std::move(r);
  *code = grpc::StatusCode::OK;
  return Status::Ok();
}

Status RemoteBrickSource::CurrentHeaderCrc(BrickStoreConnection* conn, const std::string& volume_id,
                                           const grpc::ServerContextBase* caller, uint32_t* crc,
                                           grpc::StatusCode* code) {
  // Short: every open of a loaded volume waits on this call, and a stalled brick store must not
  // hold those up (nor outlast a RenderImage's deadline) when the cache could answer them.
  pb::Volume v;
  const grpc::Status s = VolumeWithoutIndex(conn, volume_id, caller, &v);
  *code = s.error_code();
  if (!s.ok()) return Status::Error("GetVolume: " + s.error_message());
  *crc = v.header_crc32c();
  return Status::Ok();
}

Status RemoteBrickSource::Fetch(const std::vector<BrickKey>& keys, uint8_t* out,
                                std::vector<bool>* ok) {
  ok->assign(keys.size(), false);
  if (keys.empty()) return Status::Ok();
  if (!conn_->MayTry()) return Status::Error("brick store unreachable (backing off)");
  // One request per variant (level 0 is the mean's in every variant); keys of a variant the
  // volume lacks never arrive.
  std::vector<size_t> pick[kVariantsWithExtremes];
  for (size_t i = 0; i < keys.size(); ++i) {
    const BrickKey k = keys[i].Canonical();
    if (uint32_t(k.variant) < pyr_.variants) pick[uint32_t(k.variant)].push_back(i);
  }
  size_t arrived = 0;
  Status first_error = Status::Ok();
  // Each request holds at most the server's --max-keys keys (a larger one would be refused
  // whole, and the bricks asked for again for ever). The limit read at Open may have gone down
  // since (the store restarted with a lower --max-keys): a request refused INVALID_ARGUMENT
  // reads it again, and goes again in smaller requests if it was too large.
  for (uint32_t v = 0; v < kVariantsWithExtremes; ++v) {
    for (size_t at = 0; at < pick[v].size();) {
      const size_t end = std::min(pick[v].size(), at + size_t(max_keys_.load()));
      const std::vector<size_t> part(pick[v].begin() + at, pick[v].begin() + end);
      grpc::StatusCode code;
      Status s = FetchVariant(BrickVariant(v), keys, part, out, ok, &arrived, &code);
      if (code == grpc::StatusCode::INVALID_ARGUMENT && MaxKeysWentDown(part.size(), s)) continue;
      if (!s.ok() && first_error.ok()) first_error = s;
      at = end;
    }
  }
  if (arrived == 0 && !first_error.ok()) return first_error;
  return Status::Ok();
}

bool RemoteBrickSource::MaxKeysWentDown(size_t sent, const Status& refusal) {
  {
    std::lock_guard<std::mutex> l(limit_mu_);
    const auto now = std::chrono::steady_clock::now();
    if (now < next_limit_read_) return false;
    next_limit_read_ = now + std::chrono::seconds(1);
  }
  pb::Volume v;
  if (!VolumeWithoutIndex(conn_, id_, nullptr, &v).ok()) return false;
  const uint32_t limit = MaxKeysOf(v);
  const uint32_t was = max_keys_.exchange(limit);
  std::lock_guard<std::mutex> l(limit_mu_);
  if (limit < sent) {
    std::fprintf(stderr,
                 "gvx-render: volume %s: the brick store now takes at most %u keys per FetchBricks "
                 "(--max-keys; %u before); asking again in smaller requests\n",
                 id_.c_str(), limit, was);
  } else if (const uint64_t n = refused_log_.Count()) {
    // Not the limit: the request's own fault, asked again only as the renderer retries bricks.
    std::fprintf(stderr,
                 "gvx-render: volume %s: %llu FetchBricks refused (INVALID_ARGUMENT) since the "
                 "last such line: %s\n",
                 id_.c_str(), (unsigned long long)n, refusal.message().c_str());
  }
  std::fflush(stderr);
  return limit < sent;
}

void RemoteBrickSource::CancelFetches() {
  std::lock_guard<std::mutex> l(calls_mu_);
  cancelled_ = true;
  for (grpc::ClientContext* c : calls_) c->TryCancel();
}

Status RemoteBrickSource::FetchVariant(BrickVariant variant, const std::vector<BrickKey>& keys,
                                       const std::vector<size_t>& pick, uint8_t* out,
                                       std::vector<bool>* ok, size_t* arrived_total,
                                       grpc::StatusCode* code) {
  *code = grpc::StatusCode::CANCELLED;
  const size_t bb = brick_bytes();
  grpc::ClientContext ctx;
  conn_->Prepare(&ctx, std::chrono::milliseconds(10000));
  pb::FetchBricksRequest req;
  req.set_volume_id(id_);
  req.set_variant(pb::BrickVariant(variant));
  req.set_expect_header_crc32c(header_crc_);
  for (size_t i : pick) {
    const BrickKey& k = keys[i];
    pb::BrickKey* pk = req.add_keys();
    pk->set_level(k.level);
    pk->set_x(k.x);
    pk->set_y(k.y);
    pk->set_z(k.z);
  }
  {
    std::lock_guard<std::mutex> l(calls_mu_);
    if (cancelled_) return Status::Error("fetch cancelled");
    calls_.push_back(&ctx);
  }
  auto reader = conn_->stub()->FetchBricks(&ctx, req);
  pb::BrickPayload p;
  size_t arrived = 0;
  while (reader->Read(&p)) {
    if (p.ordinal() >= pick.size() || p.error_code() != 0) continue;
    const size_t i = pick[p.ordinal()];
    const BrickKey& k = keys[i];
    if (p.key().level() != k.level || p.key().x() != k.x || p.key().y() != k.y ||
        p.key().z() != k.z || p.variant() != pb::BrickVariant(variant))
      continue;
    uint8_t* dst = out + size_t(i) * bb;
    const BrickEntry& e = entries_[pyr_.EntryIndex(k.Canonical())];
    bytes_ += p.data().size();
    if (e.flags & kConstant) {
      FillConstant(info_.dtype, e.value, dst, size_t(pyr_.stored_voxels()));
    } else if (p.flags() & kConstant) {
      continue;  // constant there but not in our index: the store was replaced under us
    } else {
      const std::string& d = p.data();
      if (Crc32c(d.data(), d.size()) != e.crc32c) continue;  // damaged in transit
      if (p.codec() > 2) continue;
      if (!Decompress(Codec(p.codec()), d.data(), d.size(), dst, bb).ok()) continue;
    }
    (*ok)[i] = true;
    ++arrived;
  }
  grpc::Status s = reader->Finish();
  {
    std::lock_guard<std::mutex> l(calls_mu_);
    calls_.erase(std::find(calls_.begin(), calls_.end(), &ctx));
    if (cancelled_) return Status::Error("fetch cancelled");
  }
  conn_->Report(s);
  *code = s.error_code();
  if (s.error_code() == grpc::StatusCode::FAILED_PRECONDITION) {
    replaced_ = true;
    return Status::Error("the volume was replaced on the brick store");
  }
  if (s.error_code() == grpc::StatusCode::NOT_FOUND) {
    removed_ = true;
    return Status::Error("the volume was removed from the brick store");
  }
  *arrived_total += arrived;
  if (!s.ok() && arrived == 0) return Status::Error("FetchBricks failed: " + s.error_message());
  return Status::Ok();
}

}  // namespace gvx
