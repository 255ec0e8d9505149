// Small checks the command-line tools share: a number option's text, and whether an output
// names an input.
#pragma once

#include <sys/stat.h>

#include <cmath>
#include <cstdlib>
#include <string>

namespace gvx {

// Whether `t` is one finite decimal number and nothing else: digits, a sign, a point and an
// exponent only (strtod alone also takes leading spaces, hexadecimal such as "0x10", and
// "inf"); its value in *x.
inline bool DecimalNumber(const std::string& t, double* x) {
  if (t.empty() || t.find_first_not_of("0123456789+-.eE") != std::string::npos) return false;
  char* end = nullptr;
  *x = std::strtod(t.c_str(), &end);
  return *end == '\0' && std::isfinite(*x);
}

// Whether `a` and `b` name one existing file (the same inode: another spelling, a link).
inline bool SameFile(const std::string& a, const std::string& b) {
  struct stat sa, sb;
  return stat(a.c_str(), &sa) == 0 && stat(b.c_str(), &sb) == 0 && sa.st_dev == sb.st_dev &&
         sa.st_ino == sb.st_ino;
}

}  // namespace gvx
