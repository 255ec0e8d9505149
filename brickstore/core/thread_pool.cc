// ThreadPool implementation: workers wait on a generation counter; each ParallelFor publishes
// one Job whose chunks are claimed with an atomic counter.
#include "brickstore/core/thread_pool.h"

namespace gvx {
namespace {
int g_default_threads = 0;
thread_local bool t_in_worker = false;
}  // namespace

ThreadPool::ThreadPool(int threads) {
  if (threads < 1) threads = 1;
  for (int i = 1; i < threads; ++i) workers_.emplace_back([this] { WorkerLoop(); });
}

ThreadPool::~ThreadPool() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_ = true;
  }
  cv_.notify_all();
  for (auto& t : workers_) t.join();
}

ThreadPool& ThreadPool::Default() {
  static ThreadPool pool(g_default_threads > 0
                             ? g_default_threads
                             : std::max(1, int(std::thread::hardware_concurrency())));
  return pool;
}

void ThreadPool::SetDefaultThreads(int threads) { g_default_threads = threads; }

void ThreadPool::RunChunks(Job* job) {
  for (;;) {
    int64_t start = job->next.fetch_add(job->grain);
    if (start >= job->end) break;
    int64_t stop = std::min(job->end, start + job->grain);
    for (int64_t i = start; i < stop; ++i) (*job->body)(i);
  }
}

void ThreadPool::WorkerLoop() {
  t_in_worker = true;
  uint64_t seen = 0;
  for (;;) {
    Job* job;
    {
      std::unique_lock<std::mutex> lock(mu_);
      cv_.wait(lock, [&] { return stop_ || (job_ != nullptr && generation_ != seen); });
      if (stop_) return;
      seen = generation_;
      job = job_;
      job->active.fetch_add(1);
    }
    RunChunks(job);
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (job->active.fetch_sub(1) == 1) done_cv_.notify_all();
    }
  }
}

void ThreadPool::ParallelFor(int64_t begin, int64_t end, int64_t grain,
                             const std::function<void(int64_t)>& body) {
  if (end <= begin) return;
  if (grain < 1) grain = 1;
  if (workers_.empty() || t_in_worker || end - begin <= grain) {
    for (int64_t i = begin; i < end; ++i) body(i);
    return;
  }
  std::lock_guard<std::mutex> run_lock(run_mu_);
  Job job;
  job.begin = begin;
  job.end = end;
  job.grain = grain;
  job.body = &body;
  job.next.store(begin);
  job.active.store(0);
  {
    std::lock_guard<std::mutex> lock(mu_);
    job_ = &job;
    ++generation_;
  }
  cv_.notify_all();
  bool was_worker = t_in_worker;
  t_in_worker = true;  // nested calls inside body run serially
  RunChunks(&job);
  t_in_worker = was_worker;
  std::unique_lock<std::mutex> lock(mu_);
  job_ = nullptr;  // no new worker joins after this
  done_cv_.wait(lock, [&] { return job.active.load() == 0; });
}

}  // namespace gvx
