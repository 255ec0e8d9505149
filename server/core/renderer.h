// Renderer: the host side of the GigaVoxels loop on one volume. Each frame it renders with the
// back end, reads the compact miss list, creates node tiles where refinement was requested,
// fetches the missing bricks from the BrickSource and uploads them in one batch into the LRU
// head. Repeating until a frame has no misses gives the converged image. Both pools' sizes come
// from a memory budget (cache_gb), never from the data size: when the node pool is full, cold
// node tiles without bricks are evicted (renderer.cc, AllocTile; server/core/README.md).
//
// Brick residency, per node (see server/core/README.md):
//   absent -> requested (miss list) -> fetching (in flight) -> resident (slot) -> evicted
//   (slot reused by the LRU; the node falls back to its nearest resident ancestor).
//
// Variants (stores with max/min pyramids, brick_format.h): MIP and slab MIP sample the max
// pyramid, MinIP and slab MinIP the min pyramid, every other mode the mean. Each variant has a
// tree of its own for levels >= 1 (its own nodes, bricks and ranges, so the range tests stay
// right); level-0 tiles are shared. A change of variant rewrites the root to point at the new
// variant's tree and replaces the root's brick: the rays then reach only nodes of the wanted
// variant, which ask for their bricks; the other trees' bricks are no longer reached, so their
// slots are unused and the LRU hands them out first (they are used again if the variant comes
// back while they are still resident). Host-side only: no back-end call beyond WriteNodes,
// Upload and the source's Fetch.
//
// Thread-safety: one thread drives a Renderer. The BrickSource may be shared.
#pragma once

#include <atomic>
#include <cstdint>
#include <memory>
#include <string>
#include <unordered_map>
#include <vector>

#include "brickstore/core/status.h"
#include "server/core/backend.h"
#include "server/core/brick_source.h"
#include "server/core/camera.h"
#include "server/core/transfer_function.h"

namespace gvx {

// The most --cache-gb the tools take (gvx-render's budget over all its volumes, gvx-snap's for
// one): 4 TiB of brick pool is beyond any machine they run on, so a larger value is a typo
// (40000 for 4.0000) to refuse, not a budget. Renderer::Create itself takes any finite one.
constexpr double kMaxCacheGb = 4096;

struct RendererOptions {
  double cache_gb = 1.0;            // brick pool budget (GiB, finite > 0; capped at 2^63 bytes)
  std::string device = "auto";      // auto | cuda | cpu
  uint32_t max_uploads_per_frame = 2048;
  uint32_t max_misses = 16382;      // list + its two counters: at most 64 KiB to the host
  // Descent. true: when a ray asks for a node's children or brick, the host refines the node's
  // subtree down to the finest level the view's footprint can ask for there (inside the
  // frustum, visible parts only), so the next frame's rays reach their target level at once
  // and ask for the target bricks only (bricks of levels every ray passes through are not
  // fetched; the root is). A jump then converges in ~2 frames + the upload batches instead of
  // 2 frames per level. false: one level per request (the paper's coarse-to-fine descent, with
  // every intermediate brick as a fallback).
  bool refine_to_target = true;
  // DVR: a node whose range (which bounds its whole subtree) has no opacity under the current
  // transfer function is written to the node pool as solid (rays skip it, as they would, but
  // no longer ask for its brick or children); undone when the transfer function or mode
  // changes. The image is unchanged; bricks of invisible tissue are never fetched.
  bool skip_invisible = true;
  // MIP/MinIP and their slabs sample the store's max/min pyramids where it has them (false, or
  // a version-1 store: the mean, where a thin bright or dark structure fades at coarse levels).
  bool extremes = true;
  // Node pool size in nodes (0: from the budget, see Renderer::Create; tests force small pools).
  // Rounded down to the root plus whole tiles of 8, at least one tile, at most what the full
  // trees need.
  uint32_t node_capacity = 0;
};

struct ViewParams {
  Camera camera;
  uint32_t width = 512, height = 512;
  RenderMode mode = RenderMode::kDvr;
  SlabMode slab_mode = SlabMode::kMip;
  TransferFunction tf;               // DVR
  bool has_window = false;           // MIP/MinIP/slice window in modality units (HU)
  double window_center = 0, window_width = 0;
  double iso_value = 300;            // modality units
  float iso_color[3] = {0.95f, 0.9f, 0.82f};
  double quality = 1.0;              // LOD: larger picks finer levels
  double step_factor = 0.5;          // step = factor x voxel size of the level
  bool shading = true;
  double slab_mm = 0;                // slice mode: slab thickness (0: the plane only)
  double clip_lo[3] = {0, 0, 0}, clip_hi[3] = {1, 1, 1};  // fraction of the volume box
  bool clip_plane = false;
  double clip_normal[3] = {0, 0, 1}, clip_offset = 0;      // world: keep n.p + d >= 0
  bool want_depth = false;
  bool want_value = false;           // MIP/MinIP/slice: the pixel's value (stored units)
  float depth_alpha = 0.5f;
  bool image_to_host = true;         // false: leave the frame on the device (benchmarks)
  // With image_to_host: the RGBA stays in the back end's own host buffer (pinned on CUDA), read
  // through Renderer::host_image() until the next frame, and Image::rgba is left empty. Saves a
  // host copy of the frame (0.9 ms at 1920x1080) for a caller that copies or encodes it anyway.
  bool image_in_backend = false;
  // Another view of the same moment as the previous frame (the render node sets it for the
  // second and later sessions of a volume in one round): the frame keeps the previous frame's
  // usage stamp, so the LRU counts a brick that either frame used as used now, and the views of
  // several sessions do not evict each other's bricks. A view whose bricks do not fit beside the
  // others' renders coarser instead. Ignored by a renderer's first frame.
  bool same_stamp = false;
};

// Whether a view can be rendered: CheckCamera, an image of 1..16384 pixels a side, finite
// numbers where numbers are given (quality and step > 0, a window width > 0 where a window is
// set, slab >= 0, depth_alpha in (0, 1]); window, level, iso value and slab within 1e30, as the
// marcher takes them as floats. The renderer refuses a view that fails it.
Status CheckView(const ViewParams& v);

// Clipping given in patient space (LPS mm), as the render protocol, gvx-snap and the client give
// it; on bad input an error that says why, and the view unchanged. The box: its eight corners
// are taken to voxel coordinates and the voxel-axis box around them is kept (for an
// axis-aligned volume that is the box itself; a corner on a voxel centre puts the face through
// it), clamped to the volume.
Status SetPatientClipBox(const VolumeInfo& info, const double lo_mm[3], const double hi_mm[3],
                         ViewParams* v);
// The plane: keeps the half-space dot(normal, p) >= offset_mm.
Status SetPatientClipPlane(const double normal[3], double offset_mm, ViewParams* v);
// The camera's near and far planes (mm in front of the eye, 0: none).
Status SetNearFar(double near_mm, double far_mm, Camera* cam);

// The camera's basis in patient mm, in double: unit forward (eye to center), right (forward x
// up, normalised) and the true up (right x forward); returns |center - eye|. BuildParams and
// the reference renderer both take a view's basis from here.
double CameraBasis(const Camera& cam, double forward[3], double right[3], double up[3]);

// mm from the camera's own eye to where pixel (x, y)'s ray starts, in double: 0 for an eye that
// BuildParams left in place, eye_shift_mm for an orthographic one it moved, eye_shift_mm * |d|
// for a perspective one (d: the pixel's direction with a forward component of 1). The marcher's
// depths count from the ray's start; the host adds this to them.
double EyeToRayStart(const RenderParams& p, uint32_t x, uint32_t y);

struct Image {
  uint32_t width = 0, height = 0;
  std::vector<uint32_t> rgba;  // RGBA8 packed (R in the low byte), row 0 at the top
  std::vector<float> depth;    // mm from the eye, +inf where nothing (when requested)
  std::vector<float> value;    // MIP/MinIP/slice value, stored units, 0 where nothing (when requested)
};

struct FrameStats {
  uint32_t frame = 0;
  bool converged = false;
  uint32_t misses = 0;          // requests this frame (refine + brick)
  uint32_t miss_list_bytes = 0; // bytes of the miss list that crossed to the host
  uint32_t refined = 0;         // node tiles created
  uint32_t uploaded = 0;        // bricks uploaded
  uint32_t failed = 0;          // bricks the source could not deliver
  uint32_t deferred = 0;        // requests left for later frames (batch or LRU limit)
  uint32_t masked = 0;          // invisible nodes written as solid (skip_invisible), new ones
  uint32_t passed_over = 0;     // brick requests not fetched: every ray wants finer there
  double render_ms = 0, lru_ms = 0, fetch_ms = 0, upload_ms = 0;
  uint64_t bytes_uploaded = 0;
  double cache_fill = 0;        // resident slots / slots
  bool source_ok = true;        // false while the brick source fails
  uint32_t frames_rendered = 0; // RenderConverged: frames it took (sparse ones included)
  BrickVariant variant = BrickVariant::kMean;  // the pyramid this frame sampled
  uint32_t tiles_live = 0;                     // node tiles in use after this frame's requests
  uint32_t tiles_freed = 0;                    // node tiles evicted by this frame's requests
  uint32_t flushed = 0;                        // LRU slots emptied to free node tiles (FlushLru)
  bool abandoned = false;  // RenderOnly stopped early on the abandon flag (SetAbandonFlag)
};

class Renderer {
 public:
  static Status Create(BrickSource* source, const RendererOptions& opt,
                       std::unique_ptr<Renderer>* out);

  // One frame plus one streaming step (synchronous fetch).
  Status RenderFrame(const ViewParams& view, Image* out, FrameStats* stats);
  // Frames until one has no misses (or max_frames); the last frame's stats. Large images first
  // stream their working set with quarter-size frames of the same level of detail.
  Status RenderConverged(const ViewParams& view, Image* out, FrameStats* stats,
                         int max_frames = 400);

  // Split of RenderFrame for callers that fetch asynchronously (the render service):
  Status RenderOnly(const ViewParams& view, Image* out, FrameStats* stats);
  // A flag another thread may set to make the RenderOnly in progress stop early (a newer view
  // has come); the frame then has stats->abandoned set, its image is incomplete and must not be
  // shown, and it never counts as converged. Its requests are still valid. The CPU back end
  // honours it; on CUDA a frame always completes. Null: none. The flag must outlive the calls.
  void SetAbandonFlag(const std::atomic<bool>* flag) { backend_->SetAbandonFlag(flag); }
  // Brick requests of the last frame that are neither resident nor in flight, at most
  // `limit`, marked in flight. Refinement requests are applied here.
  std::vector<std::pair<uint32_t, BrickKey>> TakeRequests(uint32_t limit, FrameStats* stats);
  // Uploads fetched bricks (ok[i] false: give up on that node for a while).
  Status Deliver(const std::vector<uint32_t>& nodes, const uint8_t* bricks,
                 const std::vector<bool>& ok, FrameStats* stats);

  std::string device_name() const { return backend_->name(); }
  // The pyramid a view samples: max for MIP and slab MIP, min for MinIP and slab MinIP, the
  // mean otherwise, and always the mean where the source has no extremes (or opt.extremes off).
  BrickVariant VariantFor(const ViewParams& view) const;
  BrickVariant variant() const { return variant_; }  // the last frame's
  const PoolConfig& pool_config() const { return cfg_; }
  // The last frame's RGBA (width x height of that view) where it was rendered with
  // image_in_backend; null otherwise. Valid until the next frame.
  const uint32_t* host_image() const { return host_image_; }
  BrickSource* source() const { return source_; }
  size_t brick_bytes() const { return source_->brick_bytes(); }
  uint32_t frame() const { return frame_; }
  // Converts a modality value (HU) to stored units.
  double ToStored(double modality) const;
  // Builds the device-independent render parameters (no pool pointers).
  RenderParams BuildParams(const ViewParams& view) const;
  Backend* backend() { return backend_.get(); }
  // Node tiles (of 8 nodes, the root not counted): in use now, the most the pool holds, and
  // evicted since Create.
  uint32_t tiles_live() const { return tiles_live_; }
  uint32_t tile_capacity() const { return (cfg_.node_capacity - 1) / 8; }  // (the root apart)
  uint64_t tiles_freed() const { return tiles_freed_; }
  // Nodes whose last fetch failed (the source could not deliver their bricks; retried every 8
  // frames, coarser data meanwhile): a view that does not converge while some are failing waits
  // on the source, not on the cache.
  uint32_t failing_bricks() const { return uint32_t(failed_.size()); }

 private:
  Status RenderOnlyStamped(const ViewParams& view, Image* out, FrameStats* stats);
  Renderer() = default;
  // Node writes are collected per TakeRequests call and sent in one WriteNodes; a node written
  // twice in one batch keeps its last value (the device applies a batch in no set order).
  void Put(uint32_t node, const Node& n);
  Status RefineNode(uint32_t node);
  // refine_to_target: refines the subtree below `node` where the last frame's view can ask for
  // finer data (frustum, footprint, visibility); returns the tiles created.
  uint32_t RefineToTarget(uint32_t node);
  Node MakeNode(const BrickKey& key) const;
  // From the last frame's camera: the finest and coarsest level any sample in the node's cell
  // can want (bounds on the eye distance), and whether the cell meets the view frustum.
  void WantedLevels(const BrickKey& key, int* finest, int* coarsest) const;
  bool InFrustum(const BrickKey& key) const;
  // Whether the cell keeps any point inside the last frame's clip box, clip plane, near/far
  // slab and, for an MPR, its plane or slab (the rays sample nothing outside them).
  bool InClip(const BrickKey& key) const;
  bool Invisible(uint32_t node) const;  // skip_invisible, DVR: no opacity in the node's range
  void Mask(uint32_t node);
  void UnmaskAll();
  // Points the root at variant v's tree and gives it v's brick: from its host copy now when a
  // slot is free, else through the next TakeRequests (rendering never waits on the source).
  void SwitchVariant(BrickVariant v);
  // Uploads the current variant's root brick from its host copy into the root now. False
  // without a free slot or a copy.
  bool ReplaceRootBrick();
  // Whether the rays of the current variant can reach `node` (level 0 is every tree's).
  bool InActiveTree(uint32_t node) const {
    return keys_[node].level == 0 || keys_[node].variant == variant_;
  }
  // Node tiles. Tile t holds nodes 1 + 8t .. 8 + 8t (node 0 is the root).
  static uint32_t TileOf(uint32_t node) { return (node - 1) / 8; }
  // A tile for RefineNode: a never-used one, else a free one, else an evicted one (Reclaim);
  // kNoChild when none can be had.
  uint32_t AllocTile();
  // Marks a tile (and its ancestors in the current tree) as used in this frame.
  void Touch(uint32_t tile);
  // Whether tile t may be evicted now: all 8 nodes hold no brick, none has a tile of its own
  // (but a shared level-0 tile that another tree keeps),
  // is in flight or has a write pending in this batch; not touched in this frame; not a
  // root's tile.
  bool Evictable(uint32_t tile) const;
  // Whether level-1 node n's child tile (a shared level-0 tile) has a parent in another tree,
  // so that n's tile may go without orphaning it.
  bool SharedElsewhere(uint32_t n) const;
  // Evicts the oldest evictable tiles into free_tiles_ (at most `want`); returns how many.
  uint32_t Reclaim(uint32_t want);
  void FreeTile(uint32_t tile);
  // The first m entries of evicted_ (from Upload or Release) lose has_brick_.
  void ForgetEvicted(uint32_t m);
  // Upload with the host's residency mirror kept (evicted owners lose has_brick_).
  Status UploadBricks(const uint8_t* bricks, const uint32_t* nodes, uint32_t m, double* ms);
  // Empties up to `want` of the least recently used unused slots (Backend::Release); returns
  // how many.
  uint32_t FlushLru(uint32_t want);

  BrickSource* source_ = nullptr;
  RendererOptions opt_;
  PoolConfig cfg_;
  const uint32_t* host_image_ = nullptr;  // the last frame's, with image_in_backend
  std::unique_ptr<Backend> backend_;
  std::vector<BrickKey> keys_;    // per node
  std::vector<uint32_t> child_;   // host mirror of Node::child
  uint32_t next_tile_ = 1;        // next never-used node index (tiles of 8)
  // Node-tile eviction (see Renderer::Create and server/core/README.md, "Node pool").
  std::vector<uint8_t> has_brick_;    // per node: a brick uploaded and not reported evicted
  std::vector<uint32_t> evicted_;     // Upload's evicted owners (max_uploads entries)
  std::vector<uint32_t> tile_frame_;  // per tile: frame created, refined, asked or given a brick
  // Per tile and variant: the node pointing at it (kNoChild: none). A level-0 tile (shared,
  // l0_tile_) has up to one parent per variant tree; any other tile one, under its variant.
  std::vector<uint32_t> tile_parent_;
  std::vector<uint8_t> tile_live_;    // per tile: in use
  std::vector<uint32_t> free_tiles_;  // evicted tiles to reuse (tile indices, see TileOf)
  uint32_t tiles_live_ = 0;
  uint64_t tiles_freed_ = 0;
  uint32_t reclaim_batch_ = 0;      // write_batch_ in which Reclaim may scan no more
  uint32_t reclaim_scans_ = 0;      // Reclaim scans in this batch
  uint32_t tile_misses_ = 0;        // refinements without a tile in this batch
  uint32_t frame_ = 1;
  uint32_t resident_ = 0;
  std::vector<uint32_t> misses_;
  uint32_t miss_count_ = 0, n_unused_ = 0;
  std::unordered_map<uint32_t, uint32_t> in_flight_;   // node -> frame asked
  std::unordered_map<uint32_t, uint32_t> failed_;      // node -> retry after frame
  std::string tf_key_;
  TfTable tf_table_;
  RenderParams last_params_{};        // the last frame's view (host-side LOD and frustum)
  bool have_params_ = false;
  double max_spacing_ = 1;
  Mat4d frustum_inv_{};               // voxel offset from the eye -> (right, up, forward) coords
  Vec3 eye_voxel_{};
  std::vector<uint32_t> masked_;      // nodes written as solid under mask_key_
  std::vector<uint8_t> is_masked_;    // per node
  std::string mask_key_;
  std::vector<uint8_t> fetch_buf_;    // RenderFrame's fetch buffer, kept between frames
  std::vector<uint32_t> write_idx_;   // the node-write batch (see Put)
  std::vector<Node> write_nodes_;
  std::vector<uint32_t> write_pos_;   // per node: position in the batch, valid if stamped
  std::vector<uint32_t> write_stamp_;
  uint32_t write_batch_ = 1;
  // Variants.
  uint32_t variants_ = 1;                    // trees: 1, or 3 where the source has extremes
  BrickVariant variant_ = BrickVariant::kMean;
  uint32_t root_child_[kVariantsWithExtremes] = {kNoChild, kNoChild, kNoChild};  // while inactive
  std::vector<uint32_t> l0_tile_;            // per level-1 brick: its shared level-0 tile
  int root_variant_ = -1;                    // variant of the brick last uploaded to the root
  int root_fetch_variant_ = -1;              // variant of the root brick in flight
  bool root_pending_ = false;                // the root's brick is of another variant
  // Host copies of the variants' root bricks (3 bricks, kept once fetched): a switch, or the
  // root losing its slot, needs no fetch, and a root brick that arrives after its view's
  // variant is gone is kept for when that variant comes back.
  std::vector<uint8_t> root_brick_[kVariantsWithExtremes];
};

}  // namespace gvx
