// Backend: the device that holds the pools and runs the ray marcher and the LRU. The CPU back
// end (threads) and the CUDA back end (kernels, 3D texture atlas, CUB) implement the same
// steps over the same GVX_HOSTDEV functions, so the host-side Renderer drives both alike:
//
//   Render(params)  -> image; rays set usage stamps and request flags
//   EndFrame(frame) -> LRU update (flag pass + order-preserving split) and the compact miss
//                      list; only the miss count, the list and the unused count reach the host
//   Upload(bricks)  -> bricks into the LRU head slots, node pointers fixed, list rotated; the
//                      nodes that lost their bricks go back to the host (m x 4 bytes)
//   Release(m)      -> the m LRU head slots give up their bricks (no data moves), list rotated;
//                      the nodes that lost them go back to the host
//   WriteNodes()    -> new node tiles (refinement) written into the node pool
//
// Thread-safety: a Backend is used by one thread at a time.
#pragma once

#include <atomic>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "brickstore/core/status.h"
#include "server/core/render_types.h"
#include "server/core/transfer_function.h"

namespace gvx {

struct PoolConfig {
  uint32_t node_capacity = 0;
  uint32_t slot_count = 0;
  uint32_t slots[3] = {0, 0, 0};  // slot grid of the atlas
  uint32_t side = 0;              // stored brick side S
  PoolFormat format = PoolFormat::kU16;
  uint32_t max_misses = 16384;    // miss-list capacity (entries of 4 bytes)
  uint32_t max_uploads = 2048;    // bricks per Upload call
  uint32_t apron = 1;
  uint32_t sub_k = 1;             // sub-blocks per brick axis (see sub_blocks.h)
  uint32_t sub_size = 0;
  // The largest |stored value| of the volume, 0 where unknown: the CUDA atlas stores integer
  // texels shifted up to use the format's range (TexelShift in sampler.h).
  double value_max_abs = 0;
};

struct EndFrameResult {
  uint32_t n_unused = 0;     // slots not used this frame (may be replaced)
  uint32_t miss_count = 0;   // total requests (the list holds min(count, max_misses))
  double lru_ms = 0;         // LRU update + miss compaction, device time
};

class Backend {
 public:
  virtual ~Backend() = default;
  virtual std::string name() const = 0;
  virtual Status Init(const PoolConfig& cfg) = 0;
  virtual void WriteNodes(const std::vector<uint32_t>& index, const std::vector<Node>& nodes) = 0;
  virtual void SetTransferFunction(const TfTable& table) = 0;
  // Fills in the pool/stamp/request/TF pointers of `p` and renders; rgba (and depth and value
  // if not null) receive the image on the host.
  virtual Status Render(RenderParams p, uint32_t* rgba, float* depth, float* value,
                        double* ms) = 0;
  // misses: host array of cfg.max_misses entries.
  virtual EndFrameResult EndFrame(uint32_t frame, uint32_t* misses) = 0;
  // REQUIRES: m <= the last EndFrame's n_unused and m <= cfg.max_uploads.
  // evicted (host, may be null): m entries, the node that lost its brick to upload j, or
  // kNoBrick (LruAssign); filled when Upload returns.
  virtual Status Upload(const uint8_t* bricks, const uint32_t* nodes, uint32_t m, uint32_t frame,
                        uint32_t* evicted, double* ms) = 0;
  // REQUIRES: m <= the unused slots left at the head and m <= cfg.max_uploads.
  // The m slots at the head of the LRU list lose their bricks (LruRelease) and move to the tail;
  // evicted (host, m entries) receives the node that lost each, or kNoBrick.
  virtual Status Release(uint32_t m, uint32_t* evicted, double* ms) = 0;
  // A host buffer of *bytes bytes (pinned on CUDA) that Upload reads in place when `bricks`
  // points to it: fetching into it saves a copy. Null where the back end has none.
  virtual uint8_t* StagingBuffer(size_t* bytes) {
    *bytes = 0;
    return nullptr;
  }
  // A host buffer of the back end's own for an RGBA image of px pixels (pinned on CUDA), valid
  // until the next call of either; Render writes the image there in place when `rgba` points to
  // it, so that a caller that reads the frame from it saves a host copy (0.9 ms for a 1920x1080
  // frame, measured on an H200, against 0.16 ms for the device-to-host copy). Null on failure.
  virtual uint32_t* HostImageBuffer(size_t px) = 0;
  // A flag that, once set by another thread, makes the Render in progress stop early and return
  // true from Abandoned (the image is then incomplete). Null: no such flag. The CPU back end
  // checks it between tiles (a full-size CPU frame takes a good part of a second); the CUDA back
  // end ignores it (its frames take milliseconds).
  virtual void SetAbandonFlag(const std::atomic<bool>* flag) { (void)flag; }
  // Whether the last Render stopped early on the abandon flag.
  virtual bool Abandoned() const { return false; }
};

std::unique_ptr<Backend> MakeCpuBackend();
// Null when GVX was built without CUDA or no CUDA device is present.
std::unique_ptr<Backend> MakeCudaBackend();
bool CudaDeviceAvailable();
// Samples a dims[0] x dims[1] x dims[2] texture of `format` (x fastest) with the CUDA texture
// unit, set up as the brick pool is, at the points xyz (x, y, z triples, texel centres at
// +0.5); false with a message where there is no CUDA. For checking the CPU sampler against the
// hardware.
bool ProbeTexture(PoolFormat format, const uint32_t dims[3], const void* texels,
                  const std::vector<float>& xyz, std::vector<float>* out, std::string* err);

}  // namespace gvx
