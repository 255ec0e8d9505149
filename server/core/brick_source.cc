// StoreBrickSource and FaultInjectingSource.
#include "server/core/brick_source.h"

#include <atomic>

#include "brickstore/core/thread_pool.h"

namespace gvx {

Status StoreBrickSource::Open(const std::string& path, std::unique_ptr<StoreBrickSource>* out) {
  std::unique_ptr<StoreReader> r;
  GVX_RETURN_IF_ERROR(StoreReader::Open(path, &r));
  out->reset(new StoreBrickSource(std::shared_ptr<const StoreReader>(std::move(r))));
  return Status::Ok();
}

Status StoreBrickSource::Fetch(const std::vector<BrickKey>& keys, uint8_t* out,
                               std::vector<bool>* ok) {
  ok->assign(keys.size(), false);
  const size_t bb = brick_bytes();
  std::vector<char> good(keys.size(), 0);
  std::atomic<size_t> n_ok{0};
  ParallelFor(0, int64_t(keys.size()), [&](int64_t i) {
    if (reader_->ReadBrick(keys[size_t(i)], out + size_t(i) * bb).ok()) {
      good[size_t(i)] = 1;
      n_ok.fetch_add(1);
    }
  });
  for (size_t i = 0; i < keys.size(); ++i) (*ok)[i] = good[i] != 0;
  if (!keys.empty() && n_ok.load() == 0)
    return Status::Error(reader_->path() + ": no brick of the batch could be read");
  return Status::Ok();
}

Status FaultInjectingSource::Fetch(const std::vector<BrickKey>& keys, uint8_t* out,
                                   std::vector<bool>* ok) {
  if (down) {
    ok->assign(keys.size(), false);
    return Status::Error("brick source is down (injected)");
  }
  Status s = inner_->Fetch(keys, out, ok);
  for (size_t i = 0; i < keys.size(); ++i) {
    if (keys[i].level < fail_level_below) (*ok)[i] = false;
    if ((*ok)[i]) ++fetched;
  }
  return s;
}

}  // namespace gvx
