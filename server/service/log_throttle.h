// LogThrottle: for log lines about events that can come in floods (refused streams, a busy
// brick store): counts the events and says when a line is due, at most one every `period` (the
// first event's at once), with the count since the last line. Not thread-safe: the caller holds
// its own lock.
#pragma once

#include <chrono>
#include <cstdint>

namespace gvx {

class LogThrottle {
 public:
  using Clock = std::chrono::steady_clock;
  explicit LogThrottle(Clock::duration period) : period_(period) {}

  // Counts one event. Returns the events since the last line, this one included, when a line
  // is due now (and starts a new period), else 0.
  uint64_t Count() {
    ++count_;
    const Clock::time_point now = Clock::now();
    if (logged_ != Clock::time_point{} && now - logged_ < period_) return 0;
    logged_ = now;
    const uint64_t n = count_;
    count_ = 0;
    return n;
  }

 private:
  Clock::duration period_;
  uint64_t count_ = 0;            // events since the last line
  Clock::time_point logged_{};    // when the last line was due; none yet
};

}  // namespace gvx
