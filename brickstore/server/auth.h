// Security helpers of the brick store server and the render node: is a listen address
// loopback-only, the listening policy both apply, the constant-time bearer-token check, and
// reading token and key files. Pure functions; thread-safe.
#pragma once

#include <string>

#include "brickstore/core/status.h"

namespace gvx {

// True when `listen` ("HOST:PORT", "[V6]:PORT", "unix:PATH") only accepts connections from
// this machine: 127.0.0.0/8, ::1, "localhost", or a unix socket. Anything else (0.0.0.0, [::],
// a host name, an interface address) counts as non-loopback.
bool IsLoopbackAddress(const std::string& listen);

// Compares a and b in time that depends only on their lengths (not on where they differ).
bool ConstantTimeEquals(const std::string& a, const std::string& b);

// Checks the value of an `authorization` metadata entry against the expected token: it must be
// "Bearer " + token. Constant-time in the token's contents.
bool BearerMatches(const std::string& header_value, const std::string& token);

// Reads a token file: its first line, surrounding whitespace removed. Refuses an empty token,
// and one shorter than 16 characters (too easy to guess). The token never enters the message.
Status ReadTokenFile(const std::string& path, std::string* token);

// The listening policy: a non-loopback address, or require_auth, needs TLS and a bearer token
// unless `insecure` accepts the risk explicitly. Returns the refusal (the server then exits);
// sets *warning (else clears it) when --insecure lets an unprotected listen through.
Status CheckListenPolicy(const std::string& listen, bool require_auth, bool tls, bool have_token,
                         bool insecure, std::string* warning);

// The whole of a file (TLS keys and certificates). False if it cannot be read.
bool ReadWholeFile(const std::string& path, std::string* out);

}  // namespace gvx
