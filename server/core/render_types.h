// The data the ray marcher reads and writes, as flat PODs with 32-bit indices, identical on
// the CPU and on CUDA: the node pool (an N^3-tree with N = 2 over the store's brick pyramid),
// the brick pool view (a 3D atlas of brick slots), usage stamps and request flags, and the
// per-frame render parameters. Pointers here are device pointers on CUDA, host pointers on
// the CPU; the structs are passed by value into kernels.
//
// Node pool layout (one entry per node; the 8 children of a node are consecutive, a "tile"):
//
//   index:      0        1..8            9..16 ...
//             +------+---------------+---------------+
//   nodes     | root | tile of root  | tile of a     |   Node {child, info, vmin, vmax}
//             +------+---------------+---------------+
//   brick     | slot or kNoBrick per node            |   written only by the upload step
//   request   | kNeedBrick | kNeedChildren per node  |   written by rays, cleared per frame
//
// Brick pool: on CUDA slot s sits at atlas voxel ((s % sx) * S, (s / sx % sy) * S,
// (s / (sx*sy)) * S); on the CPU its S^3 texels are contiguous at s * S^3 (sampler.h);
// S = N + 2A; `slot_stamp[s]` is the last frame whose rays sampled it.
#pragma once

#include <cstdint>

#include "server/core/hostdev.h"
#include "server/core/vec.h"

namespace gvx {

constexpr uint32_t kNoChild = 0xFFFFFFFFu;  // children not created yet (may be requested)
constexpr uint32_t kLeaf = 0xFFFFFFFEu;     // no finer data exists
constexpr uint32_t kNoBrick = 0xFFFFFFFFu;

// Node::info bits.
constexpr uint32_t kInfoLevelMask = 0x1Fu;
constexpr uint32_t kInfoOutside = 1u << 5;   // no data: outside the volume's brick grid
constexpr uint32_t kInfoConstant = 1u << 6;  // whole subtree equals vmin (== vmax)

// Request flags.
constexpr uint8_t kNeedBrick = 1;
constexpr uint8_t kNeedChildren = 2;
// Miss-list entry: node index, top bit set for a refinement (children) request.
constexpr uint32_t kMissRefineBit = 0x80000000u;

struct Node {
  uint32_t child;  // index of the first of 8 children, kNoChild or kLeaf
  uint32_t info;   // level (bits 0-4) and kInfo* flags
  float vmin;      // range of the subtree (stored units), bounds every sample beneath
  float vmax;
};
static_assert(sizeof(Node) == 16, "Node is 16 bytes");

enum class RenderMode : uint32_t { kDvr = 0, kMip = 1, kMinIp = 2, kIso = 3, kSlice = 4 };
enum class SlabMode : uint32_t { kMip = 0, kMinIp = 1, kAverage = 2 };

// Texel formats of the brick pool (same as the store's dtype values).
enum class PoolFormat : uint32_t { kU8 = 1, kI16 = 2, kU16 = 3, kF32 = 4 };

GVX_HOSTDEV GVX_INLINE uint32_t PoolFormatBytes(PoolFormat f) {
  return f == PoolFormat::kU8 ? 1u : (f == PoolFormat::kF32 ? 4u : 2u);
}

struct BrickPoolView {
  uint64_t texture;        // CUDA: cudaTextureObject_t of the atlas (filtering, clamp)
  uint64_t texture_point;  // CUDA: the same atlas, point sampled, texel values as stored
  const void* host;        // CPU: slot s's S^3 texels at s * S^3 (x fastest), no atlas
  uint32_t atlas[3];       // CUDA: atlas size in voxels
  uint32_t slots[3];       // CUDA: slot grid of the atlas
  uint32_t side;           // S = N + 2A
  PoolFormat format;
  float texel_scale;       // CUDA: 2^-TexelShift, from an atlas texel to the stored one
  uint32_t cpu_simd;       // CPU: 1 where the AVX2 spans of cpu_simd.h may be used
};

struct TransferFunctionView {
  const float* rgba;         // size entries of premultiplied-free RGBA (alpha per unit length)
  const float* alpha_sum;    // size + 1 prefix sums of alpha (empty-space test)
  uint32_t size;
  float value_lo, value_hi;  // stored value mapped to entry 0 and entry size-1
  float index_scale;         // (size - 1) / (value_hi - value_lo)
  // Opacity corrected for the step of level l (1 - (1 - a)^(step_factor * 2^l)), per entry,
  // for the levels below corr_levels (level-major); other levels correct per sample.
  const float* alpha_corr;
  uint32_t corr_levels;
};

struct RenderParams {
  // Image and camera (world = patient LPS mm).
  uint32_t width, height;
  Vec3 eye, forward, right, up;  // orthonormal basis; forward points into the scene
  float tan_half_fov;            // perspective: tan(vertical fov / 2)
  float ortho_half_height;       // orthographic when > 0 (mm)
  // World -> level-0 continuous voxel coordinates (voxel v spans [v, v+1)).
  Affine world_to_voxel;
  Vec3 dims;                     // level-0 dims (box [0, dims])
  uint32_t num_levels, brick_size, apron;
  float root_size;               // level-0 voxels covered by the root cell per axis
  float min_spacing;             // mm, smallest voxel spacing
  float step_factor;             // step = step_factor * voxel size of the level (mm)
  float lod_scale;               // footprint scale: larger picks finer levels
  float value_scale;             // normalised texel -> stored units
  // Mode.
  RenderMode mode;
  SlabMode slab_mode;
  TransferFunctionView tf;
  float window_lo, window_hi;    // stored units, for MIP/MinIP/slice
  float iso_value;               // stored units
  Vec3 iso_color;
  uint32_t shading;              // DVR/iso: Blinn-Phong with a headlight
  float slice_t;                 // slice mode: distance (mm) from the eye plane to the slice
  float slab_half_mm;            // slice mode: half thickness (0: one sample on the plane)
  float depth_alpha;             // depth written where accumulated opacity first reaches this
  // Clipping in level-0 voxel space: a box and a plane (keep points with dot(n, p) + d >= 0).
  Vec3 clip_lo, clip_hi;
  Vec3 clip_n;
  float clip_d;
  uint32_t clip_plane_on;
  // The camera's near and far planes: a point p (level-0 voxel space) lies Dot(view_n, p) +
  // view_d mm in front of the eye; drawn where that is in [near_mm, far_mm] (0 and kInf: all).
  Vec3 view_n;
  float view_d;
  float near_mm, far_mm;
  // Host only: mm from the camera's own eye to `eye` along forward. An eye far away is moved up
  // to the volume (the same rays, without the eye's float rounding); near_mm, far_mm, view_d and
  // slice_t count from the plane through the moved eye perpendicular to forward, and the host
  // adds the distance from the camera's eye to each ray's start to the depths (EyeToRayStart).
  double eye_shift_mm;
  // Perspective, eye moved (0 otherwise): the rays do not start at `eye` but where they cross
  // the plane through it perpendicular to forward, eye + start_half_height * (ndc_x * aspect *
  // right + ndc_y * up), with start_half_height = eye_shift_mm * tan_half_fov; start_shift_mm is
  // eye_shift_mm as a float. A ray whose direction, scaled to a forward component of 1, is d
  // starts start_shift_mm * |d| from the camera's own eye: its footprint grows with t plus that.
  float start_shift_mm, start_half_height;
  // Pools and streaming state.
  const float* sub_range;        // per slot, sub_k^3 (min, max) pairs of its sub-blocks
  // DVR, optional (CPU): per slot, sub_words 64-bit words, bit b set where sub-block b has
  // opacity under the current transfer function (the range test, precomputed); null: test.
  const uint64_t* sub_visible;
  uint32_t sub_words;
  uint32_t sub_k;                // sub-blocks per brick axis (1: none)
  uint32_t sub_size;             // interior voxels per sub-block axis
  const Node* nodes;
  const uint32_t* node_brick;
  uint8_t* request;
  uint32_t* slot_stamp;
  BrickPoolView pool;
  uint32_t frame;
  uint32_t max_level_used;       // (unused on device) coarsest level allowed
  // Outputs.
  uint32_t* color;               // RGBA8 packed, row-major, y = 0 at the top
  float* depth;                  // mm from the ray's start (the eye unless moved), +inf: nothing
  float* value;                  // MIP/MinIP/slice: the value in stored units, 0 where nothing
};

}  // namespace gvx
