// The GigaVoxels ray marcher: one source for the CPU and CUDA back ends (GVX_HOSTDEV).
//
// Per pixel: a ray through the volume box in patient space (anisotropic spacing and direction
// cosines via world_to_voxel), clipped by the clip box and plane. Along the ray, each step
// descends the node pool to the node whose voxel size matches the pixel footprint (a cone
// from the pixel aperture, scaled by lod_scale), marks the usage stamp of the brick it samples
// and sets a request flag where the brick is missing or finer data is needed; meanwhile it
// samples the nearest resident ancestor, so every frame is a complete image. Inside the node's
// cell it samples on a regular grid tied to the level; nodes whose value range is invisible
// under the current mode (summed-opacity test for DVR, range tests for MIP/MinIP/iso) are
// skipped whole. Writes are plain stores (no atomics): racing rays write the same values.
#pragma once

#include <cstdint>

#include "server/core/cpu_simd.h"
#include "server/core/render_types.h"
#include "server/core/sampler.h"

namespace gvx {

#ifdef GVX_PROFILE_COUNTERS
struct MarchCounters { uint64_t rays, descents, node_skips, sub_visits, sub_skips, samples, lit; };
inline MarchCounters& Counters() { static thread_local MarchCounters c; return c; }
#define GVX_COUNT(f) (++Counters().f)
#else
#define GVX_COUNT(f) ((void)0)
#endif

constexpr float kInf = 3.0e38f;

struct Ray {
  Vec3 origin, dir;  // world, dir unit length
  float eye_t;       // mm from the camera's own eye to origin along dir (0 but for a moved eye)
};

GVX_HOSTDEV GVX_INLINE Ray GenerateRay(const RenderParams& P, float px, float py) {
  // px, py: pixel coordinates of the sample point (x right, y down).
  const float ndc_x = (2.0f * px / float(P.width) - 1.0f);
  const float ndc_y = (1.0f - 2.0f * py / float(P.height));
  const float aspect = float(P.width) / float(P.height);
  Ray r;
  r.eye_t = 0.0f;
  if (P.ortho_half_height > 0) {
    r.origin = P.eye + P.right * (ndc_x * P.ortho_half_height * aspect) +
               P.up * (ndc_y * P.ortho_half_height);
    r.dir = P.forward;
  } else if (P.start_shift_mm > 0) {
    // A perspective eye far away (BuildParams moved `eye` along forward): the ray starts where
    // it crosses the plane through `eye`, so that no float coordinate here is far from the
    // volume. The direction is the same as from the camera's eye; start_shift_mm * |d| is the
    // part of the ray in front of the plane, which the footprint and the depth add back.
    r.origin = P.eye + P.right * (ndc_x * P.start_half_height * aspect) +
               P.up * (ndc_y * P.start_half_height);
    const Vec3 d = P.forward + P.right * (ndc_x * P.tan_half_fov * aspect) +
                   P.up * (ndc_y * P.tan_half_fov);
    const float len = Length(d);
    r.dir = d * (1.0f / len);
    r.eye_t = P.start_shift_mm * len;
  } else {
    r.origin = P.eye;
    r.dir = Normalize(P.forward + P.right * (ndc_x * P.tan_half_fov * aspect) +
                      P.up * (ndc_y * P.tan_half_fov));
  }
  return r;
}

// Slab test of the ray o + t d against [lo, hi]; returns false when it misses.
GVX_HOSTDEV GVX_INLINE bool IntersectBox(Vec3 o, Vec3 d, Vec3 lo, Vec3 hi, float* t0, float* t1) {
  float a = -kInf, b = kInf;
  for (int i = 0; i < 3; ++i) {
    const float oi = Comp(o, i), di = Comp(d, i), l = Comp(lo, i), h = Comp(hi, i);
    if (fabsf(di) < 1e-12f) {
      if (oi < l || oi > h) return false;
      continue;
    }
    const float inv = 1.0f / di;
    float ta = (l - oi) * inv, tb = (h - oi) * inv;
    if (ta > tb) {
      float s = ta;
      ta = tb;
      tb = s;
    }
    a = ta > a ? ta : a;
    b = tb < b ? tb : b;
  }
  *t0 = a;
  *t1 = b;
  return a < b;
}

// Exit distance of the ray from the axis-aligned cell [lo, lo + size]; inv_d holds 1 / d per
// axis, 0 where the ray is parallel to it.
GVX_HOSTDEV GVX_INLINE float CellExit(Vec3 o, const float inv_d[3], Vec3 lo, float size) {
  float b = kInf;
  for (int i = 0; i < 3; ++i) {
    const float k = inv_d[i];
    if (k == 0.0f) continue;
    const float bound = k > 0 ? Comp(lo, i) + size : Comp(lo, i);
    const float t = (bound - Comp(o, i)) * k;
    b = t < b ? t : b;
  }
  return b;
}

// The node reached for a point, and the brick used to sample it.
struct Descent {
  uint32_t node;
  uint32_t info;
  float vmin, vmax;
  int level;          // node level
  Vec3 cell_lo;       // node cell, level-0 voxels
  float cell_size;
  uint32_t slot;      // brick sampled (node's own or nearest resident ancestor's), or kNoBrick
  int slot_level;
  Vec3 slot_lo;       // that brick's cell origin, level-0 voxels
  float inv;          // 2^-slot_level
  Vec3 tex_base;      // texture coordinate = p * inv + tex_base (see sampler.h)
};

// Value (stored units) at level-0 point p from the brick the descent chose.
GVX_HOSTDEV GVX_INLINE float SampleAt(const RenderParams& P, const Descent& h, Vec3 p) {
  const Vec3 c = p * h.inv + h.tex_base;
  return SampleAtlas(P.pool, h.slot, c.x, c.y, c.z) * P.value_scale;
}

// MIP/MinIP and their slabs at a coarse level: where the volume's size along an axis is not a
// multiple of the sampled brick's voxel (2^level level-0 voxels), that level's last voxel along
// the axis is partial and its centre lies on or beyond the volume's far face, out of reach of
// the ray's samples, which would only ever blend it half with its neighbour. A point inside
// such a voxel takes the voxel's centre along that axis, so its extreme (max/min pyramid) is
// sampled as fully as any other voxel's.
GVX_HOSTDEV GVX_INLINE float IntoPartialVoxel(float x, float n, float s) {
  const float last = floorf((n - 1.0f) / s) * s;  // where the level's last voxel starts
  return x >= last && last + s > n ? last + 0.5f * s : x;
}
GVX_HOSTDEV GVX_INLINE Vec3 IntoPartialVoxels(const RenderParams& P, int level, Vec3 p) {
  const float s = float(1u << level);
  return V3(IntoPartialVoxel(p.x, P.dims.x, s), IntoPartialVoxel(p.y, P.dims.y, s),
            IntoPartialVoxel(p.z, P.dims.z, s));
}

// The same value through the software filter on both devices (sampler.h, TrilinearExact), from
// slot-local coordinates computed without contraction: where a threshold decides (iso), the
// CPU and CUDA back ends then decide alike.
GVX_HOSTDEV GVX_INLINE float SampleAtExact(const RenderParams& P, const Descent& h, Vec3 p) {
  const float a = float(P.apron);
  const float cx = AddRn(MulRn(p.x, h.inv), SubRn(a, MulRn(h.slot_lo.x, h.inv)));
  const float cy = AddRn(MulRn(p.y, h.inv), SubRn(a, MulRn(h.slot_lo.y, h.inv)));
  const float cz = AddRn(MulRn(p.z, h.inv), SubRn(a, MulRn(h.slot_lo.z, h.inv)));
  return MulRn(SampleAtlasExact(P.pool, h.slot, cx, cy, cz), P.value_scale);
}

// The first multiple of `stride` (a power of two) at or after i.
GVX_HOSTDEV GVX_INLINE uint32_t AlignUp(uint32_t i, uint32_t stride) { return (i + stride - 1) & ~(stride - 1); }

// floor(log2(x)) for x >= 1, exactly, from the float's exponent bits (same on both devices).
GVX_HOSTDEV GVX_INLINE int FloorLog2(float x) {
#if defined(__CUDA_ARCH__)
  const uint32_t bits = uint32_t(__float_as_int(x));
#else
  uint32_t bits;
  __builtin_memcpy(&bits, &x, 4);
#endif
  return int((bits >> 23) & 0xFFu) - 127;
}

// The level whose voxels match the pixel's footprint at `t` mm from the camera's own eye along
// the ray (for a ray that starts in front of it, t along the ray plus Ray::eye_t).
GVX_HOSTDEV GVX_INLINE int LodLevel(const RenderParams& P, float t) {
  const float footprint = P.ortho_half_height > 0
                              ? 2.0f * P.ortho_half_height / float(P.height)
                              : 2.0f * t * P.tan_half_fov / float(P.height);
  const float ratio = footprint * P.lod_scale / P.min_spacing;
  int l = ratio >= 2.0f ? FloorLog2(ratio) : 0;
  const int top = int(P.num_levels) - 1;
  return l > top ? top : l;
}

struct TfValue {
  float r, g, b, a;
};

GVX_HOSTDEV GVX_INLINE float TfIndex(const TransferFunctionView& tf, float v) {
  float f = (v - tf.value_lo) * tf.index_scale;
  return f < 0 ? 0 : (f > float(tf.size - 1) ? float(tf.size - 1) : f);
}

// The two table entries around value v and the weight between them.
struct TfCell {
  uint32_t i, j;
  float w;
};
GVX_HOSTDEV GVX_INLINE TfCell TfCellOf(const TransferFunctionView& tf, float v) {
  const float f = TfIndex(tf, v);
  const uint32_t i = uint32_t(f);
  return TfCell{i, i + 1 < tf.size ? i + 1 : i, f - float(i)};
}

GVX_HOSTDEV GVX_INLINE TfValue LookupTf(const TransferFunctionView& tf, float v) {
  const TfCell k = TfCellOf(tf, v);
  const float* a = tf.rgba + 4 * k.i;
  const float* b = tf.rgba + 4 * k.j;
  const float w = k.w;
  return TfValue{a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]),
                 a[3] + w * (b[3] - a[3])};
}

// Colour and step-corrected opacity at value v for a step of level `level` (alpha_scale = the
// step in mm, step_factor * min_spacing * 2^level): from the corrected table where the back end
// has one, else per sample.
GVX_HOSTDEV GVX_INLINE TfValue LookupTfCorrected(const TransferFunctionView& tf, float v,
                                                 int level, float alpha_scale) {
  TfValue c = LookupTf(tf, v);
  if (uint32_t(level) < tf.corr_levels) {
    const TfCell k = TfCellOf(tf, v);
    const float* t = tf.alpha_corr + size_t(level) * tf.size;
    c.a = t[k.i] + k.w * (t[k.j] - t[k.i]);
  } else {
    const float raw = c.a;
    c.a = raw > 0 ? 1.0f - powf(1.0f - (raw < 0.9999f ? raw : 0.9999f), alpha_scale) : 0.0f;
  }
  return c;
}

// True when no value in [vmin, vmax] has any opacity (the whole node can be skipped).
GVX_HOSTDEV GVX_INLINE bool TfInvisible(const TransferFunctionView& tf, float vmin, float vmax) {
  const uint32_t lo = uint32_t(floorf(TfIndex(tf, vmin)));
  uint32_t hi = uint32_t(ceilf(TfIndex(tf, vmax)));
  if (hi >= tf.size) hi = tf.size - 1;
  return tf.alpha_sum[hi + 1] - tf.alpha_sum[lo] <= 0.0f;
}

GVX_HOSTDEV GVX_INLINE float Window(const RenderParams& P, float v) {
  float g = (v - P.window_lo) / (P.window_hi - P.window_lo);
  return g < 0 ? 0 : (g > 1 ? 1 : g);
}

GVX_HOSTDEV GVX_INLINE uint32_t PackRgba(float r, float g, float b, float a) {
  auto q = [](float x) -> uint32_t {
    x = x < 0 ? 0 : (x > 1 ? 1 : x);
    return uint32_t(x * 255.0f + 0.5f);
  };
  return q(r) | (q(g) << 8) | (q(b) << 16) | (q(a) << 24);
}

// Blinn-Phong with a headlight; `grad` is the value gradient in level-0 voxel space.
GVX_HOSTDEV GVX_INLINE float Shade(const RenderParams& P, Vec3 grad, Vec3 view_dir) {
  Vec3 n = P.world_to_voxel.TransposeVector(grad);
  const float len = Length(n);
  if (len < 1e-12f) return 1.0f;
  n = n * (1.0f / len);
  const float ndl = fabsf(Dot(n, view_dir));
  float spec = ndl * ndl;  // ndl^32 by five squarings
  spec *= spec;
  spec *= spec;
  spec *= spec;
  spec *= spec;
  return 0.25f + 0.65f * ndl + 0.35f * spec;
}

// Central differences of the filtered value at +-half a texel of the sampled brick (the apron
// keeps every tap inside the slot). On the CPU they come from the 3x3x3 texels around the point
// fetched once (CentralDifferencesOf, sampler.h); the arithmetic is the same trilinear
// interpolation with 8-bit weights. On CUDA, GVX_CUDA_GRADIENT selects at build time: 1 (the
// default) the CPU's arithmetic over the same 27 texels point-sampled from the atlas, so both
// devices shade alike; 0 six taps through the texture unit's filter, 1.6x the frame rate, but the
// filter's low-precision blend puts the shading of smooth low-contrast tissue up to 40 dB off the
// reference (two of 720 random views fail CPU-CUDA parity; docs/benchmarks.md).
#if !defined(GVX_CUDA_GRADIENT)
#define GVX_CUDA_GRADIENT 1
#endif

// The factor from CentralDifferences' (tap+ - tap-), normalised texels, to the gradient in stored
// units per level-0 voxel: the taps lie +-e = half a texel of the sampled brick apart.
GVX_HOSTDEV GVX_INLINE float CentralDifferenceScale(const RenderParams& P, const Descent& h) {
  const float e = 0.5f * float(1u << h.slot_level);
  return P.value_scale * 0.5f / e;
}

GVX_HOSTDEV GVX_INLINE Vec3 Gradient(const RenderParams& P, const Descent& h, Vec3 p) {
#if defined(__CUDA_ARCH__) && GVX_CUDA_GRADIENT == 0
  const float e = 0.5f * float(1u << h.slot_level);
  const float gx = SampleAt(P, h, p + V3(e, 0, 0)) - SampleAt(P, h, p - V3(e, 0, 0));
  const float gy = SampleAt(P, h, p + V3(0, e, 0)) - SampleAt(P, h, p - V3(0, e, 0));
  const float gz = SampleAt(P, h, p + V3(0, 0, e)) - SampleAt(P, h, p - V3(0, 0, e));
  return V3(gx, gy, gz) * (0.5f / e);
#elif defined(__CUDA_ARCH__)
  // Slot-local coordinates as on the CPU; the slot's atlas origin is what tex_base adds to them
  // (an integer per axis, so rounding recovers it exactly, without SlotTexOrigin's divisions).
  const float a = float(P.apron);
  const Vec3 base = V3(a, a, a) - h.slot_lo * h.inv;
  const Vec3 c = p * h.inv + base;
  const Vec3 d = h.tex_base - base;
  const Vec3 org = V3(rintf(d.x), rintf(d.y), rintf(d.z));
  return CentralDifferencesAtlas(P.pool, org, c.x, c.y, c.z) * CentralDifferenceScale(P, h);
#else
  const Vec3 c = p * h.inv + h.tex_base;
  return CentralDifferences(P.pool, h.slot, c.x, c.y, c.z) * CentralDifferenceScale(P, h);
#endif
}

// The same differences from the software filter on both devices (iso: the surface's shading
// then agrees between CPU and CUDA as its hits do); once per pixel.
GVX_HOSTDEV GVX_INLINE Vec3 GradientExact(const RenderParams& P, const Descent& h, Vec3 p) {
  const float e = 0.5f * float(1u << h.slot_level);
  auto at = [&](float x, float y, float z) { return SampleAtExact(P, h, V3(x, y, z)); };
  const float gx = SubRn(at(AddRn(p.x, e), p.y, p.z), at(SubRn(p.x, e), p.y, p.z));
  const float gy = SubRn(at(p.x, AddRn(p.y, e), p.z), at(p.x, SubRn(p.y, e), p.z));
  const float gz = SubRn(at(p.x, p.y, AddRn(p.z, e)), at(p.x, p.y, SubRn(p.z, e)));
  return V3(gx, gy, gz) * (0.5f / e);
}

// Whether the gradient taps at p (half a texel of the sampled brick either side) lie in that
// brick's slot (its cell and apron), so that none is clamped to the slot's edge.
GVX_HOSTDEV GVX_INLINE bool TapsInSlot(const RenderParams& P, const Descent& h, Vec3 p) {
  const float side = float(P.brick_size << h.slot_level);  // level-0 voxels
  return p.x >= h.slot_lo.x && p.x <= h.slot_lo.x + side && p.y >= h.slot_lo.y &&
         p.y <= h.slot_lo.y + side && p.z >= h.slot_lo.z && p.z <= h.slot_lo.z + side;
}

// True when nothing in [lo, hi] can change the result of the current mode.
template <RenderMode M>
GVX_HOSTDEV GVX_INLINE bool RangeInvisible(const RenderParams& P, float lo, float hi, float extreme) {
  switch (M) {
    case RenderMode::kDvr: return TfInvisible(P.tf, lo, hi);
    case RenderMode::kMip: return hi <= extreme;
    case RenderMode::kMinIp: return lo >= extreme;
    case RenderMode::kIso: return hi < P.iso_value;
    default: return false;
  }
}

// Descends to the node for point p at the level the footprint asks for (target_level), or to
// the first node on the way whose range is invisible in mode M (`extreme`: MIP/MinIP's running
// value): the ray skips that node's whole cell, so nothing at or below it is marked used or
// asked for (bricks of tissue that the transfer function hides are not kept in the cache).
// Every resident brick above it is stamped: the nearest resident ancestor is what the ray
// samples where finer data is missing.
template <RenderMode M>
GVX_HOSTDEV GVX_INLINE Descent Descend(const RenderParams& P, Vec3 p, int target_level, float extreme) {
  // A point on the volume's upper face (a ray entering there has its first sample on it), or
  // past it by rounding, belongs to the last voxel inside: where the brick grid ends at that
  // face (a size that is a multiple of the brick), the cell beyond is outside and the sample
  // would be skipped.
  p = V3(p.x < P.dims.x ? p.x : nextafterf(P.dims.x, 0.0f),
         p.y < P.dims.y ? p.y : nextafterf(P.dims.y, 0.0f),
         p.z < P.dims.z ? p.z : nextafterf(P.dims.z, 0.0f));
  Descent h;
  uint32_t n = 0;
  int level = int(P.num_levels) - 1;
  Vec3 lo = V3(0, 0, 0);
  float size = P.root_size;
  h.slot = kNoBrick;
  h.slot_level = level;
  h.slot_lo = lo;
  for (;;) {
    const Node node = P.nodes[n];
    const uint32_t b = P.node_brick[n];
    const bool solid = (node.info & (kInfoOutside | kInfoConstant)) != 0;
    const bool at_level = level <= target_level || node.child == kLeaf;
    const bool last = at_level || node.child == kNoChild;
    bool invisible = false;
    if (M != RenderMode::kSlice && !solid) {
      if (M != RenderMode::kDvr) {
        invisible = RangeInvisible<M>(P, node.vmin, node.vmax, extreme);  // one compare
      } else if (b != kNoBrick ? P.slot_stamp[b] != P.frame : last) {
        // DVR visibility is the node's alone, so a brick some ray marked this frame is visible
        // and the table look-up is skipped; a node without a brick matters only where the
        // descent ends (its request).
        invisible = TfInvisible(P.tf, node.vmin, node.vmax);
      }
    }
    if (b != kNoBrick && !invisible) {
      h.slot = b;
      h.slot_level = level;
      h.slot_lo = lo;
#if defined(__CUDA_ARCH__)
      P.slot_stamp[b] = P.frame;
#else
      // On the CPU every ray passes the same upper-level bricks: store only the first time in
      // a frame, so that the threads share those cache lines instead of taking them in turn.
      if (P.slot_stamp[b] != P.frame) P.slot_stamp[b] = P.frame;
#endif
    }
    if (last || solid || invisible) {
      if (!solid && !invisible) {
        if (b == kNoBrick) P.request[n] = kNeedBrick;
        else if (!at_level) P.request[n] = kNeedChildren;
      }
      h.node = n;
      h.info = node.info;
      h.vmin = node.vmin;
      h.vmax = node.vmax;
      h.level = level;
      h.cell_lo = lo;
      h.cell_size = size;
      h.inv = 1.0f / float(1u << h.slot_level);
      if (h.slot != kNoBrick) {
        const float a = float(P.apron);
        h.tex_base = SlotTexOrigin(P.pool, h.slot) + V3(a, a, a) - h.slot_lo * h.inv;
      }
      return h;
    }
    size *= 0.5f;
    const int ox = p.x >= lo.x + size ? 1 : 0;
    const int oy = p.y >= lo.y + size ? 1 : 0;
    const int oz = p.z >= lo.z + size ? 1 : 0;
    lo = lo + V3(ox * size, oy * size, oz * size);
    n = node.child + uint32_t(ox + 2 * oy + 4 * oz);
    --level;
  }
}

// The t range of the ray inside the volume, the clip box and the clip plane (false if empty).
GVX_HOSTDEV GVX_INLINE bool ClipRay(const RenderParams& P, Vec3 o, Vec3 d, float* t0, float* t1) {
  // A ray with a non-finite origin or direction (a degenerate camera) draws nothing rather than
  // marching NaN positions for ever.
  const float oo = Dot(o, o), dd = Dot(d, d);
  if (!(dd > 0.0f) || !(dd < kInf) || !(oo < kInf)) return false;
  Vec3 lo = P.clip_lo, hi = P.clip_hi;
  lo = V3(lo.x > 0 ? lo.x : 0, lo.y > 0 ? lo.y : 0, lo.z > 0 ? lo.z : 0);
  hi = V3(hi.x < P.dims.x ? hi.x : P.dims.x, hi.y < P.dims.y ? hi.y : P.dims.y,
          hi.z < P.dims.z ? hi.z : P.dims.z);
  // A clip box that misses the volume leaves nothing (IntersectBox would take the inverted box
  // for the box between its corners, outside the volume).
  if (!(lo.x < hi.x && lo.y < hi.y && lo.z < hi.z)) return false;
  if (!IntersectBox(o, d, lo, hi, t0, t1)) return false;
  if (P.clip_plane_on) {
    const float dn = Dot(P.clip_n, d), on = Dot(P.clip_n, o) + P.clip_d;
    if (fabsf(dn) < 1e-12f) {
      if (on < 0) return false;
    } else {
      const float tc = -on / dn;
      if (dn > 0) *t0 = tc > *t0 ? tc : *t0;
      else *t1 = tc < *t1 ? tc : *t1;
    }
  }
  if (P.near_mm > 0 || P.far_mm < kInf) {
    // Distance in front of the eye along the ray: on + dn t (dn > 0 for every camera ray).
    const float dn = Dot(P.view_n, d), on = Dot(P.view_n, o) + P.view_d;
    if (dn > 1e-12f) {
      const float tn = (P.near_mm - on) / dn, tf = (P.far_mm - on) / dn;
      *t0 = tn > *t0 ? tn : *t0;
      *t1 = tf < *t1 ? tf : *t1;
    } else if (on < P.near_mm || on > P.far_mm) {
      return false;
    }
  }
  if (*t0 < 0) *t0 = 0;
  return *t0 < *t1;
}

// MPR: narrows the clipped ray [t0, t1] to the slice. The plane goes through the look-at point,
// orthogonal to the view, slice_t mm in front of the eye, so at t = (slice_t - on) / dn along
// this ray (the same plane for every pixel of a perspective view, not the sphere t = slice_t);
// a thin slice is one sample there (t_plane), a slab the span of +-slab_half_mm around it.
// False where the ray misses it. The reference renderer decides with it too, so that both
// agree on which samples exist where one lies on the slab's end.
GVX_HOSTDEV GVX_INLINE bool SliceSpan(const RenderParams& P, Vec3 o, Vec3 d, float* t0, float* t1,
                                      float* t_plane) {
  const float dn = Dot(P.view_n, d), on = Dot(P.view_n, o) + P.view_d;
  const float inv = dn > 1e-12f ? 1.0f / dn : 0.0f;
  *t_plane = (P.slice_t - on) * inv;
  if (P.slab_half_mm <= 0) {
    const bool hit = inv > 0 && *t_plane >= *t0 && *t_plane < *t1;
    *t0 = *t_plane;
    // One sample, at t_plane: t1 just past it, by more than the float spacing at that distance
    // (a fixed 1e-3 mm is no step at all beyond 32 m, and the plane came out black).
    *t1 = *t_plane + fmaxf(1e-3f, fabsf(*t_plane) * 1e-5f);
    return hit;
  }
  const float ta = (P.slice_t - P.slab_half_mm - on) * inv;
  const float tb = (P.slice_t + P.slab_half_mm - on) * inv;
  *t0 = ta > *t0 ? ta : *t0;
  *t1 = tb < *t1 ? tb : *t1;
  return inv > 0 && *t0 < *t1;
}

// The marcher for one mode (a template, so each mode compiles to its own tight loop).
template <RenderMode M>
GVX_HOSTDEV GVX_INLINE void RenderPixelMode(const RenderParams& P, uint32_t x, uint32_t y) {
  const uint32_t pix = y * P.width + x;
  const Ray ray = GenerateRay(P, float(x) + 0.5f, float(y) + 0.5f);
  const Vec3 o = P.world_to_voxel.Point(ray.origin);
  const Vec3 d = P.world_to_voxel.Vector(ray.dir);  // per mm of travel
  float t0, t1;
  constexpr bool is_slice = M == RenderMode::kSlice;
  bool hit = ClipRay(P, o, d, &t0, &t1);
  float t_plane = 0;
  if (hit && is_slice) hit = SliceSpan(P, o, d, &t0, &t1, &t_plane);
  float depth = kInf;
  GVX_COUNT(rays);
  if (!hit) {
    P.color[pix] = 0;
    if (P.depth) P.depth[pix] = INFINITY;
    if (P.value) P.value[pix] = 0;
    return;
  }
  // Accumulators.
  float cr = 0, cg = 0, cb = 0, ca = 0;        // DVR / iso colour, opacity
  float extreme = M == RenderMode::kMinIp ? kInf : -kInf;
  float sum = 0;
  uint32_t count = 0;
  if (is_slice) extreme = P.slab_mode == SlabMode::kMinIp ? kInf : -kInf;
  float prev_v = 0;
  bool have_prev = false, done = false;
  const Vec3 view_dir = ray.dir * -1.0f;

  // Samples lie on one grid, t0 + idx * dt0 (dt0: the level-0 step); a node of level l
  // advances idx by 2^l, so converged level-0 rendering samples exactly where the reference
  // renderer does, and coarser levels sample a subset of the same positions.
  const float dt0 = P.step_factor * P.min_spacing;
  const float inv_dt0 = 1.0f / dt0;
  // Per-axis reciprocal direction for the sub-block walk (0 where the ray is parallel).
  const float inv_d[3] = {fabsf(d.x) < 1e-12f ? 0.0f : 1.0f / d.x,
                          fabsf(d.y) < 1e-12f ? 0.0f : 1.0f / d.y,
                          fabsf(d.z) < 1e-12f ? 0.0f : 1.0f / d.z};
  uint32_t idx = 0;
  uint32_t guard = 0;
  // First grid index at or after t.
  auto first_at = [&](float t) -> uint32_t {
    const float kn = ceilf((t - t0) * inv_dt0);
    return kn > 0 ? uint32_t(kn) : 0u;
  };
  while (!done && guard++ < (1u << 20)) {
    const float t = t0 + float(idx) * dt0;
    if (t >= t1) break;
    const uint32_t idx_start = idx;
    const int want = LodLevel(P, t + ray.eye_t);
    const Vec3 p = o + d * t;
    const Descent h = Descend<M>(P, p, want, extreme);
    GVX_COUNT(descents);
    const bool constant = (h.info & kInfoConstant) != 0;
    // A constant node ends the descent above the level the footprint wants (nothing finer to
    // ask for) but is sampled on that level's grid all the same: its samples then count as
    // many as elsewhere (a slab's average, the opacity where it ends).
    const int step_level = constant && want < h.level ? want : h.level;
    const uint32_t stride = 1u << step_level;
    const float dt = dt0 * float(stride);
    // A level-l node samples the grid points whose index is a multiple of 2^l: the positions of
    // one coarse grid along the whole ray, so that a run of level-l nodes samples evenly (no
    // extra sample at each node boundary or after a skip).
    idx = AlignUp(idx, stride);
    float t_exit = CellExit(o, inv_d, h.cell_lo, h.cell_size);
    if (t_exit > t1) t_exit = t1;
    // The point is in this cell by the descent: sample it even where rounding puts the exit
    // at or before t, so that every node visited advances the ray.
    if (t_exit <= t) t_exit = t + 0.5f * dt0;
    bool skip = (h.info & kInfoOutside) != 0 || (!constant && h.slot == kNoBrick);
    if (!skip && !is_slice) skip = RangeInvisible<M>(P, h.vmin, h.vmax, extreme);
    if (skip) {
      GVX_COUNT(node_skips);
      // Everything skipped in iso mode lies below the iso value: a valid "previous" sample.
      have_prev = M == RenderMode::kIso && (h.info & kInfoOutside) == 0 && h.vmax < P.iso_value;
      prev_v = h.vmax;
      const uint32_t nk = first_at(t_exit);
      idx = nk > idx ? nk : idx + 1;
      continue;
    }
    const float alpha_scale = dt;  // dt in mm; opacity is per millimetre
    // DVR: front-to-back compositing of colour c (its own alpha unused) with opacity a and
    // shading lit at ts, and early termination.
    auto dvr_blend = [&](float ts, const TfValue& c, float a, float lit) {
      const float w = (1.0f - ca) * a;
      cr += w * c.r * lit;
      cg += w * c.g * lit;
      cb += w * c.b * lit;
      ca += w;
      if (depth == kInf && ca >= P.depth_alpha) depth = ts;
      if (ca >= 0.99f) done = true;
    };
    // DVR: one sample of value v at ts, ps (colour, shading, compositing).
    auto dvr_sample = [&](float ts, const Vec3& ps, float v) {
      const TfValue c = LookupTfCorrected(P.tf, v, step_level, alpha_scale);
      if (c.a > 0.0f) {
        float lit = 1.0f;
        if (P.shading && !constant) {
          lit = Shade(P, Gradient(P, h, ps), view_dir);
          GVX_COUNT(lit);
        }
        dvr_blend(ts, c, c.a, lit);
      }
    };
    // Samples on the grid from idx while before t_end (the ray's end sets done).
    auto march = [&](float t_end) {
#if defined(GVX_HAVE_CPU_SIMD)
      // Eight samples at a time where the CPU can (same values as the scalar loop below).
      if (M == RenderMode::kDvr && !constant && P.pool.cpu_simd &&
          P.pool.format == PoolFormat::kU16 && uint32_t(h.level) < P.tf.corr_levels) {
        const uint16_t* data = detail::SlotTexels<uint16_t>(P.pool, h.slot);
        for (;;) {
          float tsv[8], cx[8], cy[8], cz[8], vv[8], av[8];
          bool ray_end = false;
          const int n = simd::SpanPositionsX8(t0, dt0, idx, stride, t_end, t1, o, d, h.inv,
                                              h.tex_base, tsv, cx, cy, cz, &ray_end);
          if (n == 0) {
            done = done || ray_end;
            return;
          }
          simd::TrilinearU16x8(data, P.pool.side, cx, cy, cz, P.value_scale, vv);
          const int visible = simd::CorrectedAlphaX8(P.tf, h.level, vv, av) & ((1 << n) - 1);
#ifdef GVX_PROFILE_COUNTERS
          Counters().samples += uint64_t(n);
#endif
          if (visible) {
            // The gradients and shading of all lanes in one go where more than one lane is lit.
            if (P.shading && (visible & (visible - 1)) != 0) {
              float g[24], lit[8];
              simd::CentralDifferencesU16x8(data, P.pool.side, cx, cy, cz, g);
              simd::ShadeX8(P.world_to_voxel.m, g, CentralDifferenceScale(P, h), view_dir.x,
                            view_dir.y, view_dir.z, lit);
              for (int k = 0; k < n; ++k) {
                if (!((visible >> k) & 1)) continue;
                GVX_COUNT(lit);
                dvr_blend(tsv[k], LookupTf(P.tf, vv[k]), av[k], lit[k]);
                if (done) return;
              }
            } else {
              for (int k = 0; k < n; ++k) {
                if (!((visible >> k) & 1)) continue;
                dvr_sample(tsv[k], o + d * tsv[k], vv[k]);
                if (done) return;
              }
            }
          }
          idx += uint32_t(n) * stride;
          if (n < 8) {
            done = done || ray_end;
            return;
          }
        }
      }
#endif
      const bool partial_snap = !constant && h.slot_level > 0 &&
                                (M == RenderMode::kMip || M == RenderMode::kMinIp ||
                                 (is_slice && P.slab_half_mm > 0 && P.slab_mode != SlabMode::kAverage));
      for (;; idx += stride) {
        const float ts = t0 + float(idx) * dt0;
        if (ts >= t_end) break;
        if (ts >= t1) { done = true; break; }
        const Vec3 ps = o + d * ts;
        const float v = constant ? h.vmin
                        : M == RenderMode::kIso ? SampleAtExact(P, h, ps)
                        : partial_snap ? SampleAt(P, h, IntoPartialVoxels(P, h.slot_level, ps))
                                       : SampleAt(P, h, ps);
        GVX_COUNT(samples);
        if (is_slice) {
          if (P.slab_mode == SlabMode::kMip) extreme = v > extreme ? v : extreme;
          else if (P.slab_mode == SlabMode::kMinIp) extreme = v < extreme ? v : extreme;
          sum += v;
          ++count;
          if (P.slab_half_mm <= 0) { done = true; break; }
          continue;
        }
        switch (M) {
          case RenderMode::kDvr:
            dvr_sample(ts, ps, v);
            break;
          case RenderMode::kMip:
            if (v > extreme) { extreme = v; depth = ts; }
            break;
          case RenderMode::kMinIp:
            if (v < extreme) { extreme = v; depth = ts; }
            break;
          case RenderMode::kIso:
            if (v >= P.iso_value) {
              float th = ts;
              if (have_prev && v != prev_v) th = ts - dt * (v - P.iso_value) / (v - prev_v);
              const float tg = th > ts - dt ? th : ts - dt;
              const Vec3 ph = o + d * tg;
              float lit = 1.0f;
              if (P.shading && !constant) {
                // The surface lies up to a step before ts, so possibly in the cell the ray
                // has just left, where this brick's taps would be clamped to its edge (a seam
                // of wrong shading along brick faces): there the brick of the cell that
                // holds the point shades it.
                Descent hg = h;
                if (!TapsInSlot(P, h, ph)) {
                  const Descent e = Descend<RenderMode::kSlice>(P, ph, want, extreme);
                  if (e.slot != kNoBrick) hg = e;
                }
                lit = Shade(P, GradientExact(P, hg, ph), view_dir);
              }
              cr = P.iso_color.x * lit;
              cg = P.iso_color.y * lit;
              cb = P.iso_color.z * lit;
              ca = 1.0f;
              depth = th;
              done = true;
            }
            prev_v = v;
            have_prev = true;
            break;
          default: break;
        }
        if (done) break;
      }
    };
    const bool use_sub = P.sub_k > 1 && !constant && !is_slice;
    if (!use_sub) {
      march(t_exit);
    } else {
      // Walk the sub-blocks of the sampled brick along the ray (3D DDA), skipping invisible
      // ones and sampling the grid points inside visible ones, until the node cell's exit.
      const float sub_world = float(P.sub_size) / h.inv;  // sub-block side, level-0 voxels
      const float* sub_r = P.sub_range + size_t(h.slot) * P.sub_k * P.sub_k * P.sub_k * 2;
      const int k = int(P.sub_k), kmax = k - 1;
      const Vec3 pe = o + d * t;
      // Per axis: the sub-block index, its step, the ray's t at the next boundary and the t
      // between boundaries; held in scalars (not arrays indexed by the axis) so that they stay
      // in registers, and the step's axis chosen by selects rather than branches.
      int s0, s1, s2, st0, st1, st2;
      float tm0, tm1, tm2, td0, td1, td2;
      auto axis_init = [&](float pa, float lo, float oa, float ia, int* s_, int* st_, float* tm_,
                           float* td_) {
        int c = int(floorf((pa - lo) / sub_world));
        c = c < 0 ? 0 : (c > kmax ? kmax : c);
        *s_ = c;
        if (ia > 0) {
          *st_ = 1;
          *tm_ = (lo + float(c + 1) * sub_world - oa) * ia;
          *td_ = sub_world * ia;
        } else if (ia < 0) {
          *st_ = -1;
          *tm_ = (lo + float(c) * sub_world - oa) * ia;
          *td_ = -sub_world * ia;
        } else {
          *st_ = 0;
          *tm_ = kInf;
          *td_ = kInf;
        }
      };
      axis_init(pe.x, h.slot_lo.x, o.x, inv_d[0], &s0, &st0, &tm0, &td0);
      axis_init(pe.y, h.slot_lo.y, o.y, inv_d[1], &s1, &st1, &tm1, &td1);
      axis_init(pe.z, h.slot_lo.z, o.z, inv_d[2], &s2, &st2, &tm2, &td2);
      // On the CPU, DVR marches a run of consecutive visible sub-blocks in one call (the same
      // grid points in the same order, in fuller AVX2 groups of eight); visibility there does
      // not depend on what the march accumulates, unlike MIP/MinIP's running extreme and iso's
      // previous sample. On CUDA the second call site costs more than it saves (541 fps
      // against 680 at 1920x1080 on an H100), so each visible sub-block is marched on its own.
#if defined(__CUDA_ARCH__)
      constexpr bool merge_runs = false;
#else
      constexpr bool merge_runs = M == RenderMode::kDvr;
#endif
      float run_end = -kInf;   // end of the pending run of visible sub-blocks, -kInf if none
      float skip_end = -kInf;  // end of the pending run of invisible ones (idx not yet moved)
      // The grid index moves past a run of invisible sub-blocks once, where the run ends.
      auto settle_skip = [&]() {
        if (skip_end > -kInf) {
          const uint32_t nk = AlignUp(first_at(skip_end), stride);
          if (nk > idx) idx = nk;
          skip_end = -kInf;
        }
      };
      int sb = (s2 * k + s1) * k + s0;
      // Per axis, the steps left before the walk leaves the brick that way (none on an axis
      // the ray runs parallel to): the walk keeps these instead of the sub-block coordinates.
      auto steps_left = [&](int s_, int st_) { return st_ > 0 ? kmax - s_ : (st_ < 0 ? s_ : 1 << 30); };
      int r0 = steps_left(s0, st0), r1 = steps_left(s1, st1), r2 = steps_left(s2, st2);
      for (;;) {
        const bool x_first = tm0 <= tm1 && tm0 <= tm2;
        const bool y_first = !x_first && tm1 <= tm2;
        const float tnext = x_first ? tm0 : (y_first ? tm1 : tm2);
        // The last sub-block on the way out of the brick runs to the cell's exit, which can lie
        // past the brick's face: a sample on the face that the descent put into this cell
        // (a ray in a negative direction through a sample on a brick boundary) is taken here.
        const bool last_sub = (x_first ? r0 : (y_first ? r1 : r2)) == 0;
        const float tb = tnext < t_exit && !last_sub ? tnext : t_exit;
        GVX_COUNT(sub_visits);
        const bool invisible =
            M == RenderMode::kDvr && P.sub_visible
                ? ((P.sub_visible[size_t(h.slot) * P.sub_words + (uint32_t(sb) >> 6)] >> (sb & 63)) & 1u) == 0
                : RangeInvisible<M>(P, sub_r[2 * sb], sub_r[2 * sb + 1], extreme);
        if (invisible) {
          GVX_COUNT(sub_skips);
          if (merge_runs && run_end > -kInf) {
            march(run_end);
            run_end = -kInf;
            if (done) break;
          }
          if (M == RenderMode::kIso) {
            have_prev = true;
            prev_v = sub_r[2 * sb + 1];
          }
          skip_end = tb;
        } else {
          settle_skip();
          if (merge_runs) run_end = tb;
          else march(tb);
        }
        if (done || tb >= t_exit) break;
        // One step along the chosen axis.
        sb += x_first ? st0 : (y_first ? st1 * k : st2 * k * k);
        r0 -= x_first ? 1 : 0;
        r1 -= y_first ? 1 : 0;
        r2 -= !x_first && !y_first ? 1 : 0;
        tm0 += x_first ? td0 : 0.0f;
        tm1 += y_first ? td1 : 0.0f;
        tm2 += !x_first && !y_first ? td2 : 0.0f;
      }
      settle_skip();
      if (merge_runs && run_end > -kInf && !done) march(run_end);
    }
    if (idx == idx_start) ++idx;
  }
  uint32_t out = 0;
  float value = 0;
  if (is_slice) {
    float v = P.slab_mode == SlabMode::kAverage ? (count ? sum / float(count) : 0) : extreme;
    if (count) {
      const float g = Window(P, v);
      out = PackRgba(g, g, g, 1.0f);
      depth = t_plane;
      value = v;
    }
  } else if (M == RenderMode::kMip || M == RenderMode::kMinIp) {
    if (depth != kInf) {
      const float g = Window(P, extreme);
      out = PackRgba(g, g, g, 1.0f);
      value = extreme;
    }
  } else {
    out = PackRgba(cr, cg, cb, ca);
  }
  P.color[pix] = out;
  if (P.depth) P.depth[pix] = depth < kInf ? depth : INFINITY;
  if (P.value) P.value[pix] = value;
}

// Calls f(ModeTag<M>{}) for the mode m: the one switch from a mode to its specialised marcher,
// for the CPU's per-frame loop and the CUDA launch of the mode's kernel alike (host code).
template <RenderMode M>
struct ModeTag {
  static constexpr RenderMode kMode = M;
};
template <typename F>
inline void WithMode(RenderMode m, F&& f) {
  switch (m) {
    case RenderMode::kDvr: f(ModeTag<RenderMode::kDvr>{}); break;
    case RenderMode::kMip: f(ModeTag<RenderMode::kMip>{}); break;
    case RenderMode::kMinIp: f(ModeTag<RenderMode::kMinIp>{}); break;
    case RenderMode::kIso: f(ModeTag<RenderMode::kIso>{}); break;
    case RenderMode::kSlice: f(ModeTag<RenderMode::kSlice>{}); break;
  }
}

}  // namespace gvx
