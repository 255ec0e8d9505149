// Security helpers; see auth.h.
#include "brickstore/server/auth.h"

#include <arpa/inet.h>
#include <fcntl.h>
#include <limits.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <unistd.h>

#include <cerrno>
#include <cstdint>
#include <cstring>

#if GVX_TLS_PAIR_CHECK  // OpenSSL, which gRPC is built on and links (Debian); see CMakeLists.txt
#include <openssl/bio.h>
#include <openssl/err.h>
#include <openssl/evp.h>
#include <openssl/pem.h>
#include <openssl/x509.h>
#endif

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

namespace {

constexpr char kUnix[] = "unix:", kUnixAbstract[] = "unix-abstract:";
// The longest path (or abstract name) a unix socket address holds: sun_path less its NUL.
constexpr size_t kMaxUnixPath = sizeof(sockaddr_un::sun_path) - 1;

bool StartsWith(const std::string& s, const char* prefix) { return s.rfind(prefix, 0) == 0; }

// The socket path (or abstract name) of a unix `listen`: what follows the prefix, with the
// leading slashes of "unix:///PATH" made one (the same file; gRPC 1.51 binds the path as given).
std::string UnixPath(const std::string& listen) {
  if (StartsWith(listen, kUnixAbstract)) return listen.substr(sizeof kUnixAbstract - 1);
  std::string path = listen.substr(sizeof kUnix - 1);
  if (StartsWith(path, "//")) path.erase(0, path.find_first_not_of('/') - 1);
  return path;
}

}  // namespace

Status CheckListenAddress(const std::string& listen) {
  if (StartsWith(listen, kUnix) || StartsWith(listen, kUnixAbstract)) {
    const std::string what = "--listen " + listen.substr(0, 256) + ": ";
    if (StartsWith(listen, "unix://") && !StartsWith(listen, "unix:///"))
      return Status::Error(what + "a unix socket address names no host (unix:PATH or "
                           "unix:///PATH)");
    const std::string path = UnixPath(listen);
    if (path.empty()) return Status::Error(what + "names no path");
    if (path.find_first_of("%?#") != std::string::npos)
      return Status::Error(what + "'%', '?' and '#' are URI syntax to gRPC, which would bind "
                           "another socket than the path names; choose a path without them");
    // As given: that is what gRPC binds ("///tmp/x" for "unix:///tmp/x").
    const size_t bound = listen.size() - (StartsWith(listen, kUnix) ? sizeof kUnix
                                                                     : sizeof kUnixAbstract) + 1;
    if (bound > kMaxUnixPath)
      return Status::Error(what + "a unix socket path holds at most " +
                           std::to_string(kMaxUnixPath) + " bytes, not " + std::to_string(bound));
    return Status::Ok();
  }
  const size_t colon = listen.rfind(':');
  const std::string port = colon == std::string::npos ? "" : listen.substr(colon + 1);
  bool ok = colon != std::string::npos && !port.empty() && port.size() <= 5;
  for (char c : port) ok = ok && c >= '0' && c <= '9';
  if (!ok || std::stoul(port) > 65535)
    return Status::Error("--listen " + listen.substr(0, 256) +
                         ": wants HOST:PORT, [IPv6]:PORT or unix:PATH, PORT in [0, 65535]");
  return Status::Ok();
}

std::string ListeningEndpoint(const std::string& listen, int bound_port) {
  if (StartsWith(listen, kUnixAbstract)) return "abstract unix socket " + UnixPath(listen);
  if (!StartsWith(listen, kUnix)) return listen + " port " + std::to_string(bound_port);
  std::string path = UnixPath(listen);
  char cwd[PATH_MAX];
  if (path[0] != '/' && getcwd(cwd, sizeof cwd)) path = std::string(cwd) + "/" + path;
  return "unix socket " + path;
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

Status ReadSmallFile(const std::string& what, const std::string& path, std::string* out) {
  constexpr size_t kMaxBytes = 1 << 20;  // a certificate chain, a key or a token is far less
  // O_NONBLOCK: a FIFO under the name would block the open until a writer came.
  const int fd = open(path.c_str(), O_RDONLY | O_CLOEXEC | O_NONBLOCK);
  if (fd < 0)
    return Status::Error("cannot read " + what + " " + path + ": " + std::strerror(errno));
  struct stat st;
  if (fstat(fd, &st) != 0) {
    const int e = errno;
    close(fd);
    return Status::Error("cannot read " + what + " " + path + ": " + std::strerror(e));
  }
  if (!S_ISREG(st.st_mode)) {
    close(fd);
    return Status::Error(what + " " + path + " is not a regular file" +
                         (S_ISDIR(st.st_mode) ? " (a folder)" : ""));
  }
  out->clear();
  char buf[8192];
  for (;;) {
    const ssize_t r = read(fd, buf, sizeof buf);
    if (r < 0 && errno == EINTR) continue;
    if (r < 0) {
      const int e = errno;
      close(fd);
      return Status::Error("cannot read " + what + " " + path + ": " + std::strerror(e));
    }
    if (r == 0) break;
    out->append(buf, size_t(r));
    if (out->size() > kMaxBytes) {
      close(fd);
      return Status::Error(what + " " + path + " is over 1 MiB");
    }
  }
  close(fd);
  return Status::Ok();
}

Status ReadPemFile(const std::string& what, const std::string& path, std::string* out) {
  GVX_RETURN_IF_ERROR(ReadSmallFile(what, path, out));
  // gRPC takes any bytes here and fails only when it builds the server (which then said
  // "cannot listen") or the first connection, without naming the file.
  if (out->find("-----BEGIN ") == std::string::npos)
    return Status::Error(what + " " + path + (out->empty() ? " is empty" : " is not PEM") +
                         " (no -----BEGIN line; openssl converts a DER file to PEM)");
  return Status::Ok();
}

Status ReadTokenFile(const std::string& what, const std::string& path, std::string* token) {
  std::string text;
  GVX_RETURN_IF_ERROR(ReadSmallFile(what, path, &text));
  const std::string line = text.substr(0, text.find('\n'));
  size_t b = line.find_first_not_of(" \t\r\n");
  size_t e = line.find_last_not_of(" \t\r\n");
  std::string t = b == std::string::npos ? std::string() : line.substr(b, e - b + 1);
  const std::string file = what + " " + path;
  if (t.empty()) return Status::Error(file + " is empty");
  if (t.size() < 16)
    return Status::Error("token in " + file + " is shorter than 16 characters; use a random one");
  // Clients send it as an HTTP/2 header value, which holds printable ASCII only: a token with
  // any other byte (UTF-8, a control character) was accepted here and then matched no call,
  // since no client can send it. The byte itself is not named, to keep the token out of logs.
  for (size_t i = 0; i < t.size(); ++i)
    if (t[i] < ' ' || t[i] > '~')
      return Status::Error("token in " + file + " holds a byte that is not printable ASCII (at " +
                           "character " + std::to_string(i + 1) + "); clients cannot send it");
  *token = t;
  return Status::Ok();
}

Status CheckListenPolicy(const std::string& listen, bool require_auth, bool tls, bool have_token,
                         bool have_client_ca, bool insecure, std::string* warning) {
  warning->clear();
  const bool loopback = IsLoopbackAddress(listen);
  const bool clients_known = have_token || (tls && have_client_ca);
  if (!((!loopback || require_auth) && !(tls && clients_known))) return Status::Ok();
  if (!insecure)
    return Status::Error("refusing to listen on " + listen +
                         " without TLS and client authentication: " +
                         (loopback ? "--require-auth" : "a non-loopback address") +
                         " needs --tls-cert, --tls-key and --token-file or --tls-client-ca "
                         "(mutual TLS), or --insecure to accept the risk explicitly");
  *warning = "WARNING: --insecure: serving " + listen + " without " + (tls ? "" : "TLS") +
             ((!tls && !clients_known) ? " and " : "") +
             (clients_known ? "" : "a token or client certificates");
  return Status::Ok();
}

grpc::Status CheckCallAuth(const grpc::ServerContext* ctx, const std::string& token,
                           bool require_client_cert) {
  if (require_client_cert) {
    std::shared_ptr<const grpc::AuthContext> auth = ctx->auth_context();
    if (!auth || !auth->IsPeerAuthenticated())
      return grpc::Status(grpc::StatusCode::UNAUTHENTICATED, "a verified client certificate is required");
  }
  if (token.empty()) return grpc::Status::OK;
  const auto& md = ctx->client_metadata();
  bool ok = false;
  auto range = md.equal_range("authorization");
  for (auto it = range.first; it != range.second; ++it)
    ok |= BearerMatches(std::string(it->second.data(), it->second.size()), token);
  if (!ok) return grpc::Status(grpc::StatusCode::UNAUTHENTICATED, "missing or invalid bearer token");
  return grpc::Status::OK;
}

bool CanCheckKeyPair() { return GVX_TLS_PAIR_CHECK; }

#if GVX_TLS_PAIR_CHECK
namespace {

// No passphrase, and never a prompt on the terminal (OpenSSL's default callback asks for one):
// gRPC loads the key with an empty one too, so an encrypted key cannot serve either way.
int NoPassphrase(char*, int, int, void*) { return 0; }

}  // namespace

Status CheckKeyPair(const std::string& cert_what, const std::string& cert_file,
                    const std::string& cert_pem, const std::string& key_what,
                    const std::string& key_file, const std::string& key_pem) {
  // PEM files are at most 1 MiB (ReadSmallFile), so their sizes fit an int.
  BIO* cert_bio = BIO_new_mem_buf(cert_pem.data(), int(cert_pem.size()));
  // As gRPC reads them: the leaf with PEM_read_bio_X509_AUX (a TRUSTED CERTIFICATE too), the
  // key with PEM_read_bio_PrivateKey.
  X509* cert = cert_bio ? PEM_read_bio_X509_AUX(cert_bio, nullptr, NoPassphrase, nullptr) : nullptr;
  BIO_free(cert_bio);
  BIO* key_bio = BIO_new_mem_buf(key_pem.data(), int(key_pem.size()));
  EVP_PKEY* key =
      key_bio ? PEM_read_bio_PrivateKey(key_bio, nullptr, NoPassphrase, nullptr) : nullptr;
  BIO_free(key_bio);
  // The leaf, the chain's first certificate, is the one whose key the server must hold.
  const bool match = cert && key && X509_check_private_key(cert, key) == 1;
  X509_free(cert);
  EVP_PKEY_free(key);
  ERR_clear_error();  // OpenSSL's error queue is per thread, and gRPC reads it after its calls
  if (!cert)
    return Status::Error(cert_what + " " + cert_file +
                         " holds no PEM certificate (-----BEGIN CERTIFICATE-----)");
  if (!key)
    return Status::Error(key_what + " " + key_file +
                         " holds no PEM private key that can be read without a passphrase "
                         "(an encrypted key cannot be used)");
  if (!match)
    return Status::Error(key_what + " " + key_file + " does not match " + cert_what + " " +
                         cert_file + " (it is not the private key of that certificate)");
  return Status::Ok();
}
#else
Status CheckKeyPair(const std::string&, const std::string&, const std::string&, const std::string&,
                    const std::string&, const std::string&) {
  return Status::Ok();  // gRPC refuses a pair that does not match, without naming the files
}
#endif

std::string CannotListenHint(const ServerSecurityFlags& f) {
  if (f.cert_file.empty() || CanCheckKeyPair()) return "";
  return " (if gRPC's errors above are about the TLS credentials: --tls-cert " + f.cert_file +
         " and --tls-key " + f.key_file + " may not be a matching certificate and key)";
}

Status ServerCredentialsFromFiles(const std::string& cert_file, const std::string& key_file,
                                  const std::string& client_ca_file,
                                  std::shared_ptr<grpc::ServerCredentials>* out) {
  if (cert_file.empty()) {
    if (!client_ca_file.empty()) return Status::Error("--tls-client-ca needs --tls-cert and --tls-key");
    *out = grpc::InsecureServerCredentials();
    return Status::Ok();
  }
  grpc::SslServerCredentialsOptions opts;
  grpc::SslServerCredentialsOptions::PemKeyCertPair pair;
  GVX_RETURN_IF_ERROR(ReadPemFile("--tls-cert", cert_file, &pair.cert_chain));
  GVX_RETURN_IF_ERROR(ReadPemFile("--tls-key", key_file, &pair.private_key));
  // gRPC refuses a key that is not the certificate's only when the server is built, logging
  // "Invalid private key" without a file name; the server then said only "cannot listen".
  GVX_RETURN_IF_ERROR(CheckKeyPair("--tls-cert", cert_file, pair.cert_chain, "--tls-key", key_file,
                                   pair.private_key));
  opts.pem_key_cert_pairs.push_back(pair);
  if (!client_ca_file.empty()) {
    GVX_RETURN_IF_ERROR(ReadPemFile("--tls-client-ca", client_ca_file, &opts.pem_root_certs));
    opts.client_certificate_request = GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY;
  }
  *out = grpc::SslServerCredentials(opts);
  return Status::Ok();
}

Status ChannelCredentialsFromFiles(const std::string& ca_file, const std::string& cert_file,
                                   const std::string& key_file,
                                   std::shared_ptr<grpc::ChannelCredentials>* out) {
  if (cert_file.empty() != key_file.empty())
    return Status::Error("a client certificate needs both its certificate and its key file");
  if (ca_file.empty() && cert_file.empty()) {
    *out = grpc::InsecureChannelCredentials();
    return Status::Ok();
  }
  grpc::SslCredentialsOptions o;
  // Named by the render node's flags (its only caller), as the servers' own are: "the CA
  // file" did not say which of the node's CAs (--tls-client-ca, --brickstore-ca) it was.
  if (!ca_file.empty())
    GVX_RETURN_IF_ERROR(ReadPemFile("--brickstore-ca", ca_file, &o.pem_root_certs));
  if (!cert_file.empty()) {
    GVX_RETURN_IF_ERROR(
        ReadPemFile("--brickstore-client-cert", cert_file, &o.pem_cert_chain));
    GVX_RETURN_IF_ERROR(ReadPemFile("--brickstore-client-key", key_file, &o.pem_private_key));
    // A pair that does not match fails only in each TLS handshake with the server.
    GVX_RETURN_IF_ERROR(CheckKeyPair("--brickstore-client-cert", cert_file, o.pem_cert_chain,
                                     "--brickstore-client-key", key_file, o.pem_private_key));
  }
  *out = grpc::SslCredentials(o);
  return Status::Ok();
}

Status SetUpServerSecurity(const ServerSecurityFlags& f, ServerSecurity* out) {
  GVX_RETURN_IF_ERROR(CheckListenAddress(f.listen));
  if (f.cert_file.empty() != f.key_file.empty())
    return Status::Error("--tls-cert and --tls-key go together");
  if (!f.client_ca_file.empty() && f.cert_file.empty())
    return Status::Error("--tls-client-ca needs --tls-cert and --tls-key");
  out->tls = !f.cert_file.empty();
  out->client_cert = !f.client_ca_file.empty();
  const bool have_token = !f.token_file.empty();
  GVX_RETURN_IF_ERROR(CheckListenPolicy(f.listen, f.require_auth, out->tls, have_token,
                                        out->client_cert, f.insecure, &out->warning));
  out->token.clear();
  if (have_token)
    GVX_RETURN_IF_ERROR(ReadTokenFile("--token-file", f.token_file, &out->token));
  return ServerCredentialsFromFiles(f.cert_file, f.key_file, f.client_ca_file, &out->creds);
}

}  // namespace gvx
