// Security helpers of the brick store server and the render node: is a listen address
// loopback-only, the listening policy both apply, the constant-time bearer-token check, the
// per-call check (token and/or verified client certificate), TLS credentials from PEM files
// (server side with optional mutual TLS, client side with an optional client certificate), and
// reading token and key files. Pure functions; thread-safe.
#pragma once

#include <grpcpp/grpcpp.h>

#include <memory>
#include <string>

#include "brickstore/core/status.h"

namespace gvx {

// True when `listen` ("HOST:PORT", "[V6]:PORT", "unix:PATH") only accepts connections from
// this machine: 127.0.0.0/8, ::1, "localhost", or a unix socket. Anything else (0.0.0.0, [::],
// a host name, an interface address) counts as non-loopback.
bool IsLoopbackAddress(const std::string& listen);

// Whether `listen` names its port, or a unix socket that the listening line can name.
// "unix:PATH" and "unix-abstract:NAME" need a PATH (NAME) of 1 to 107 bytes (a socket
// address's), without '%', '?' or '#' (gRPC reads these addresses as URIs: it binds
// /tmp/gvxA.sock for "unix:/tmp/gvx%41.sock"), and "unix://" only as "unix:///PATH" (no host).
// Anything else must end in ":PORT", PORT decimal in [0, 65535]. gRPC itself takes "127.0.0.1"
// as port 443 and 99999 as 99999 mod 65536, so a typo listened on an unexpected port.
Status CheckListenAddress(const std::string& listen);

// What the servers' listening line says they listen on, for a `listen` that passed
// CheckListenAddress and the port gRPC reported bound: "HOST:PORT port N" on TCP (the form
// scripts parse; N is the real port, for ":0"), "unix socket PATH" (PATH absolute: a relative
// one is taken in the working folder, as gRPC binds it) or "abstract unix socket NAME". gRPC
// reports port 1 for any unix socket, which the line used to print as "port 1".
std::string ListeningEndpoint(const std::string& listen, int bound_port);

// Compares a and b in time that depends only on their lengths (not on where they differ).
bool ConstantTimeEquals(const std::string& a, const std::string& b);

// Checks the value of an `authorization` metadata entry against the expected token: it must be
// "Bearer " + token. Constant-time in the token's contents.
bool BearerMatches(const std::string& header_value, const std::string& token);

// Reads a token file (ReadSmallFile's errors): its first line, surrounding whitespace removed.
// Refuses an empty token, one shorter than 16 characters (too easy to guess) and one with a byte
// that is not printable ASCII. Errors name the file by `what`, the flag that gave it
// ("--token-file", gvx-render's "--brickstore-token-file"), and its path, as the PEM files' do;
// the token never enters the message.
Status ReadTokenFile(const std::string& what, const std::string& path, std::string* token);

// The listening policy: a non-loopback address, or require_auth, needs TLS and a way to
// authenticate clients: a bearer token, or client certificates (mutual TLS, have_client_ca),
// or both; unless `insecure` accepts the risk explicitly. Returns the refusal (the server then
// exits); sets *warning (else clears it) when --insecure lets an unprotected listen through.
Status CheckListenPolicy(const std::string& listen, bool require_auth, bool tls, bool have_token,
                         bool have_client_ca, bool insecure, std::string* warning);

// The per-call check of both servers. Each configured credential is required: with
// require_client_cert the TLS handshake must have verified a client certificate (gRPC already
// refuses the connection otherwise; this re-checks the call's peer), with a non-empty token the
// call must carry `authorization: Bearer <token>`. UNAUTHENTICATED otherwise (the message
// names what is missing, never the token).
grpc::Status CheckCallAuth(const grpc::ServerContext* ctx, const std::string& token,
                           bool require_client_cert);

// Server credentials from PEM files: plaintext when cert_file is empty; TLS with the
// certificate chain and key otherwise; with client_ca_file also mutual TLS (every client must
// present a certificate that verifies against that CA, or the handshake fails). The key must
// be the chain's first certificate's (CheckKeyPair).
Status ServerCredentialsFromFiles(const std::string& cert_file, const std::string& key_file,
                                  const std::string& client_ca_file,
                                  std::shared_ptr<grpc::ServerCredentials>* out);

// Client channel credentials from PEM files: plaintext when all three are empty; otherwise TLS
// trusting ca_file (the system's roots when empty) and, with cert_file and key_file, presenting
// that client certificate (for a server with mutual TLS), whose key must match it
// (CheckKeyPair). Errors name the files by gvx-render's flags (--brickstore-ca,
// --brickstore-client-cert, --brickstore-client-key), as docs/protocol.md says.
Status ChannelCredentialsFromFiles(const std::string& ca_file, const std::string& cert_file,
                                   const std::string& key_file,
                                   std::shared_ptr<grpc::ChannelCredentials>* out);

// Whether the PEM certificate chain `cert_pem` (from `cert_what` `cert_file`, e.g.
// "--tls-cert" and its path) holds a certificate and `key_pem` an unencrypted private key, and
// that key is the private key of the chain's first certificate: an error naming both files
// otherwise. Parsed and compared by OpenSSL, the library gRPC is built on, so that only
// builds on a gRPC that links OpenSSL check (CanCheckKeyPair; elsewhere this returns Ok and
// gRPC refuses a bad pair when the server is built, without naming the files).
Status CheckKeyPair(const std::string& cert_what, const std::string& cert_file,
                    const std::string& cert_pem, const std::string& key_what,
                    const std::string& key_file, const std::string& key_pem);
bool CanCheckKeyPair();

// The security flags both servers take, and what they come to.
struct ServerSecurityFlags {
  std::string listen, cert_file, key_file, client_ca_file, token_file;
  bool require_auth = false, insecure = false;
};
struct ServerSecurity {
  std::shared_ptr<grpc::ServerCredentials> creds;
  std::string token;         // "" = no bearer token
  bool tls = false;
  bool client_cert = false;  // mutual TLS: calls need a verified client certificate
  std::string warning;       // set when --insecure lets an unprotected listen through
};
// Checks the flags together (--tls-cert with --tls-key, --tls-client-ca only with TLS, the
// listening policy), reads the token file and builds the credentials. The error is the message
// for the user (the server then exits with 2).
Status SetUpServerSecurity(const ServerSecurityFlags& flags, ServerSecurity* out);

// What a server adds to its "cannot listen on ADDR" line when gRPC did not build it: where the
// certificate and key could not be compared beforehand (!CanCheckKeyPair) and TLS is on, that
// they may not match, naming both files; "" otherwise.
std::string CannotListenHint(const ServerSecurityFlags& flags);

// The whole of a regular file of at most 1 MiB (a token, key or certificate), or an error that
// names `what` (e.g. the flag that gave it), the path and the cause ("Permission denied", "is
// not a regular file (a folder)"); never the file's contents.
Status ReadSmallFile(const std::string& what, const std::string& path, std::string* out);

// ReadSmallFile for a PEM file (TLS certificate, key or CA), which must hold a "-----BEGIN "
// line: an empty or DER file is refused here, naming it, where gRPC would fail only when the
// server is built ("cannot listen") or at the first connection.
Status ReadPemFile(const std::string& what, const std::string& path, std::string* out);

}  // namespace gvx
