// ParallelFor on the CPU: a fixed pool of worker threads that runs f(i) for i in [begin, end)
// in chunks, the calling thread included. Nested calls from inside a worker run serially.
// One pool serves the whole process; ParallelFor itself is thread-safe.
#pragma once

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <mutex>
#include <thread>
#include <vector>

namespace gvx {

class ThreadPool {
 public:
  explicit ThreadPool(int threads);
  ~ThreadPool();
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;

  int size() const { return int(workers_.size()) + 1; }

  // Runs body(i) for every i in [begin, end); returns when all are done. `grain` is the chunk.
  void ParallelFor(int64_t begin, int64_t end, int64_t grain,
                   const std::function<void(int64_t)>& body);

  // The process-wide pool (hardware_concurrency threads unless SetDefaultThreads was called
  // before first use).
  static ThreadPool& Default();
  static void SetDefaultThreads(int threads);

 private:
  struct Job {
    int64_t begin, end, grain;
    const std::function<void(int64_t)>* body;
    std::atomic<int64_t> next;
    std::atomic<int> active;
  };
  void WorkerLoop();
  void RunChunks(Job* job);

  std::vector<std::thread> workers_;
  std::mutex mu_;
  std::condition_variable cv_, done_cv_;
  Job* job_ = nullptr;
  uint64_t generation_ = 0;
  bool stop_ = false;
  std::mutex run_mu_;  // one ParallelFor at a time
};

inline void ParallelFor(int64_t begin, int64_t end, const std::function<void(int64_t)>& body,
                        int64_t grain = 1) {
  ThreadPool::Default().ParallelFor(begin, end, grain, body);
}

}  // namespace gvx
