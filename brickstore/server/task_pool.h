// TaskPool: a fixed set of worker threads running queued closures, for the brick store's
// parallel reads (many concurrent streams share one pool, unlike gvx::ThreadPool's one
// ParallelFor at a time). Submit() is thread-safe; the destructor drains the queue and joins.
#pragma once

#include <condition_variable>
#include <deque>
#include <functional>
#include <future>
#include <mutex>
#include <thread>
#include <vector>

namespace gvx {

class TaskPool {
 public:
  explicit TaskPool(int threads);
  ~TaskPool();
  TaskPool(const TaskPool&) = delete;
  TaskPool& operator=(const TaskPool&) = delete;

  int size() const { return int(workers_.size()); }

  // Queues f; the future becomes ready when it has run.
  template <typename F>
  auto Submit(F f) -> std::future<decltype(f())> {
    using R = decltype(f());
    auto task = std::make_shared<std::packaged_task<R()>>(std::move(f));
    std::future<R> fut = task->get_future();
    Enqueue([task] { (*task)(); });
    return fut;
  }

 private:
  void Enqueue(std::function<void()> f);
  void Loop();

  std::vector<std::thread> workers_;
  std::mutex mu_;
  std::condition_variable cv_;
  std::deque<std::function<void()>> queue_;
  bool stop_ = false;
};

}  // namespace gvx
