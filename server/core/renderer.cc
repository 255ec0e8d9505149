// Renderer implementation: pool sizing from the budget, the node tree mirror on the host,
// request handling and the synchronous streaming loop.
#include "server/core/renderer.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <initializer_list>

#include "server/core/lru.h"
#include "server/core/ray_marcher.h"
#include "server/core/vec.h"

namespace gvx {
namespace {

double Ms(std::chrono::steady_clock::time_point a) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - a).count();
}

Vec3 ToVec(const double v[3]) { return V3(float(v[0]), float(v[1]), float(v[2])); }

}  // namespace

Status Renderer::Create(BrickSource* source, const RendererOptions& opt,
                        std::unique_ptr<Renderer>* out) {
  std::unique_ptr<Renderer> r(new Renderer());
  r->source_ = source;
  r->opt_ = opt;
  const PyramidGeometry& pyr = source->pyramid();
  const VolumeInfo& info = source->info();
  // The marcher works in voxel space through the inverse of this matrix (a store from before
  // the pre-filter checked it, or from another writer, may still have a singular one).
  const std::string why = GeometryProblem(info);
  if (!why.empty()) return Status::Error("the volume's geometry is singular: " + why);
  // The trilinear filter and the gradient read up to one texel past a brick's interior on each
  // side; with no apron they would read the neighbouring slot's texels (measured: DVR 30 dB from
  // the reference instead of 65).
  if (pyr.apron < 1 || pyr.apron > kMaxApron)
    return Status::Error("the store's bricks have an apron of " + std::to_string(pyr.apron) +
                         " voxels; the renderer needs 1 to " + std::to_string(kMaxApron));
  if (opt.device == "cuda") {
    r->backend_ = MakeCudaBackend();
    if (!r->backend_) return Status::Error("--device cuda: no CUDA device (or GVX built without CUDA)");
  } else if (opt.device == "auto") {
    r->backend_ = MakeCudaBackend();
    if (!r->backend_) r->backend_ = MakeCpuBackend();
  } else if (opt.device == "cpu") {
    r->backend_ = MakeCpuBackend();
  } else {
    return Status::Error("unknown device '" + opt.device + "' (auto, cuda or cpu)");
  }
  // One tree per variant the views may sample (levels >= 1; level-0 tiles are shared).
  r->variants_ = opt.extremes && pyr.variants >= kVariantsWithExtremes && pyr.num_levels > 1
                     ? kVariantsWithExtremes
                     : kVariantsMeanOnly;
  // What the full trees need: every node they can have (one per brick plus the unused corners
  // of tiles at the borders): the level-0 tiles under level 1 once, the tiles of levels >= 1
  // once per variant. The node pool is sized from the budget below, not from this.
  uint64_t full_nodes = 1;
  for (uint32_t l = 1; l < pyr.num_levels; ++l)
    full_nodes += 8 * pyr.levels[l].count() * (l == 1 ? 1 : r->variants_);
  PoolConfig& cfg = r->cfg_;
  cfg.side = pyr.stored_side();
  cfg.format = PoolFormat(uint32_t(info.dtype));
  const uint64_t slot_bytes = uint64_t(pyr.stored_voxels()) * DTypeSize(info.dtype);
  // A budget beyond what uint64 counts (1e300 GB) is the most there is: the cast of a double
  // out of range is undefined (it came out as a cache of 8 slots).
  if (!std::isfinite(opt.cache_gb) || !(opt.cache_gb > 0))
    return Status::Error("cache_gb must be a finite number > 0");
  const double budget_bytes = opt.cache_gb * double(1ull << 30);
  const uint64_t budget = budget_bytes >= 0x1p63 ? uint64_t(1) << 63 : uint64_t(budget_bytes);
  uint64_t slots = budget / slot_bytes;
  // Never more slots than bricks that are not constant (the variants' own bricks of levels >= 1
  // included), never fewer than 8.
  uint64_t needed = 0;
  for (uint32_t v = 0; v < r->variants_; ++v)
    for (uint64_t i = v == 0 ? 0 : pyr.levels[0].count(); i < pyr.total_bricks; ++i)
      if (!(source->entry(v * pyr.total_bricks + i).flags & kSubtreeConstant)) ++needed;
  slots = std::min<uint64_t>(slots, std::max<uint64_t>(needed, 8));
  slots = std::max<uint64_t>(slots, 8);
  uint32_t s = uint32_t(std::ceil(std::cbrt(double(slots))));
  const uint32_t max_side = 16384 / cfg.side;
  s = std::min(s, max_side);
  cfg.slots[0] = cfg.slots[1] = s;
  cfg.slots[2] = std::min<uint32_t>(max_side, uint32_t((slots + uint64_t(s) * s - 1) / (uint64_t(s) * s)));
  cfg.slot_count = uint32_t(std::min<uint64_t>(slots, uint64_t(cfg.slots[0]) * cfg.slots[1] * cfg.slots[2]));
  // Node pool: min(full trees, max(4096, 16 x slots)) nodes, i.e. at least two tiles per brick
  // slot. Every tile that holds bricks holds at least one, so the tiles with bricks never take
  // more than half the pool; the rest is for the interior tiles and for leaves that need no
  // brick (constant, outside, invisible). When the pool is full, tiles are evicted (AllocTile,
  // Reclaim): the oldest of those that hold no brick (the brick LRU took them back), have no
  // tile of their own and are not in use in this frame. 16 + 4 + 1 bytes per node on the device
  // and ~40 on the host: small next to the bricks.
  {
    uint64_t cap = opt.node_capacity ? uint64_t(opt.node_capacity)
                                     : std::max<uint64_t>(4096, 16ull * cfg.slot_count);
    cap = std::min(cap, full_nodes);
    cap = std::max<uint64_t>(cap, std::min<uint64_t>(full_nodes, 9));  // the root + one tile
    cap = 1 + (cap - 1) / 8 * 8;
    if (cap >= (1ull << 31)) return Status::Error("node pool of more than 2^31 nodes");
    cfg.node_capacity = uint32_t(cap);
  }
  cfg.apron = pyr.apron;
  if (info.value_max > info.value_min)
    cfg.value_max_abs = std::max(std::fabs(info.value_min), std::fabs(info.value_max));
  {
    const uint32_t n = pyr.brick_size;
    const uint32_t sub = n >= 64 ? n / 16 : 4;
    cfg.sub_size = sub;
    cfg.sub_k = (n % sub == 0 && n / sub >= 2) ? n / sub : 1;
  }
  cfg.max_misses = opt.max_misses;
  cfg.max_uploads = opt.max_uploads_per_frame;
  GVX_RETURN_IF_ERROR(r->backend_->Init(cfg));
  r->keys_.assign(cfg.node_capacity, BrickKey{});
  r->child_.assign(cfg.node_capacity, kLeaf);
  r->is_masked_.assign(cfg.node_capacity, 0);
  r->write_pos_.assign(cfg.node_capacity, 0);
  r->write_stamp_.assign(cfg.node_capacity, 0);
  r->has_brick_.assign(cfg.node_capacity, 0);
  r->evicted_.assign(cfg.max_uploads, kNoBrick);
  {
    const uint32_t tiles = (cfg.node_capacity - 1) / 8;
    r->tile_frame_.assign(tiles, 0);
    r->tile_parent_.assign(size_t(tiles) * kVariantsWithExtremes, kNoChild);
    r->tile_live_.assign(tiles, 0);
  }
  r->max_spacing_ = std::max({info.Spacing(0), info.Spacing(1), info.Spacing(2)});
  r->misses_.resize(cfg.max_misses);
  if (r->variants_ > 1) r->l0_tile_.assign(pyr.levels[1].count(), kNoChild);
  // The root: the single brick of the top level, of the mean's tree until a view wants another.
  BrickKey root{pyr.num_levels - 1, 0, 0, 0};
  for (uint32_t v = 0; v < r->variants_; ++v)
    r->root_child_[v] = r->MakeNode(BrickKey{root.level, 0, 0, 0, BrickVariant(v)}).child;
  r->keys_[0] = root;
  Node n = r->MakeNode(root);
  r->child_[0] = n.child;
  r->backend_->WriteNodes({0}, {n});
  *out = std::move(r);
  return Status::Ok();
}

Node Renderer::MakeNode(const BrickKey& key) const {
  const PyramidGeometry& pyr = source_->pyramid();
  Node n;
  n.info = key.level & kInfoLevelMask;
  if (!pyr.IsValid(key)) {
    n.child = kLeaf;
    n.info |= kInfoOutside;
    n.vmin = n.vmax = 0;
    return n;
  }
  // The range of the node's own pyramid: a max brick's apron can exceed the mean's range.
  const BrickEntry& e = source_->entry(pyr.EntryIndex(key));
  n.vmin = e.min;
  n.vmax = e.max;
  const bool constant = (e.flags & kSubtreeConstant) != 0;
  if (constant) n.info |= kInfoConstant;
  n.child = (key.level == 0 || constant) ? kLeaf : kNoChild;
  return n;
}

double Renderer::ToStored(double modality) const {
  const VolumeInfo& info = source_->info();
  return (modality - info.rescale_intercept) / info.rescale_slope;
}

void Renderer::Put(uint32_t node, const Node& n) {
  if (write_stamp_[node] == write_batch_) {
    write_nodes_[write_pos_[node]] = n;
    return;
  }
  write_stamp_[node] = write_batch_;
  write_pos_[node] = uint32_t(write_idx_.size());
  write_idx_.push_back(node);
  write_nodes_.push_back(n);
}

Status Renderer::RefineNode(uint32_t node) {
  if (child_[node] != kNoChild) {  // already refined (duplicate request)
    if (child_[node] != kLeaf) Touch(TileOf(child_[node]));
    return Status::Ok();
  }
  const BrickKey k = keys_[node];
  if (node != 0) Touch(TileOf(node));  // never evicted to make room for its own children
  // Level 0 is every variant's: a level-1 node whose brick position has a level-0 tile already
  // (made under another variant's tree) points at that tile, bricks and all.
  const PyramidGeometry& pyr = source_->pyramid();
  uint32_t* shared =
      k.level == 1 && !l0_tile_.empty() ? &l0_tile_[pyr.IndexOf(k) - pyr.levels[1].first] : nullptr;
  uint32_t first;
  if (shared && *shared != kNoChild) {
    first = *shared;
  } else {
    const uint32_t t = AllocTile();
    if (t == kNoChild) return Status::Error("node pool full");
    first = 1 + 8 * t;
    if (shared) *shared = first;
    for (uint32_t c = 0; c < 8; ++c) {
      BrickKey ck{k.level - 1, 2 * k.x + (c & 1), 2 * k.y + ((c >> 1) & 1), 2 * k.z + (c >> 2),
                  k.level == 1 ? BrickVariant::kMean : k.variant};
      keys_[first + c] = ck;
      Node cn = MakeNode(ck);
      child_[first + c] = cn.child;
      if (Invisible(first + c)) {  // never asked for: rays skip it without a request
        cn.info |= kInfoConstant;
        is_masked_[first + c] = 1;
        masked_.push_back(first + c);
      }
      Put(first + c, cn);
    }
  }
  // The parent, now pointing at its tile.
  tile_parent_[size_t(TileOf(first)) * kVariantsWithExtremes + uint32_t(k.variant)] = node;
  Touch(TileOf(first));
  Node pn = MakeNode(k);
  pn.child = first;
  if (is_masked_[node]) pn.info |= kInfoConstant;
  child_[node] = first;
  Put(node, pn);
  return Status::Ok();
}

uint32_t Renderer::AllocTile() {
  uint32_t t;
  if (next_tile_ + 8 <= cfg_.node_capacity) {
    t = TileOf(next_tile_);
    next_tile_ += 8;
  } else {
    // A full scan of the tiles per Reclaim: it frees a batch of the oldest at once, and a
    // batch of requests scans again only while scans find something (at most 8 times).
    if (free_tiles_.empty() && reclaim_batch_ != write_batch_) {
      const uint32_t want = std::max<uint32_t>(8, tile_capacity() / 64);
      if (Reclaim(want) == 0 || ++reclaim_scans_ >= 8) reclaim_batch_ = write_batch_;
    }
    if (free_tiles_.empty()) {
      ++tile_misses_;
      return kNoChild;
    }
    t = free_tiles_.back();
    free_tiles_.pop_back();
  }
  tile_live_[t] = 1;
  ++tiles_live_;
  tile_frame_[t] = frame_;
  return t;
}

void Renderer::Touch(uint32_t t) {
  // Up the tree through the current variant's parent (a shared level-0 tile has one per tree).
  while (tile_frame_[t] != frame_) {
    tile_frame_[t] = frame_;
    const uint32_t* par = &tile_parent_[size_t(t) * kVariantsWithExtremes];
    uint32_t p = par[uint32_t(variant_)];
    for (uint32_t v = 0; v < kVariantsWithExtremes && p == kNoChild; ++v) p = par[v];
    if (p == kNoChild || p == 0) return;
    t = TileOf(p);
  }
}

bool Renderer::SharedElsewhere(uint32_t n) const {
  if (keys_[n].level != 1 || variants_ < 2) return false;
  const uint32_t* par = &tile_parent_[size_t(TileOf(child_[n])) * kVariantsWithExtremes];
  for (uint32_t v = 0; v < kVariantsWithExtremes; ++v)
    if (v != uint32_t(keys_[n].variant) && par[v] != kNoChild) return true;
  return false;
}

bool Renderer::Evictable(uint32_t t) const {
  if (!tile_live_[t] || tile_frame_[t] >= frame_) return false;
  for (uint32_t v = 0; v < kVariantsWithExtremes; ++v)
    if (tile_parent_[size_t(t) * kVariantsWithExtremes + v] == 0) return false;  // the root's
  for (uint32_t n = 1 + 8 * t; n < 9 + 8 * t; ++n) {
    if (has_brick_[n]) return false;
    if (child_[n] != kNoChild && child_[n] != kLeaf && !SharedElsewhere(n)) return false;
    if (write_stamp_[n] == write_batch_) return false;
    if (in_flight_.count(n)) return false;
  }
  return true;
}

uint32_t Renderer::Reclaim(uint32_t want) {
  std::vector<std::pair<uint32_t, uint32_t>> cand;  // (frame last used, tile)
  const uint32_t tiles = tile_capacity();
  for (uint32_t t = 0; t < tiles; ++t)
    if (Evictable(t)) cand.emplace_back(tile_frame_[t], t);
  if (cand.empty()) return 0;
  if (cand.size() > want) {
    std::nth_element(cand.begin(), cand.begin() + want, cand.end());
    cand.resize(want);
  }
  for (const auto& c : cand) FreeTile(c.second);
  // Nodes masked before their tile went keep a stale entry in masked_ (UnmaskAll skips it);
  // drop those (and repeats of reused nodes) before the list outgrows the pool.
  if (masked_.size() > size_t(cfg_.node_capacity)) {
    std::vector<uint32_t> keep;
    for (uint32_t n : masked_)
      if (is_masked_[n]) keep.push_back(n);
    std::sort(keep.begin(), keep.end());
    keep.erase(std::unique(keep.begin(), keep.end()), keep.end());
    masked_.swap(keep);
  }
  return uint32_t(cand.size());
}

void Renderer::FreeTile(uint32_t t) {
  const uint32_t first = 1 + 8 * t;
  // Every parent (one per tree for a shared level-0 tile) goes back to "children not created":
  // rays that need finer data there ask for refinement again.
  for (uint32_t v = 0; v < kVariantsWithExtremes; ++v) {
    uint32_t& p = tile_parent_[size_t(t) * kVariantsWithExtremes + v];
    if (p == kNoChild) continue;
    if (child_[p] == first) {
      child_[p] = kNoChild;
      Node pn = MakeNode(keys_[p]);
      pn.child = kNoChild;
      if (is_masked_[p]) pn.info |= kInfoConstant;
      Put(p, pn);
    }
    p = kNoChild;
  }
  if (keys_[first].level == 0 && !l0_tile_.empty()) {
    const PyramidGeometry& pyr = source_->pyramid();
    const BrickKey& k = keys_[first];
    const BrickKey up{1, k.x / 2, k.y / 2, k.z / 2};
    uint32_t& shared = l0_tile_[pyr.IndexOf(up) - pyr.levels[1].first];
    if (shared == first) shared = kNoChild;
  }
  for (uint32_t n = first; n < first + 8; ++n) {
    // A shared level-0 tile below (kept by another tree, SharedElsewhere) loses this parent.
    if (child_[n] != kNoChild && child_[n] != kLeaf)
      tile_parent_[size_t(TileOf(child_[n])) * kVariantsWithExtremes + uint32_t(keys_[n].variant)] =
          kNoChild;
    keys_[n] = BrickKey{};
    child_[n] = kLeaf;
    is_masked_[n] = 0;
    has_brick_[n] = 0;
    failed_.erase(n);
  }
  tile_live_[t] = 0;
  --tiles_live_;
  ++tiles_freed_;
  free_tiles_.push_back(t);
}

Status Renderer::UploadBricks(const uint8_t* bricks, const uint32_t* nodes, uint32_t m,
                              double* ms) {
  GVX_RETURN_IF_ERROR(backend_->Upload(bricks, nodes, m, frame_ - 1, evicted_.data(), ms));
  // Evictions before uploads: a node both evicted and uploaded in one batch counts as holding
  // a brick (it may, LruAssign), so that its tile is never freed while a slot points at it.
  ForgetEvicted(m);
  for (uint32_t j = 0; j < m; ++j) {
    has_brick_[nodes[j]] = 1;
    if (nodes[j] != 0) Touch(TileOf(nodes[j]));
  }
  return Status::Ok();
}

void Renderer::ForgetEvicted(uint32_t m) {
  for (uint32_t j = 0; j < m; ++j)
    if (evicted_[j] < cfg_.node_capacity) has_brick_[evicted_[j]] = 0;
}

uint32_t Renderer::FlushLru(uint32_t want) {
  // The least recently used slots, none used by the last frame, give up their bricks (the
  // backend's Release: no data moves), and the owners' tiles become evictable at the next
  // request.
  want = std::min(want, n_unused_);
  uint32_t done = 0;
  while (done < want) {
    const uint32_t m = std::min(want - done, cfg_.max_uploads);
    double ms = 0;
    if (!backend_->Release(m, evicted_.data(), &ms).ok()) break;
    ForgetEvicted(m);
    done += m;
    n_unused_ -= m;
  }
  return done;
}

void Renderer::WantedLevels(const BrickKey& k, int* finest, int* coarsest) const {
  const RenderParams& P = last_params_;
  if (P.ortho_half_height > 0) {
    *finest = *coarsest = LodLevel(P, 0.0f);
    return;
  }
  const float size = float(source_->pyramid().brick_size) * float(1u << k.level);
  const float lo[3] = {float(k.x) * size, float(k.y) * size, float(k.z) * size};
  const float dims[3] = {P.dims.x, P.dims.y, P.dims.z};
  const float e[3] = {eye_voxel_.x, eye_voxel_.y, eye_voxel_.z};
  double near2 = 0, far2 = 0;
  for (int i = 0; i < 3; ++i) {
    const double a = lo[i], b = std::min(lo[i] + size, std::max(dims[i], lo[i]));
    const double nd = e[i] < a ? a - e[i] : (e[i] > b ? e[i] - b : 0.0);
    const double fd = std::max(std::fabs(e[i] - a), std::fabs(e[i] - b));
    near2 += nd * nd;
    far2 += fd * fd;
  }
  if (P.start_shift_mm > 0) {
    // The rays start on the plane through the moved eye (eye_voxel_) and their footprints grow
    // from the camera's own eye, eye_shift_mm behind it: a point lies at least eye_shift_mm plus
    // its distance in front of the plane from that eye (exact, the plane's normal in mm), and
    // at most eye_shift_mm plus its distance from the moved eye.
    double least = P.view_d;
    const double n[3] = {P.view_n.x, P.view_n.y, P.view_n.z};
    for (int i = 0; i < 3; ++i) {
      const double a = lo[i], b = std::min(lo[i] + size, std::max(dims[i], lo[i]));
      least += n[i] * (n[i] > 0 ? a : b);
    }
    // The marcher's float sum of the two parts can round across a bound by an ulp (64 mm at
    // 1e9 mm): a relative margin of 1e-6 keeps its levels inside these.
    *finest = LodLevel(P, float((P.eye_shift_mm + std::max(0.0, least)) * (1 - 1e-6)));
    *coarsest = LodLevel(P, float((P.eye_shift_mm + std::sqrt(far2) * max_spacing_) * (1 + 1e-6)));
    return;
  }
  // Voxel distance to mm: at least the smallest spacing, at most the largest (exact bounds for
  // orthonormal direction cosines; a sheared matrix can only cost an extra frame).
  *finest = LodLevel(P, float(std::sqrt(near2) * P.min_spacing));
  *coarsest = LodLevel(P, float(std::sqrt(far2) * max_spacing_));
}

bool Renderer::InFrustum(const BrickKey& k) const {
  const RenderParams& P = last_params_;
  const float size = float(source_->pyramid().brick_size) * float(1u << k.level);
  const double aspect = double(P.width) / double(std::max(1u, P.height));
  const bool ortho = P.ortho_half_height > 0;
  const double tx = ortho ? P.ortho_half_height * aspect : P.tan_half_fov * aspect;
  const double ty = ortho ? P.ortho_half_height : P.tan_half_fov;
  // A perspective frustum's apex is the camera's own eye, eye_shift_mm behind eye_voxel_ where
  // BuildParams moved it (0 otherwise).
  const double back = ortho ? 0.0 : P.eye_shift_mm;
  // Per frustum plane, whether every corner lies outside it.
  bool out[5] = {true, true, true, true, true};
  for (int c = 0; c < 8; ++c) {
    const double v[3] = {k.x * double(size) + ((c & 1) ? size : 0) - eye_voxel_.x,
                         k.y * double(size) + ((c & 2) ? size : 0) - eye_voxel_.y,
                         k.z * double(size) + ((c & 4) ? size : 0) - eye_voxel_.z};
    double q[3];
    frustum_inv_.ApplyVector(v, q);
    const double x = q[0], y = q[1], z = q[2] + back;
    const double sx = ortho ? tx : tx * z, sy = ortho ? ty : ty * z;
    const double m = 1e-3 * (std::fabs(sx) + std::fabs(sy)) + 1e-3;  // rounding slack
    out[0] = out[0] && x > sx + m;
    out[1] = out[1] && x < -sx - m;
    out[2] = out[2] && y > sy + m;
    out[3] = out[3] && y < -sy - m;
    out[4] = out[4] && z < -m;
  }
  return !(out[0] || out[1] || out[2] || out[3] || out[4]);
}

bool Renderer::InClip(const BrickKey& k) const {
  const RenderParams& P = last_params_;
  const double size = double(source_->pyramid().brick_size) * double(1u << k.level);
  const double lo[3] = {k.x * size, k.y * size, k.z * size};
  const double hi[3] = {lo[0] + size, lo[1] + size, lo[2] + size};
  const double clo[3] = {P.clip_lo.x, P.clip_lo.y, P.clip_lo.z};
  const double chi[3] = {P.clip_hi.x, P.clip_hi.y, P.clip_hi.z};
  const double m = 1e-3 * size + 1e-3;  // rounding slack for the rays' float arithmetic
  for (int a = 0; a < 3; ++a)
    if (hi[a] < clo[a] - m || lo[a] > chi[a] + m) return false;
  // Per plane, the corner furthest along its normal: with that one behind, all are.
  auto most = [&](const Vec3& n) {
    return n.x * (n.x > 0 ? hi[0] : lo[0]) + n.y * (n.y > 0 ? hi[1] : lo[1]) +
           n.z * (n.z > 0 ? hi[2] : lo[2]);
  };
  auto least = [&](const Vec3& n) {
    return n.x * (n.x > 0 ? lo[0] : hi[0]) + n.y * (n.y > 0 ? lo[1] : hi[1]) +
           n.z * (n.z > 0 ? lo[2] : hi[2]);
  };
  if (P.clip_plane_on && most(P.clip_n) + P.clip_d < -m * Length(P.clip_n)) return false;
  const double vm = m * Length(P.view_n);
  if (P.near_mm > 0 || P.far_mm < kInf) {
    if (most(P.view_n) + P.view_d < P.near_mm - vm) return false;
    if (least(P.view_n) + P.view_d > P.far_mm + vm) return false;
  }
  if (P.mode == RenderMode::kSlice) {  // the MPR plane, or its slab, at slice_t in front of the eye
    const double half = std::max(0.0, double(P.slab_half_mm));
    if (most(P.view_n) + P.view_d < P.slice_t - half - vm) return false;
    if (least(P.view_n) + P.view_d > P.slice_t + half + vm) return false;
  }
  return true;
}

bool Renderer::Invisible(uint32_t node) const {
  if (mask_key_.empty()) return false;
  const PyramidGeometry& pyr = source_->pyramid();
  const BrickKey& k = keys_[node];
  if (!pyr.IsValid(k)) return false;
  const BrickEntry& e = source_->entry(pyr.EntryIndex(k));
  const TransferFunctionView tf = tf_table_.View();
  if (tf.size < 2) return false;
  // One table entry of margin each side: the device's rounding of the index must not see a
  // visible entry the host missed.
  const float d = (tf.value_hi - tf.value_lo) / float(tf.size - 1);
  return TfInvisible(tf, e.min - d, e.max + d);
}

void Renderer::Mask(uint32_t node) {
  if (is_masked_[node]) return;
  Node n = MakeNode(keys_[node]);
  n.child = child_[node];
  n.info |= kInfoConstant;  // solid: rays stop here, skip the (invisible) range, ask nothing
  is_masked_[node] = 1;
  masked_.push_back(node);
  Put(node, n);
}

void Renderer::UnmaskAll() {
  if (masked_.empty()) return;
  ++write_batch_;
  write_idx_.clear();
  write_nodes_.clear();
  for (uint32_t node : masked_) {
    if (!is_masked_[node]) continue;  // its tile was evicted (or a repeat: done already)
    Node n = MakeNode(keys_[node]);
    n.child = child_[node];
    is_masked_[node] = 0;
    Put(node, n);
  }
  masked_.clear();
  backend_->WriteNodes(write_idx_, write_nodes_);
}

namespace {

// The marcher works in stored units. Where the rescale slope is negative the largest modality
// value (HU) is the smallest stored one, so MIP and MinIP, and their slabs, trade places there.
RenderMode StoredMode(RenderMode m, double slope) {
  if (slope >= 0) return m;
  return m == RenderMode::kMip ? RenderMode::kMinIp : m == RenderMode::kMinIp ? RenderMode::kMip : m;
}
SlabMode StoredSlabMode(SlabMode m, double slope) {
  if (slope >= 0) return m;
  return m == SlabMode::kMip ? SlabMode::kMinIp : m == SlabMode::kMinIp ? SlabMode::kMip : m;
}

}  // namespace

BrickVariant Renderer::VariantFor(const ViewParams& v) const {
  if (variants_ < kVariantsWithExtremes) return BrickVariant::kMean;
  const double slope = source_->info().rescale_slope;
  const RenderMode mode = StoredMode(v.mode, slope);
  const SlabMode slab_mode = StoredSlabMode(v.slab_mode, slope);
  const bool slab = mode == RenderMode::kSlice && v.slab_mm > 0;
  if (mode == RenderMode::kMip || (slab && slab_mode == SlabMode::kMip)) return BrickVariant::kMax;
  if (mode == RenderMode::kMinIp || (slab && slab_mode == SlabMode::kMinIp)) return BrickVariant::kMin;
  return BrickVariant::kMean;
}

void Renderer::SwitchVariant(BrickVariant v) {
  // The root is the one node every tree shares (the marcher starts at node 0): park the old
  // tree's first tile, bring the new one's, and the root's range and flags of that variant.
  root_child_[uint32_t(variant_)] = child_[0];
  variant_ = v;
  keys_[0].variant = v;
  child_[0] = root_child_[uint32_t(v)];
  Node n = MakeNode(keys_[0]);
  n.child = child_[0];
  backend_->WriteNodes({0}, {n});
  // Its brick: a variant's root is sampled by every ray that stops at the top level, and by
  // every ray as the fallback while the new tree fills. A brick of another variant resident:
  // pending until replaced (frames are not converged meanwhile), from the host copy at once
  // where there is one, else fetched through TakeRequests. Nothing resident yet (-1): from
  // the copy, or the rays ask.
  if (n.info & kInfoConstant) {
    root_pending_ = false;
    return;
  }
  root_pending_ = root_variant_ >= 0 && root_variant_ != int(v);
  if (root_variant_ != int(v)) ReplaceRootBrick();
}

bool Renderer::ReplaceRootBrick() {
  // Only into a slot the last frame did not use, as every upload (Deliver).
  if (n_unused_ == 0) return false;
  const std::vector<uint8_t>& copy = root_brick_[uint32_t(variant_)];
  if (copy.empty()) return false;
  // The root's previous slot keeps node 0 as its owner until the LRU reuses it; that reuse
  // clears node 0's (new) brick once more and the rays ask for it again (served from the host
  // copy): never a wrong brick, since a slot's owner only ever loses its pointer (LruAssign).
  const uint32_t root = 0;
  double ms = 0;
  if (!UploadBricks(copy.data(), &root, 1, &ms).ok()) return false;
  n_unused_ -= 1;
  resident_ = std::min<uint32_t>(cfg_.slot_count, resident_ + 1);
  root_variant_ = int(variant_);
  root_pending_ = false;
  return true;
}

uint32_t Renderer::RefineToTarget(uint32_t node) {
  uint32_t created = 0;
  std::vector<uint32_t> stack{node};
  while (!stack.empty()) {
    const uint32_t m = stack.back();
    stack.pop_back();
    if (child_[m] == kLeaf || is_masked_[m] || keys_[m].level == 0) continue;
    if (Invisible(m)) {
      Mask(m);
      continue;
    }
    if (!InFrustum(keys_[m]) || !InClip(keys_[m])) continue;
    int finest, coarsest;
    WantedLevels(keys_[m], &finest, &coarsest);
    if (finest >= int(keys_[m].level)) continue;  // no sample in this cell wants finer
    if (child_[m] == kNoChild) {
      if (!RefineNode(m).ok()) break;  // node pool full: rays keep asking, coarser meanwhile
      ++created;
    } else {
      Touch(TileOf(child_[m]));  // its nodes are on the stack: not to be evicted meanwhile
    }
    // A child tile one level down, or the tree is inconsistent: stop here rather than loop.
    if (keys_[child_[m]].level + 1 != keys_[m].level) continue;
    for (uint32_t c = 0; c < 8; ++c) stack.push_back(child_[m] + c);
  }
  return created;
}

Status CheckView(const ViewParams& v) {
  GVX_RETURN_IF_ERROR(CheckCamera(v.camera));
  if (v.width < 1 || v.height < 1 || v.width > 16384 || v.height > 16384)
    return Status::Error("image size must be 1..16384 pixels a side");
  auto finite = [](std::initializer_list<double> xs) {
    for (double x : xs)
      if (!std::isfinite(x)) return false;
    return true;
  };
  // Values in modality units or mm that the marcher takes as floats: finite and well inside
  // float range (a window of 1e39 became inf - (-inf) and drew black, not the grey it asks for).
  auto in_range = [](std::initializer_list<double> xs) {
    for (double x : xs)
      if (!(std::fabs(x) <= 1e30)) return false;
    return true;
  };
  if (!finite({v.quality}) || !(v.quality > 0)) return Status::Error("quality must be > 0");
  if (!finite({v.step_factor}) || !(v.step_factor > 0)) return Status::Error("step factor must be > 0");
  if (v.has_window && (!in_range({v.window_center, v.window_width}) || !(v.window_width > 0)))
    return Status::Error("window width must be in (0, 1e30] and the level finite, within 1e30");
  if (!in_range({v.iso_value})) return Status::Error("iso value must be finite, within 1e30");
  if (!in_range({v.slab_mm}) || v.slab_mm < 0) return Status::Error("slab thickness must be 0..1e30 mm");
  if (!finite({v.clip_lo[0], v.clip_lo[1], v.clip_lo[2], v.clip_hi[0], v.clip_hi[1], v.clip_hi[2]}))
    return Status::Error("clip box must be finite");
  if (v.clip_plane && !finite({v.clip_normal[0], v.clip_normal[1], v.clip_normal[2], v.clip_offset}))
    return Status::Error("clip plane must be finite");
  if (!(v.depth_alpha > 0 && v.depth_alpha <= 1)) return Status::Error("depth_alpha must be in (0, 1]");
  return Status::Ok();
}

Status SetPatientClipBox(const VolumeInfo& info, const double lo_mm[3], const double hi_mm[3],
                         ViewParams* v) {
  for (int a = 0; a < 3; ++a)
    if (!std::isfinite(lo_mm[a]) || !std::isfinite(hi_mm[a]))
      return Status::Error("clip box corners must be finite");
  Mat4d m, inv;
  std::memcpy(m.m, info.patient_matrix, sizeof m.m);
  if (!m.InverseAffine(&inv)) return Status::Error("the volume's patient matrix is singular");
  double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
  for (int c = 0; c < 8; ++c) {
    const double p[3] = {(c & 1) ? hi_mm[0] : lo_mm[0], (c & 2) ? hi_mm[1] : lo_mm[1],
                         (c & 4) ? hi_mm[2] : lo_mm[2]};
    double idx[3];
    inv.Apply(p, idx);  // voxel index, centre of voxel i at i
    for (int a = 0; a < 3; ++a) {
      const double f = (idx[a] + 0.5) / double(info.dims[a]);  // fraction of the voxel box
      lo[a] = std::fmin(lo[a], f);
      hi[a] = std::fmax(hi[a], f);
    }
  }
  for (int a = 0; a < 3; ++a) {
    v->clip_lo[a] = std::fmax(0.0, lo[a]);
    v->clip_hi[a] = std::fmin(1.0, hi[a]);
  }
  return Status::Ok();
}

Status SetPatientClipPlane(const double normal[3], double offset_mm, ViewParams* v) {
  bool finite = std::isfinite(offset_mm);
  double n2 = 0;
  for (int a = 0; a < 3; ++a) {
    finite = finite && std::isfinite(normal[a]);
    n2 += normal[a] * normal[a];
  }
  if (!finite || !(n2 > 1e-24))
    return Status::Error("clip plane needs a finite non-zero normal and a finite offset");
  v->clip_plane = true;
  for (int a = 0; a < 3; ++a) v->clip_normal[a] = normal[a];
  v->clip_offset = -offset_mm;  // n.p >= offset  <=>  n.p + (-offset) >= 0
  return Status::Ok();
}

Status SetNearFar(double near_mm, double far_mm, Camera* cam) {
  if (!std::isfinite(near_mm) || !std::isfinite(far_mm) || near_mm < 0 || far_mm < 0)
    return Status::Error("near and far planes must be finite and >= 0 mm (0: none)");
  if (far_mm > 0 && far_mm <= near_mm)
    return Status::Error("the far plane must lie beyond the near plane");
  cam->near_mm = near_mm;
  cam->far_mm = far_mm;
  return Status::Ok();
}

double EyeToRayStart(const RenderParams& p, uint32_t x, uint32_t y) {
  if (!(p.eye_shift_mm > 0)) return 0;
  if (p.ortho_half_height > 0) return p.eye_shift_mm;
  // The pixel's direction as GenerateRay makes it, in double.
  const double aspect = double(p.width) / double(p.height);
  const double tx = (2.0 * (x + 0.5) / p.width - 1.0) * p.tan_half_fov * aspect;
  const double ty = (1.0 - 2.0 * (y + 0.5) / p.height) * p.tan_half_fov;
  return p.eye_shift_mm * std::sqrt(1.0 + tx * tx + ty * ty);
}

double CameraBasis(const Camera& cam, double f[3], double r[3], double up[3]) {
  for (int i = 0; i < 3; ++i) f[i] = cam.center[i] - cam.eye[i];
  const double fl = std::sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]);
  for (int i = 0; i < 3; ++i) f[i] /= fl;
  r[0] = f[1] * cam.up[2] - f[2] * cam.up[1];
  r[1] = f[2] * cam.up[0] - f[0] * cam.up[2];
  r[2] = f[0] * cam.up[1] - f[1] * cam.up[0];
  const double rl = std::sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
  for (int i = 0; i < 3; ++i) r[i] /= rl;
  up[0] = r[1] * f[2] - r[2] * f[1];
  up[1] = r[2] * f[0] - r[0] * f[2];
  up[2] = r[0] * f[1] - r[1] * f[0];
  return fl;
}

RenderParams Renderer::BuildParams(const ViewParams& v) const {
  const VolumeInfo& info = source_->info();
  const PyramidGeometry& pyr = source_->pyramid();
  RenderParams p;
  std::memset(&p, 0, sizeof p);
  p.width = v.width;
  p.height = v.height;
  double f[3], up[3], r[3];
  const double fl = CameraBasis(v.camera, f, r, up);
  // An eye farther than eight radii of the volume's bounding sphere is moved up to four to six
  // radii along forward (in double): in float, the ray origins of an eye 1e6 mm away carry 0.06
  // mm of rounding into every sample position, and 60 mm at 1e9 mm. An orthographic view is
  // the same from anywhere on its line of sight. A perspective ray starts instead where it
  // crosses the plane through the moved eye perpendicular to forward (GenerateRay), its
  // direction the one from the camera's eye, so it is the same ray; only its first
  // eye_shift_mm * |d| (d: the direction with a forward component of 1) is not marched, where
  // nothing of the volume lies. The distances measured from the eye (near, far, the slice)
  // shift by eye_shift_mm, the planes being perpendicular to forward too; the footprint (LodLevel)
  // and the depths add the ray's own part. Nearer eyes stay where they are (their images bit
  // for bit as before), and the shift is a whole multiple of a power of two at least the
  // radius, so an eye whose coordinates are short binary numbers keeps them.
  double eye[3] = {v.camera.eye[0], v.camera.eye[1], v.camera.eye[2]};
  double shift = 0;
  {
    double c[3], rad;
    VolumeBounds(info, c, &rad);
    rad = std::max(rad, 1e-3);
    double along = 0;
    for (int i = 0; i < 3; ++i) along += (c[i] - eye[i]) * f[i];
    if (along > 8 * rad) {
      const double q = std::exp2(std::ceil(std::log2(rad)));
      shift = std::floor((along - 4 * rad) / q) * q;
      for (int i = 0; i < 3; ++i) eye[i] += shift * f[i];
    }
  }
  const double tan_half_fov = std::tan(v.camera.fov_deg * M_PI / 360.0);
  p.eye_shift_mm = shift;
  p.eye = ToVec(eye);
  p.forward = ToVec(f);
  p.right = ToVec(r);
  p.up = ToVec(up);
  p.tan_half_fov = float(tan_half_fov);
  if (!v.camera.ortho && shift > 0) {
    p.start_shift_mm = float(shift);
    p.start_half_height = float(shift * tan_half_fov);
  }
  if (v.camera.ortho) {
    double h = v.camera.ortho_height;
    if (h <= 0) {
      double c[3], rad;
      VolumeBounds(info, c, &rad);
      h = 2.1 * rad;
    }
    p.ortho_half_height = float(h / 2);
  }
  // World -> level-0 continuous voxel coordinates: inverse patient matrix, plus 0.5.
  Mat4d m;
  std::memcpy(m.m, info.patient_matrix, sizeof m.m);
  Mat4d inv;
  if (!m.InverseAffine(&inv)) inv = Mat4d::Identity();
  for (int i = 0; i < 3; ++i) inv.m[i * 4 + 3] += 0.5;
  p.world_to_voxel = inv.ToAffine();
  p.dims = V3(float(info.dims[0]), float(info.dims[1]), float(info.dims[2]));
  p.num_levels = pyr.num_levels;
  p.brick_size = pyr.brick_size;
  p.apron = pyr.apron;
  p.root_size = float(pyr.brick_size) * float(1u << (pyr.num_levels - 1));
  p.min_spacing = float(std::min({info.Spacing(0), info.Spacing(1), info.Spacing(2)}));
  p.step_factor = float(v.step_factor);
  p.lod_scale = float(1.0 / std::max(1e-3, v.quality));
  switch (info.dtype) {
    case DType::kUInt8: p.value_scale = 255.0f; break;
    case DType::kInt16: p.value_scale = 32767.0f; break;
    case DType::kUInt16: p.value_scale = 65535.0f; break;
    case DType::kFloat32: p.value_scale = 1.0f; break;
  }
  p.mode = StoredMode(v.mode, info.rescale_slope);
  p.slab_mode = StoredSlabMode(v.slab_mode, info.rescale_slope);
  double wc = v.window_center, ww = v.window_width;
  if (!v.has_window) {
    if (info.has_window) {
      wc = info.window_center * info.rescale_slope + info.rescale_intercept;
      ww = info.window_width * std::fabs(info.rescale_slope);
    } else {
      const double lo = info.value_min * info.rescale_slope + info.rescale_intercept;
      const double hi = info.value_max * info.rescale_slope + info.rescale_intercept;
      wc = 0.5 * (lo + hi);
      ww = std::max(1e-6, std::fabs(hi - lo));
    }
  }
  // In stored units; window_hi < window_lo where the rescale slope is negative (the grey ramp
  // runs the other way there, and Window's division follows).
  const double wlo = ToStored(wc - ww / 2), whi = ToStored(wc + ww / 2);
  p.window_lo = float(wlo);
  p.window_hi = float(whi);
  if (!(p.window_lo != p.window_hi)) {
    // Narrower than float resolution (a constant volume's automatic window): widen it around its
    // centre, so Window gives the centre grey rather than 0 / 0.
    const float c = float(0.5 * (wlo + whi)), e = std::max(1e-6f, std::fabs(c) * 1e-6f);
    p.window_lo = whi < wlo ? c + e : c - e;
    p.window_hi = whi < wlo ? c - e : c + e;
  }
  p.iso_value = float(ToStored(v.iso_value));
  p.iso_color = V3(v.iso_color[0], v.iso_color[1], v.iso_color[2]);
  p.shading = v.shading ? 1 : 0;
  p.slab_half_mm = float(v.slab_mm / 2);
  p.slice_t = float(fl - shift);
  p.depth_alpha = v.depth_alpha;
  p.clip_lo = V3(float(v.clip_lo[0] * info.dims[0]), float(v.clip_lo[1] * info.dims[1]),
                 float(v.clip_lo[2] * info.dims[2]));
  p.clip_hi = V3(float(v.clip_hi[0] * info.dims[0]), float(v.clip_hi[1] * info.dims[1]),
                 float(v.clip_hi[2] * info.dims[2]));
  // World plane n.w + d to voxel space: w = M (c - 0.5), so n.M c + (d - n.M 0.5).
  auto to_voxel_plane = [&](const double n[3], double d, Vec3* nv_out, float* d_out) {
    double nv[3] = {0, 0, 0};
    for (int c = 0; c < 3; ++c)
      for (int rr = 0; rr < 3; ++rr) nv[c] += n[rr] * info.patient_matrix[rr * 4 + c];
    for (int rr = 0; rr < 3; ++rr) d += n[rr] * info.patient_matrix[rr * 4 + 3];
    for (int c = 0; c < 3; ++c) d -= nv[c] * 0.5;
    *nv_out = V3(float(nv[0]), float(nv[1]), float(nv[2]));
    *d_out = float(d);
  };
  if (v.clip_plane) {
    to_voxel_plane(v.clip_normal, v.clip_offset, &p.clip_n, &p.clip_d);
    p.clip_plane_on = 1;
  }
  // Distance in front of the eye: f.(w - eye).
  to_voxel_plane(f, -(f[0] * eye[0] + f[1] * eye[1] + f[2] * eye[2]), &p.view_n, &p.view_d);
  // A near plane behind the moved eye cuts nothing (0: none); a far plane there cuts everything
  // (0 keeps nothing in front of the eye, the volume included).
  p.near_mm = v.camera.near_mm > 0 ? float(std::max(0.0, v.camera.near_mm - shift)) : 0.0f;
  p.far_mm = v.camera.far_mm > 0 ? float(std::max(0.0, v.camera.far_mm - shift)) : kInf;
  p.frame = frame_;
  return p;
}

Status Renderer::RenderOnly(const ViewParams& view, Image* out, FrameStats* st) {
  // frame_ is the next frame's stamp; a frame of the same moment takes the last one's again.
  const bool same = view.same_stamp && frame_ > 1;
  if (same) --frame_;
  Status s = RenderOnlyStamped(view, out, st);
  if (!s.ok() && same) ++frame_;  // a frame that failed did not advance it
  return s;
}

Status Renderer::RenderOnlyStamped(const ViewParams& view, Image* out, FrameStats* st) {
  GVX_RETURN_IF_ERROR(CheckView(view));
  if (view.mode == RenderMode::kIso && source_->info().rescale_slope < 0)
    return Status::Error("iso surfaces of a volume with a negative rescale slope are not supported");
  *st = FrameStats{};
  st->frame = frame_;
  const BrickVariant want = VariantFor(view);
  if (want != variant_)
    SwitchVariant(want);
  else if (root_pending_)
    ReplaceRootBrick();  // its copy may have come with the last batch
  st->variant = variant_;
  st->tiles_live = tiles_live_;
  // Re-tabulate the transfer function only when it changes. The key holds every number exactly
  // (%a): std::to_string's 6 decimals made a point moved by less than 1e-6 the same key, and on
  // a volume of small modality values (slope 1e-9) the new ramp was drawn with the old table.
  std::string key = view.tf.name + "/" + std::to_string(view.tf.points.size());
  for (const TfPoint& q : view.tf.points) {
    char buf[160];
    std::snprintf(buf, sizeof buf, "/%a,%a,%a,%a,%a", q.value, double(q.r), double(q.g),
                  double(q.b), double(q.a));
    key += buf;
  }
  if (key != tf_key_) {
    tf_table_ = Tabulate(view.tf, source_->info());
    backend_->SetTransferFunction(tf_table_);
    tf_key_ = key;
  }
  out->width = view.width;
  out->height = view.height;
  const size_t px = size_t(view.width) * view.height;
  const bool in_backend = view.image_to_host && view.image_in_backend;
  if (in_backend) out->rgba.clear();
  else out->rgba.resize(px);
  if (view.want_depth) out->depth.resize(px);
  else out->depth.clear();
  if (view.want_value) out->value.resize(px);
  else out->value.clear();
  host_image_ = nullptr;
  uint32_t* rgba = nullptr;
  if (in_backend) {
    rgba = backend_->HostImageBuffer(px);
    if (!rgba) return Status::Error("no host buffer for a " + std::to_string(view.width) + "x" +
                                    std::to_string(view.height) + " image");
  } else if (view.image_to_host) {
    rgba = out->rgba.data();
  }
  RenderParams p = BuildParams(view);
  // What the host needs of this view to answer its requests (refine_to_target, skip_invisible).
  last_params_ = p;
  have_params_ = true;
  eye_voxel_ = p.world_to_voxel.Point(p.eye);
  {
    const Vec3 cols[3] = {p.world_to_voxel.Vector(p.right), p.world_to_voxel.Vector(p.up),
                          p.world_to_voxel.Vector(p.forward)};
    Mat4d basis = Mat4d::Identity();  // columns: right, up, forward in voxel units
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) basis.m[4 * r + c] = Comp(cols[c], r);
    // Singular (never for a camera basis): all zeros, so every cell counts as in view.
    if (!basis.InverseAffine(&frustum_inv_)) frustum_inv_ = Mat4d{};
  }
  const std::string mask_key =
      opt_.skip_invisible && view.mode == RenderMode::kDvr ? "dvr/" + tf_key_ : std::string();
  if (mask_key != mask_key_) {
    UnmaskAll();  // before this frame renders: masks belong to one transfer function
    mask_key_ = mask_key;
  }
  GVX_RETURN_IF_ERROR(backend_->Render(p, rgba,
                                       view.want_depth ? out->depth.data() : nullptr,
                                       view.want_value ? out->value.data() : nullptr,
                                       &st->render_ms));
  if (in_backend) host_image_ = rgba;
  if (view.want_depth && p.eye_shift_mm > 0)
    for (uint32_t y = 0; y < view.height; ++y)
      for (uint32_t x = 0; x < view.width; ++x) {
        float& d = out->depth[size_t(y) * view.width + x];
        if (d < kInf) d = float(double(d) + EyeToRayStart(p, x, y));
      }
  st->abandoned = backend_->Abandoned();
  // The LRU and miss list advance for an abandoned frame as for any other: what its rays did
  // use and ask for is right, only the rest of the image is missing.
  EndFrameResult r = backend_->EndFrame(frame_, misses_.data());
  st->lru_ms = r.lru_ms;
  // A root brick of another variant was sampled: not converged until it is replaced.
  st->misses = r.miss_count + (root_pending_ ? 1 : 0);
  st->miss_list_bytes = uint32_t(std::min(r.miss_count, cfg_.max_misses) * 4 + 8);
  miss_count_ = r.miss_count;
  n_unused_ = r.n_unused;
  ++frame_;
  return Status::Ok();
}

std::vector<std::pair<uint32_t, BrickKey>> Renderer::TakeRequests(uint32_t limit,
                                                                 FrameStats* st) {
  std::vector<std::pair<uint32_t, BrickKey>> out;
  ++write_batch_;
  write_idx_.clear();
  write_nodes_.clear();
  reclaim_scans_ = 0;
  tile_misses_ = 0;
  const uint64_t freed_before = tiles_freed_;
  const uint32_t listed = std::min(miss_count_, cfg_.max_misses);
  // The tiles the rays asked from (and their ancestors) are in use: none is evicted while this
  // list is answered, so every listed node stays the node the ray meant.
  for (uint32_t i = 0; i < listed; ++i) {
    const uint32_t node = misses_[i] & ~kMissRefineBit;
    if (node != 0 && node < cfg_.node_capacity) Touch(TileOf(node));
  }
  const bool direct = opt_.refine_to_target && have_params_;
  const uint32_t top = source_->pyramid().num_levels - 1;
  // The root's brick from its host copy (variants only): after a switch that found no free
  // slot, or when the root lost its slot to the LRU (see ReplaceRootBrick).
  bool root_served = false;
  if (variants_ > 1 && !root_brick_[uint32_t(variant_)].empty()) {
    bool asked = root_pending_;
    for (uint32_t i = 0; i < listed && !asked; ++i) asked = misses_[i] == MissWord(0, kNeedBrick);
    root_served = asked && ReplaceRootBrick();
  }
  limit = std::min({limit, n_unused_, cfg_.max_uploads});
  const size_t masked_before = masked_.size();
  for (uint32_t i = 0; i < listed; ++i) {
    const uint32_t word = misses_[i];
    const uint32_t node = word & ~kMissRefineBit;
    if (root_served && word == MissWord(0, kNeedBrick)) continue;
    if (is_masked_[node]) continue;  // written solid earlier in this batch
    if (!InActiveTree(node)) continue;  // (the frame's rays reach no other tree)
    if (Invisible(node)) {
      Mask(node);
      continue;
    }
    if (word & kMissRefineBit) {
      // The ray wants finer data than this node: always refine it, then (direct descent) its
      // subtree down to what the view can ask for.
      if (!RefineNode(node).ok()) { ++st->deferred; continue; }
      ++st->refined;
      if (direct)
        for (uint32_t c = 0; c < 8; ++c) st->refined += RefineToTarget(child_[node] + c);
      continue;
    }
    if (direct && child_[node] == kNoChild) {
      st->refined += RefineToTarget(node);
      // Every sample in the cell wants finer data and the node is refined now: its brick would
      // only be a fallback, so the next frame's rays ask for the finer bricks instead.
      int finest, coarsest;
      WantedLevels(keys_[node], &finest, &coarsest);
      if (child_[node] != kNoChild && coarsest < int(keys_[node].level) &&
          keys_[node].level < top) {
        ++st->passed_over;
        continue;
      }
    }
    if (in_flight_.count(node)) continue;
    auto f = failed_.find(node);
    if (f != failed_.end() && f->second > frame_) { ++st->deferred; continue; }
    if (out.size() >= limit) { ++st->deferred; continue; }
    in_flight_[node] = frame_;
    out.emplace_back(node, keys_[node]);
    if (node == 0) root_fetch_variant_ = int(variant_);
  }
  // The root's brick of this variant, when the switch could not replace it at once.
  if (root_pending_ && !in_flight_.count(0)) {
    auto f = failed_.find(0);
    if ((f != failed_.end() && f->second > frame_) || out.size() >= limit) {
      ++st->deferred;
    } else {
      in_flight_[0] = frame_;
      out.emplace_back(0, keys_[0]);
      root_fetch_variant_ = int(variant_);
    }
  }
  st->deferred += miss_count_ - listed;
  // No tile for some refinements and none evictable: the node tiles are held by bricks the
  // views no longer use (a brick pool larger than the node pool covers). Make the LRU take back
  // its oldest unused slots, a tile's worth per failed refinement (never the slots this batch's
  // own bricks need), so that their tiles can go at the next request.
  if (tile_misses_ > 0 && n_unused_ > out.size())
    st->flushed = FlushLru(std::min<uint64_t>(n_unused_ - out.size(), 64ull * tile_misses_));
  st->masked += uint32_t(std::max(masked_.size(), masked_before) - masked_before);
  st->tiles_freed += uint32_t(tiles_freed_ - freed_before);
  st->tiles_live = tiles_live_;
  if (!write_idx_.empty()) backend_->WriteNodes(write_idx_, write_nodes_);
  return out;
}

Status Renderer::Deliver(const std::vector<uint32_t>& nodes, const uint8_t* bricks,
                         const std::vector<bool>& ok, FrameStats* st) {
  const size_t bb = brick_bytes();
  std::vector<uint32_t> up_nodes;
  std::vector<size_t> up_from;  // position of each uploaded brick in `bricks`
  bool root_up = false;
  for (size_t i = 0; i < nodes.size(); ++i) {
    const uint32_t node = nodes[i];
    in_flight_.erase(node);
    // A root brick is kept on the host (variants); one asked for under another variant (the
    // view changed while it was fetched) is of the wrong pyramid for the root now: kept, not
    // uploaded, not failed. Any other node's brick is right for its node whatever the current
    // variant, and is uploaded: a node of another variant's tree is not reached now, but its
    // view (another session on this volume, or the one that just changed mode) may come back
    // the next frame.
    if (node == 0 && variants_ > 1 && ok[i] && root_fetch_variant_ >= 0)
      root_brick_[uint32_t(root_fetch_variant_)].assign(bricks + i * bb, bricks + (i + 1) * bb);
    if (node == 0 && root_fetch_variant_ != int(variant_)) continue;
    if (!ok[i]) {
      failed_[node] = frame_ + 8;  // retry later; coarser data meanwhile
      ++st->failed;
      continue;
    }
    failed_.erase(node);
    // Never more than the slots the last frame left unused: a brick used by that frame must
    // not be evicted. What does not fit is asked for again by a later frame.
    if (up_nodes.size() >= n_unused_) {
      ++st->deferred;
      continue;
    }
    up_nodes.push_back(node);
    up_from.push_back(i);
    root_up = root_up || node == 0;
  }
  if (up_nodes.empty()) return Status::Ok();
  // In place when the uploads are the first bricks of the batch in order, else packed.
  const uint8_t* src = bricks;
  std::vector<uint8_t> packed;
  if (up_from.back() + 1 != up_from.size()) {
    packed.resize(up_from.size() * bb);
    for (size_t j = 0; j < up_from.size(); ++j)
      std::memcpy(packed.data() + j * bb, bricks + up_from[j] * bb, bb);
    src = packed.data();
  }
  double ms = 0;
  GVX_RETURN_IF_ERROR(UploadBricks(src, up_nodes.data(), uint32_t(up_nodes.size()), &ms));
  if (root_up) {
    root_variant_ = int(variant_);
    root_pending_ = false;
  }
  st->upload_ms += ms;
  st->uploaded += uint32_t(up_nodes.size());
  st->bytes_uploaded += up_nodes.size() * bb;
  resident_ = std::min<uint32_t>(cfg_.slot_count, resident_ + uint32_t(up_nodes.size()));
  // n_unused_ shrinks by what we used, so a second Deliver before the next frame stays safe.
  n_unused_ -= std::min<uint32_t>(n_unused_, uint32_t(up_nodes.size()));
  return Status::Ok();
}

Status Renderer::RenderFrame(const ViewParams& view, Image* out, FrameStats* st) {
  GVX_RETURN_IF_ERROR(RenderOnly(view, out, st));
  auto req = TakeRequests(cfg_.max_uploads, st);
  if (!req.empty()) {
    std::vector<BrickKey> keys;
    std::vector<uint32_t> nodes;
    for (auto& r : req) {
      nodes.push_back(r.first);
      keys.push_back(r.second);
    }
    // Straight into the back end's (pinned) upload staging where it has one, so the bricks
    // are copied once; else into a buffer kept between frames (a fresh one of up to
    // max_uploads bricks would be zeroed and page-faulted every time).
    const size_t need = keys.size() * brick_bytes();
    size_t staging_bytes = 0;
    uint8_t* dst = backend_->StagingBuffer(&staging_bytes);
    if (!dst || staging_bytes < need) {
      if (fetch_buf_.size() < need) fetch_buf_.resize(need);
      dst = fetch_buf_.data();
    }
    std::vector<bool> ok;
    auto t0 = std::chrono::steady_clock::now();
    Status s = source_->Fetch(keys, dst, &ok);
    st->fetch_ms = Ms(t0);
    st->source_ok = s.ok();
    GVX_RETURN_IF_ERROR(Deliver(nodes, dst, ok, st));
  }
  st->cache_fill = double(resident_) / cfg_.slot_count;
  st->converged = st->misses == 0 && !st->abandoned;
  return Status::Ok();
}

Status Renderer::RenderConverged(const ViewParams& view, Image* out, FrameStats* st,
                                 int max_frames) {
  if (max_frames < 1) return Status::Error("RenderConverged needs at least one frame");
  int frames = 0;
  // Stream the working set with sparse rays first: a quarter-size image whose LOD matches the
  // full size asks for nearly the same bricks at a sixteenth of the rays; full-size frames then
  // fetch what the sparse rays missed. At most half the frames (a cache too small to converge
  // still ends on full-size frames, coarser where its bricks do not fit).
  if (uint64_t(view.width) * view.height > 256u * 256u) {
    ViewParams coarse = view;
    coarse.width = std::max(1u, view.width / 4);
    coarse.height = std::max(1u, view.height / 4);
    coarse.quality = view.quality * 4;
    coarse.want_depth = false;
    coarse.want_value = false;
    Image tmp;
    while (frames < max_frames / 2) {
      GVX_RETURN_IF_ERROR(RenderFrame(coarse, &tmp, st));
      ++frames;
      if (st->converged) break;
    }
  }
  while (frames < max_frames) {
    GVX_RETURN_IF_ERROR(RenderFrame(view, out, st));
    ++frames;
    if (st->converged) break;
  }
  st->frames_rendered = uint32_t(frames);
  return Status::Ok();
}

}  // namespace gvx
