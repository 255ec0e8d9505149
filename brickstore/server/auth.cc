// Security helpers; see auth.h.
#include "brickstore/server/auth.h"

#include <arpa/inet.h>

#include <cstdint>
#include <fstream>
#include <sstream>

namespace gvx {

bool IsLoopbackAddress(const std::string& listen) {
  if (listen.rfind("unix:", 0) == 0) return true;
  std::string host;
  if (!listen.empty() && listen[0] == '[') {
    size_t close = listen.find(']');
    if (close == std::string::npos) return false;
    host = listen.substr(1, close - 1);
  } else {
    size_t colon = listen.rfind(':');
    host = colon == std::string::npos ? listen : listen.substr(0, colon);
    if (host.find(':') != std::string::npos) return false;  // bare IPv6 without brackets
  }
  if (host == "localhost") return true;
  in_addr v4;
  if (inet_pton(AF_INET, host.c_str(), &v4) == 1) {
    return (ntohl(v4.s_addr) >> 24) == 127;
  }
  in6_addr v6;
  if (inet_pton(AF_INET6, host.c_str(), &v6) == 1) {
    static const uint8_t kLoop[16] = {0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1};
    for (int i = 0; i < 16; ++i)
      if (v6.s6_addr[i] != kLoop[i]) return false;
    return true;
  }
  return false;
}

bool ConstantTimeEquals(const std::string& a, const std::string& b) {
  // Walk the longer length so that the time does not reveal a matching prefix; a length
  // difference is folded into the result instead of returning early.
  size_t n = a.size() > b.size() ? a.size() : b.size();
  volatile uint8_t diff = uint8_t(a.size() != b.size());
  for (size_t i = 0; i < n; ++i) {
    uint8_t x = i < a.size() ? uint8_t(a[i]) : 0;
    uint8_t y = i < b.size() ? uint8_t(b[i]) : 0;
    diff = diff | uint8_t(x ^ y);
  }
  return diff == 0;
}

bool BearerMatches(const std::string& header_value, const std::string& token) {
  static const std::string kPrefix = "Bearer ";
  if (token.empty()) return false;
  if (header_value.size() < kPrefix.size()) return false;
  bool prefix_ok = header_value.compare(0, kPrefix.size(), kPrefix) == 0;
  bool token_ok = ConstantTimeEquals(header_value.substr(kPrefix.size()), token);
  return prefix_ok & token_ok;
}

Status ReadTokenFile(const std::string& path, std::string* token) {
  std::ifstream in(path);
  if (!in) return Status::Error("cannot read token file " + path);
  std::string line;
  std::getline(in, line);
  size_t b = line.find_first_not_of(" \t\r\n");
  size_t e = line.find_last_not_of(" \t\r\n");
  std::string t = b == std::string::npos ? std::string() : line.substr(b, e - b + 1);
  if (t.empty()) return Status::Error("token file " + path + " is empty");
  if (t.size() < 16)
    return Status::Error("token in " + path + " is shorter than 16 characters; use a random one");
  *token = t;
  return Status::Ok();
}

Status CheckListenPolicy(const std::string& listen, bool require_auth, bool tls, bool have_token,
                         bool insecure, std::string* warning) {
  warning->clear();
  const bool loopback = IsLoopbackAddress(listen);
  if (!((!loopback || require_auth) && !(tls && have_token))) return Status::Ok();
  if (!insecure)
    return Status::Error("refusing to listen on " + listen +
                         " without TLS and a bearer token: " +
                         (loopback ? "--require-auth" : "a non-loopback address") +
                         " needs --tls-cert, --tls-key and --token-file (or --insecure to "
                         "accept the risk explicitly)");
  *warning = "WARNING: --insecure: serving " + listen + " without " + (tls ? "" : "TLS") +
             ((!tls && !have_token) ? " and " : "") + (have_token ? "" : "a token");
  return Status::Ok();
}

bool ReadWholeFile(const std::string& path, std::string* out) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return false;
  std::ostringstream ss;
  ss << in.rdbuf();
  *out = ss.str();
  return true;
}

}  // namespace gvx
