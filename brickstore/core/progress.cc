// Progress on stderr: a bar on a terminal, a line a tenth elsewhere (progress.h).
#include "brickstore/core/progress.h"

#include <unistd.h>

#include <cstdio>
#include <utility>

namespace gvx {

Progress::Progress(bool on, std::string tool, std::string label)
    : on_(on), tty_(on && isatty(2)), tool_(std::move(tool)), label_(std::move(label)) {}

void Progress::Update(uint64_t done, uint64_t total) {
  if (!on_ || total == 0) return;
  const int pct = int(done * 100 / total);
  if (!tty_) {
    if (pct / 10 == last_ / 10 || pct < 10) return;
    last_ = pct;
    std::fprintf(stderr, "%s: %d%% (slice %llu of %llu)\n", tool_.c_str(), pct / 10 * 10,
                 static_cast<unsigned long long>(done), static_cast<unsigned long long>(total));
    std::fflush(stderr);
    return;
  }
  if (pct == last_) return;
  last_ = pct;
  DrawBar("");
}

void Progress::Stage(const std::string& what) {
  if (!on_) return;
  if (tty_) {
    DrawBar((", " + what).c_str());
  } else {
    std::fprintf(stderr, "%s: %s\n", tool_.c_str(), what.c_str());
    std::fflush(stderr);
  }
}

void Progress::Done() {
  if (tty_) std::fprintf(stderr, "\n");
  tty_ = false;  // a second call adds nothing
  on_ = false;
}

void Progress::DrawBar(const char* suffix) {
  const int pct = last_ < 0 ? 0 : last_;
  const int bar = pct / 4;
  std::fprintf(stderr, "\r  %s [%.*s%*s] %3d%%%s", label_.c_str(), bar,
               "#########################", 25 - bar, "", pct, suffix);
  std::fflush(stderr);
}

}  // namespace gvx
