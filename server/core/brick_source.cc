// StoreBrickSource, FaultInjectingSource and the host-memory brick cache.
#include "server/core/brick_source.h"

#include <algorithm>
#include <atomic>
#include <cstring>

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

// The cache key: the brick's entry in the variant-major index, so a max and a mean brick of
// one position are two entries; level 0 is the same brick in every variant (one entry).
uint64_t HostBrickCache::CacheIndex(const PyramidGeometry& pyr, const BrickKey& key) {
  return pyr.EntryIndex(key.Canonical());
}

HostBrickCache::HostBrickCache(BrickSource* inner, uint64_t budget_bytes)
    : inner_(inner), bb_(inner->brick_bytes()) {
  const uint64_t n = bb_ ? budget_bytes / bb_ : 0;
  capacity_ = uint32_t(std::min<uint64_t>(n, kNil - 1));
  // Default-initialised: pages are touched (and count against RSS) only when a brick lands.
  if (capacity_) data_.reset(new uint8_t[size_t(capacity_) * bb_]);
  slots_.resize(capacity_);
  free_.reserve(capacity_);
  for (uint32_t i = capacity_; i-- > 0;) free_.push_back(i);
  st_.capacity = capacity_;
}

void HostBrickCache::Unlink(uint32_t s) {
  Slot& e = slots_[s];
  if (e.prev != kNil) slots_[e.prev].next = e.next;
  else head_ = e.next;
  if (e.next != kNil) slots_[e.next].prev = e.prev;
  else tail_ = e.prev;
  e.prev = e.next = kNil;
}

void HostBrickCache::PushFront(uint32_t s) {
  Slot& e = slots_[s];
  e.prev = kNil;
  e.next = head_;
  if (head_ != kNil) slots_[head_].prev = s;
  head_ = s;
  if (tail_ == kNil) tail_ = s;
}

uint32_t HostBrickCache::TakeSlotLocked() {
  if (!free_.empty()) {
    const uint32_t s = free_.back();
    free_.pop_back();
    return s;
  }
  for (uint32_t s = tail_; s != kNil; s = slots_[s].prev) {
    if (slots_[s].pins) continue;  // being copied out right now
    Unlink(s);
    map_.erase(slots_[s].index);
    slots_[s].in_map = false;
    ++st_.evicted;
    --st_.resident;
    return s;
  }
  return kNil;
}

void HostBrickCache::UnpinLocked(uint32_t s) {
  if (slots_[s].pins) --slots_[s].pins;
}

bool HostBrickCache::Contains(const BrickKey& key) const {
  const PyramidGeometry& pyr = pyramid();
  if (!pyr.IsValid(key)) return false;
  std::lock_guard<std::mutex> lock(mu_);
  return map_.count(CacheIndex(pyr, key)) != 0;
}

HostBrickCache::Stats HostBrickCache::stats() const {
  std::lock_guard<std::mutex> lock(mu_);
  Stats s = st_;
  s.resident_bytes = s.resident * bb_;
  return s;
}

void HostBrickCache::ResetCounters() {
  std::lock_guard<std::mutex> lock(mu_);
  st_.hits = st_.misses = st_.inserted = st_.evicted = st_.not_cached = 0;
}

Status HostBrickCache::Fetch(const std::vector<BrickKey>& keys, uint8_t* out,
                             std::vector<bool>* ok) {
  const size_t n = keys.size();
  ok->assign(n, false);
  if (n == 0) return Status::Ok();
  const PyramidGeometry& pyr = pyramid();
  constexpr uint64_t kNoIndex = ~uint64_t(0);
  std::vector<uint64_t> index(n, kNoIndex);
  std::vector<uint32_t> hit_slot(n, kNil);
  std::vector<size_t> miss;
  {
    std::lock_guard<std::mutex> lock(mu_);
    for (size_t i = 0; i < n; ++i) {
      if (pyr.IsValid(keys[i])) index[i] = CacheIndex(pyr, keys[i]);
      auto it = index[i] == kNoIndex ? map_.end() : map_.find(index[i]);
      if (it == map_.end()) {
        miss.push_back(i);
        ++st_.misses;
        continue;
      }
      const uint32_t s = it->second;
      ++slots_[s].pins;
      Unlink(s);
      PushFront(s);
      hit_slot[i] = s;
      ++st_.hits;
    }
  }
  const size_t hits = n - miss.size();
  if (hits) {
    ParallelFor(0, int64_t(n), [&](int64_t i) {
      if (hit_slot[size_t(i)] != kNil)
        std::memcpy(out + size_t(i) * bb_, SlotData(hit_slot[size_t(i)]), bb_);
    }, 16);
    std::lock_guard<std::mutex> lock(mu_);
    for (size_t i = 0; i < n; ++i)
      if (hit_slot[i] != kNil) {
        UnpinLocked(hit_slot[i]);
        (*ok)[i] = true;
      }
  }
  if (miss.empty()) return Status::Ok();

  // The misses in one batch from the inner source; straight into `out` when nothing hit.
  std::vector<BrickKey> mkeys;
  mkeys.reserve(miss.size());
  for (size_t i : miss) mkeys.push_back(keys[i]);
  std::vector<uint8_t> tmp;
  uint8_t* dst = out;
  if (hits) {
    tmp.resize(miss.size() * bb_);
    dst = tmp.data();
  }
  std::vector<bool> mok;
  const Status s = inner_->Fetch(mkeys, dst, &mok);
  mok.resize(miss.size(), false);
  std::vector<uint32_t> fill(miss.size(), kNil);
  {
    std::lock_guard<std::mutex> lock(mu_);
    for (size_t j = 0; j < miss.size(); ++j) {
      if (!mok[j] || index[miss[j]] == kNoIndex || map_.count(index[miss[j]])) {
        ++st_.not_cached;  // failed (never cached), or another thread cached it meanwhile
        continue;
      }
      const uint32_t slot = TakeSlotLocked();
      if (slot == kNil) { ++st_.not_cached; continue; }
      slots_[slot].index = index[miss[j]];
      slots_[slot].pins = 1;  // not in the map or the LRU list until filled
      fill[j] = slot;
    }
  }
  ParallelFor(0, int64_t(miss.size()), [&](int64_t jj) {
    const size_t j = size_t(jj);
    if (!mok[j]) return;
    const uint8_t* b = dst + j * bb_;
    if (dst != out) std::memcpy(out + miss[j] * bb_, b, bb_);
    if (fill[j] != kNil) std::memcpy(SlotData(fill[j]), b, bb_);
  }, 16);
  {
    std::lock_guard<std::mutex> lock(mu_);
    for (size_t j = 0; j < miss.size(); ++j) {
      (*ok)[miss[j]] = mok[j];
      const uint32_t slot = fill[j];
      if (slot == kNil) continue;
      slots_[slot].pins = 0;
      if (!map_.emplace(slots_[slot].index, slot).second) {  // lost a race: keep the first
        free_.push_back(slot);
        ++st_.not_cached;
        continue;
      }
      slots_[slot].in_map = true;
      PushFront(slot);
      ++st_.inserted;
      ++st_.resident;
    }
  }
  if (!s.ok() && hits == 0) return s;
  return Status::Ok();
}

Status HostBrickCache::Prefetch(const std::vector<BrickKey>& keys, size_t batch) {
  batch = std::max<size_t>(1, batch);
  std::vector<BrickKey> todo;
  {
    const PyramidGeometry& pyr = pyramid();
    std::lock_guard<std::mutex> lock(mu_);
    for (const BrickKey& k : keys)
      if (pyr.IsValid(k) && !map_.count(CacheIndex(pyr, k))) todo.push_back(k);
  }
  std::vector<uint8_t> buf;
  std::vector<bool> ok;
  Status first_error = Status::Ok();
  for (size_t i = 0; i < todo.size(); i += batch) {
    std::vector<BrickKey> part(todo.begin() + i, todo.begin() + std::min(todo.size(), i + batch));
    buf.resize(part.size() * bb_);
    Status s = Fetch(part, buf.data(), &ok);
    if (!s.ok() && first_error.ok()) first_error = s;
  }
  return first_error;
}

}  // namespace gvx
