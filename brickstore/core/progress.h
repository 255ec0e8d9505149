// Progress of a long tool run (gvx-prefilter's, gvx-phantom's) on stderr. On a terminal a bar
// redrawn in place; elsewhere (a log file, a pipe) a plain line at each tenth, so that a log
// shows how far a long run got in ten lines, not a hundred \r-joined ones. The last stage
// (writing an index, fsync, rename: seconds on a large file) is named, on the bar's line or on
// a line of its own, so that a bar at 100% does not look hung. Off, it prints nothing.
// One Progress is used by one thread at a time.
#pragma once

#include <cstdint>
#include <string>

namespace gvx {

class Progress {
 public:
  // `tool` starts each plain line ("gvx-prefilter"); `label` names the bar ("pre-filter").
  Progress(bool on, std::string tool, std::string label);
  ~Progress() { Done(); }
  Progress(const Progress&) = delete;
  Progress& operator=(const Progress&) = delete;

  // `done` of `total` slices. A plain line is written when `done` first reaches a new tenth
  // (fewer than ten where one call jumps over several).
  void Update(uint64_t done, uint64_t total);
  // The final stage begins: `what` ("writing the brick index and syncing") follows the bar,
  // or is a plain line "TOOL: WHAT".
  void Stage(const std::string& what);
  // Ends the bar's line, before any other stderr output; later calls and the destructor add
  // nothing, and the Progress is off from then on.
  void Done();

 private:
  void DrawBar(const char* suffix);

  bool on_, tty_;
  std::string tool_, label_;
  int last_ = -1;  // the last percentage drawn or tenth logged
};

}  // namespace gvx
