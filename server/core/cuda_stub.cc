// Built when GVX has no CUDA back end: the factory says so by returning null.
#include "server/core/backend.h"

namespace gvx {
std::unique_ptr<Backend> MakeCudaBackend() { return nullptr; }
bool CudaDeviceAvailable() { return false; }
}  // namespace gvx
