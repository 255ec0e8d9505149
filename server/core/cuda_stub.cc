// Built when GVX has no CUDA back end: the factory says so by returning null.
#include "server/core/backend.h"

namespace gvx {
std::unique_ptr<Backend> MakeCudaBackend() { return nullptr; }
bool CudaDeviceAvailable() { return false; }
bool ProbeTexture(PoolFormat, const uint32_t*, const void*, const std::vector<float>&, std::vector<float>*,
                  std::string* err) {
  *err = "built without CUDA";
  return false;
}
}  // namespace gvx
