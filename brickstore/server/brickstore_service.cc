// BrickStoreService implementation.
#include "brickstore/server/brickstore_service.h"

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <deque>
#include <future>

#include <nlohmann/json.hpp>

#include "brickstore/core/crc32c.h"
#include "brickstore/server/auth.h"

namespace gvx {
namespace pb = gvx::brickstore::v1;
namespace {

// Decrements a counter when the scope ends.
struct CounterGuard {
  std::atomic<uint32_t>* c;
  ~CounterGuard() { c->fetch_sub(1); }
};

}  // namespace

std::string MetadataModality(const std::string& metadata_json) {
  const nlohmann::json j = nlohmann::json::parse(metadata_json, nullptr, /*allow_exceptions=*/false);
  if (!j.is_object()) return std::string();
  const auto it = j.find("modality");
  if (it == j.end() || !it->is_string()) return std::string();
  // Every summary of ListVolumes carries it: a crafted store's megabytes of "modality" made the
  // whole list too large to send. A DICOM modality (a CS value) is at most 16 characters.
  const std::string& m = it->get_ref<const std::string&>();
  return m.size() <= kMaxModalityBytes ? m : std::string();
}

namespace {

void FillSummary(const std::string& id, const StoreReader& r, pb::VolumeSummary* s) {
  const StoreHeader& h = r.header();
  s->set_volume_id(id);
  for (int a = 0; a < 3; ++a) s->add_dims(h.dims[a]);
  s->set_dtype(pb::DType(h.dtype));
  s->set_brick_size(h.brick_size);
  s->set_num_levels(h.num_levels);
  s->set_brick_count(r.pyramid().total_bricks);
  s->set_variants(r.variants());
  s->set_file_bytes(r.file_bytes());
  s->set_modality(MetadataModality(r.metadata_json()));
}

pb::BrickPayload ReadPayload(const StoreReader& r, const BrickKey& k, uint32_t ordinal) {
  pb::BrickPayload p;
  pb::BrickKey* key = p.mutable_key();
  key->set_level(k.level);
  key->set_x(k.x);
  key->set_y(k.y);
  key->set_z(k.z);
  p.set_ordinal(ordinal);
  p.set_variant(pb::BrickVariant(k.variant));
  const BrickEntry& e = r.entry(k);
  p.set_codec(pb::Codec(e.codec));
  p.set_flags(e.flags);
  p.set_value(e.value);
  p.set_decoded_bytes(uint32_t(r.brick_bytes()));
  if (e.flags & kConstant) return p;
  std::vector<uint8_t> bytes;
  Status s = r.ReadStored(k, &bytes);
  if (!s.ok()) {
    // ReadStored's message names the file and brick; CRC failures are data loss, the rest I/O.
    bool crc = s.message().find("checksum") != std::string::npos ||
               s.message().find("CRC") != std::string::npos;
    p.set_error_code(crc ? grpc::StatusCode::DATA_LOSS : grpc::StatusCode::INTERNAL);
    p.set_error_message(crc ? "stored brick failed its CRC-32C check" : "brick read failed");
    return p;
  }
  p.set_data(bytes.data(), bytes.size());
  p.set_crc32c(e.crc32c);
  return p;
}

// FAILED_PRECONDITION when the client's index came with another store than the one under the
// id now (`expect` is the Volume.header_crc32c it was given; 0: the client does not check).
grpc::Status CheckHeaderCrc(const std::string& id, const StoreReader& r, uint32_t expect) {
  const uint32_t now = r.header().header_crc32c;
  if (expect == 0 || expect == now) return grpc::Status::OK;
  char crcs[64];
  std::snprintf(crcs, sizeof crcs, "header CRC 0x%08x now, 0x%08x expected", now, expect);
  return grpc::Status(
      grpc::StatusCode::FAILED_PRECONDITION,
      "volume " + id + " was replaced on the brick store (" + crcs + "); open it again");
}

double MsSince(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace

BrickStoreService::BrickStoreService(VolumeCatalog* catalog, TaskPool* pool,
                                     BrickStoreLimits limits, std::string token,
                                     bool log_requests, bool require_client_cert)
    : catalog_(catalog),
      pool_(pool),
      limits_(limits),
      token_(std::move(token)),
      log_requests_(log_requests),
      require_client_cert_(require_client_cert) {}

grpc::Status BrickStoreService::CheckAuth(grpc::ServerContext* ctx) const {
  return CheckCallAuth(ctx, token_, require_client_cert_);
}

grpc::Status BrickStoreService::AdmitStream() {
  if (active_streams_.fetch_add(1) < limits_.max_streams) return grpc::Status::OK;
  active_streams_.fetch_sub(1);
  return grpc::Status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                      "too many concurrent FetchBricks/GetBrickIndex streams (limit " +
                          std::to_string(limits_.max_streams) + ")");
}

grpc::Status BrickStoreService::Resolve(const std::string& id,
                                        std::shared_ptr<const StoreReader>* out) {
  if (!IsValidVolumeId(id))
    return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT,
                        "volume id must match [A-Za-z0-9_-][A-Za-z0-9._-]{0,127}");
  *out = catalog_->Find(id);
  if (!*out) return grpc::Status(grpc::StatusCode::NOT_FOUND, "no such volume: " + id);
  return grpc::Status::OK;
}

std::vector<std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface>>
BrickStoreService::Interceptors() const {
  std::vector<std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface>> v;
  v.push_back(std::make_unique<AnswerSendBoundFactory>(
      limits_.write_stall_timeout_ms, "gvx-brickstore", pb::BrickStore::service_full_name()));
  return v;
}

std::string BrickStoreService::StallWhy(const char* method) const {
  return std::string("a ") + method + " message could not be sent for " +
         std::to_string(limits_.write_stall_timeout_ms) +
         " ms: the client reads nothing (--write-stall-timeout-ms)";
}

// The method and the bound only: the volume id stays out of this line (log_requests' lines
// carry it), and nothing of the client's.
void BrickStoreService::LogStall(const char* method) const {
  std::fprintf(stderr,
               "gvx-brickstore: a %s stream's message could not be sent for %d ms (its client "
               "reads nothing); stream ended (--write-stall-timeout-ms)\n",
               method, limits_.write_stall_timeout_ms);
  std::fflush(stderr);
}

grpc::Status BrickStoreService::ListVolumes(grpc::ServerContext* ctx,
                                            const pb::ListVolumesRequest*,
                                            pb::ListVolumesResponse* resp) {
  grpc::Status auth = CheckAuth(ctx);
  if (!auth.ok()) return auth;
  catalog_->Rescan();
  for (const auto& kv : catalog_->List()) FillSummary(kv.first, *kv.second, resp->add_volumes());
  return grpc::Status::OK;
}

grpc::Status BrickStoreService::GetVolume(grpc::ServerContext* ctx,
                                          const pb::GetVolumeRequest* req, pb::Volume* v) {
  grpc::Status st = CheckAuth(ctx);
  if (!st.ok()) return st;
  std::shared_ptr<const StoreReader> r;
  st = Resolve(req->volume_id(), &r);
  if (!st.ok()) return st;
  const StoreHeader& h = r->header();
  const PyramidGeometry& p = r->pyramid();
  v->set_volume_id(req->volume_id());
  v->set_max_keys(limits_.max_keys);
  v->set_format_version(h.version);
  v->set_dtype(pb::DType(h.dtype));
  for (int a = 0; a < 3; ++a) v->add_dims(h.dims[a]);
  for (int i = 0; i < 16; ++i) v->add_patient_matrix(h.patient_matrix[i]);
  v->set_brick_size(h.brick_size);
  v->set_apron(h.apron);
  for (uint32_t l = 0; l < p.num_levels; ++l) {
    pb::Level* lv = v->add_levels();
    for (int a = 0; a < 3; ++a) {
      lv->add_dims(p.levels[l].dims[a]);
      lv->add_bricks(p.levels[l].bricks[a]);
    }
    lv->set_first(p.levels[l].first);
  }
  v->set_brick_count(p.total_bricks);
  v->set_variants(r->variants());
  v->set_value_min(h.value_min);
  v->set_value_max(h.value_max);
  v->set_window_center(h.window_center);
  v->set_window_width(h.window_width);
  v->set_metadata_json(r->metadata_json());
  v->set_file_bytes(r->file_bytes());
  v->set_header_crc32c(h.header_crc32c);
  v->set_decoded_brick_bytes(uint32_t(r->brick_bytes()));
  // The mean's entries alone unless the client asks for every variant: what a client that
  // knows no variants expects (brick_count entries).
  const bool all = req->all_variants();
  v->set_all_variants(all);
  v->set_index_crc32c(all ? h.index_crc32c : r->mean_index_crc32c());
  v->set_rescale_slope(r->info().rescale_slope);
  v->set_rescale_intercept(r->info().rescale_intercept);
  size_t index_bytes = (all ? p.entry_count() : p.total_bricks) * sizeof(BrickEntry);
  // Inlined only where it fits the send limit beside everything else (the metadata may be up to
  // 16 MiB): otherwise gRPC refused the answer, where GetBrickIndex could have sent the index.
  // The index field adds its tag and length (6 bytes at most), index_inline 2.
  bool inline_index = !req->omit_index() && index_bytes <= limits_.max_inline_index_bytes &&
                      v->ByteSizeLong() + index_bytes + 8 <= limits_.max_message_bytes;
  v->set_index_inline(inline_index);
  if (inline_index) v->set_index_entries(r->entries().data(), index_bytes);
  return grpc::Status::OK;
}

grpc::Status BrickStoreService::GetBrickIndex(grpc::ServerContext* ctx,
                                              const pb::GetBrickIndexRequest* req,
                                              grpc::ServerWriter<pb::BrickIndexChunk>* writer) {
  grpc::Status st = CheckAuth(ctx);
  if (!st.ok()) return st;
  // A client that does not read keeps this handler (and its thread) blocked in Write, so these
  // streams take a slot as FetchBricks streams do.
  st = AdmitStream();
  if (!st.ok()) return st;
  CounterGuard guard{&active_streams_};
  std::shared_ptr<const StoreReader> r;
  st = Resolve(req->volume_id(), &r);
  if (!st.ok()) return st;
  st = CheckHeaderCrc(req->volume_id(), *r, req->expect_header_crc32c());
  if (!st.ok()) return st;
  const size_t per_chunk = std::max<size_t>(1, limits_.index_chunk_bytes / sizeof(BrickEntry));
  const auto& entries = r->entries();
  const size_t count = req->all_variants() ? entries.size() : r->pyramid().total_bricks;
  BoundedWriter bounded(ctx, writer, limits_.write_stall_timeout_ms, StallWhy("GetBrickIndex"));
  for (size_t first = 0; first < count; first += per_chunk) {
    if (ctx->IsCancelled()) break;
    size_t n = std::min(per_chunk, count - first);
    pb::BrickIndexChunk chunk;
    chunk.set_first(first);
    chunk.set_index_entries(&entries[first], n * sizeof(BrickEntry));
    if (!bounded.Write(chunk)) break;
  }
  if (bounded.Stalled()) {
    LogStall("GetBrickIndex");
    return bounded.StallStatus();  // what the client got with the cancel
  }
  if (ctx->IsCancelled()) return grpc::Status(grpc::StatusCode::CANCELLED, "cancelled");
  return grpc::Status::OK;
}

grpc::Status BrickStoreService::FetchBricks(grpc::ServerContext* ctx,
                                            const pb::FetchBricksRequest* req,
                                            grpc::ServerWriter<pb::BrickPayload>* writer) {
  const auto t0 = std::chrono::steady_clock::now();
  grpc::Status st = CheckAuth(ctx);
  if (!st.ok()) return st;
  st = AdmitStream();
  if (!st.ok()) return st;
  CounterGuard guard{&active_streams_};
  std::shared_ptr<const StoreReader> r;
  st = Resolve(req->volume_id(), &r);
  if (!st.ok()) return st;
  // Before the keys and the variant: they were chosen from the client's index, so against
  // another store they would give a misleading INVALID_ARGUMENT.
  st = CheckHeaderCrc(req->volume_id(), *r, req->expect_header_crc32c());
  if (!st.ok()) return st;
  const int n = req->keys_size();
  if (uint32_t(n) > limits_.max_keys)
    return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT,
                        "too many keys: " + std::to_string(n) + " > limit " +
                            std::to_string(limits_.max_keys));
  const uint32_t variant = uint32_t(req->variant());
  if (variant >= r->variants())
    return grpc::Status(
        grpc::StatusCode::INVALID_ARGUMENT,
        "volume " + req->volume_id() + " has no " +
            (variant < kVariantsWithExtremes ? VariantName(BrickVariant(variant)) : "such") +
            " variant (" + std::to_string(r->variants()) + " in the store)");
  std::vector<BrickKey> keys(n);
  for (int i = 0; i < n; ++i) {
    const pb::BrickKey& k = req->keys(i);
    keys[i] = BrickKey{k.level(), k.x(), k.y(), k.z(), BrickVariant(variant)};
    if (!r->pyramid().IsValid(keys[i]))
      return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT,
                          "key " + std::to_string(i) + " (level " + std::to_string(k.level()) +
                              ", " + std::to_string(k.x()) + ", " + std::to_string(k.y()) + ", " +
                              std::to_string(k.z()) + ") is outside the volume");
  }

  // Reads run on the pool up to read_window bricks and read_ahead_bytes stored bytes ahead
  // (at least one brick); writes go out in request order.
  std::deque<std::pair<std::future<pb::BrickPayload>, uint64_t>> window;  // read, stored bytes
  int next = 0;
  uint64_t bytes = 0, ahead = 0, ahead_peak = 0;
  uint32_t errors = 0;
  bool client_gone = false;
  BoundedWriter bounded(ctx, writer, limits_.write_stall_timeout_ms, StallWhy("FetchBricks"));
  auto stored = [&](int i) {
    const BrickEntry& e = r->entry(keys[i]);
    return (e.flags & kConstant) ? uint64_t(0) : uint64_t(e.stored_bytes);
  };
  auto fill = [&] {
    while (next < n && window.size() < limits_.read_window) {
      const uint64_t b = stored(next);
      if (!window.empty() && ahead + b > limits_.read_ahead_bytes) break;
      BrickKey k = keys[next];
      uint32_t ordinal = uint32_t(next);
      window.emplace_back(pool_->Submit([r, k, ordinal] { return ReadPayload(*r, k, ordinal); }), b);
      ahead += b;
      ahead_peak = std::max(ahead_peak, ahead);
      ++next;
    }
  };
  fill();
  while (!window.empty()) {
    pb::BrickPayload p = window.front().first.get();
    ahead -= window.front().second;
    window.pop_front();
    if (!client_gone) fill();
    if (client_gone) continue;  // drain what is in flight, send nothing more
    if (p.ByteSizeLong() > limits_.max_message_bytes) {
      // gRPC would refuse it and cancel the whole call. The catalog does not serve stores
      // with such bricks; should one get here all the same, it is this key's error.
      p.clear_data();
      p.set_crc32c(0);
      p.set_error_code(grpc::StatusCode::RESOURCE_EXHAUSTED);
      p.set_error_message("brick exceeds the server's message limit (--max-message-mb)");
    }
    bytes += p.data().size();
    errors += p.error_code() != 0;
    // Every payload fits the send limit, so a failed write is the client going away, or one
    // that reads nothing (bounded.Stalled()).
    if (ctx->IsCancelled() || !bounded.Write(p)) client_gone = true;
  }
  if (log_requests_)
    std::fprintf(
        stderr,
        "gvx-brickstore: FetchBricks %s (%s): %d keys, %llu bytes, %u errors, %.1f ms, read "
        "ahead at most %llu bytes%s\n",
        req->volume_id().c_str(), VariantName(BrickVariant(variant)), n, (unsigned long long)bytes,
        errors, MsSince(t0), (unsigned long long)ahead_peak, client_gone ? " (client went away)" : "");
  if (bounded.Stalled()) {
    LogStall("FetchBricks");
    return bounded.StallStatus();  // what the client got with the cancel
  }
  if (client_gone) return grpc::Status(grpc::StatusCode::CANCELLED, "client went away");
  return grpc::Status::OK;
}

}  // namespace gvx
