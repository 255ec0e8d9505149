// gvx-brickstore --root DIR [--listen 127.0.0.1:PORT] [--tls-cert F --tls-key F]
//   [--tls-client-ca F] [--token-file F] [--require-auth] [--insecure] [--max-keys N] [--max-streams N]
//   [--max-message-mb N] [--read-ahead-mb N] [--read-threads N] [--rescan-seconds S]
//   [--keepalive-time-ms MS] [--keepalive-timeout-ms MS] [--write-stall-timeout-ms MS]
//   [--log-requests]
// Serves the `.gvx` stores under DIR over gRPC (gvx.brickstore.v1 + grpc.health.v1).
//
// Security policy, checked before listening: a non-loopback address (or --require-auth) needs
// TLS (cert + key) and client authentication: a bearer token file, or client certificates
// verified against --tls-client-ca (mutual TLS), or both (then both are required); unless
// --insecure is given explicitly; otherwise the process exits with status 2 and says why. The
// token is never printed.
// A stream holds one of --max-streams slots until it ends. A client whose host vanished (no FIN,
// no RST) is found by keepalive pings: the server pings every --keepalive-time-ms and drops a
// connection whose ping is not answered within --keepalive-timeout-ms, which ends its streams
// and gives their slots back. A client that is there (it answers pings) but reads nothing is
// ended instead once a stream write, or a unary call's answer, has been blocked (flow control
// full) for --write-stall-timeout-ms (DEADLINE_EXCEEDED, one log line naming the method), which
// frees the call's thread and the stream's slot.
// The main thread waits for SIGINT/SIGTERM (rescanning the root every --rescan-seconds), then
// marks health NOT_SERVING and shuts down with a grace period.
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <grpcpp/resource_quota.h>
#include <signal.h>
#include <sys/resource.h>
#include <sys/stat.h>

#include <cerrno>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>
#include <string>
#include <thread>

#include "brickstore/server/auth.h"
#include "brickstore/server/brickstore_service.h"
#include "brickstore/server/task_pool.h"
#include "brickstore/server/volume_catalog.h"

namespace {

int Usage(int rc) {
  std::fprintf(rc ? stderr : stdout,
               "usage: gvx-brickstore --root DIR [--listen HOST:PORT|unix:PATH (127.0.0.1:50051)]\n"
               "         [--tls-cert FILE --tls-key FILE] [--tls-client-ca FILE] [--token-file FILE]\n"
               "         [--require-auth]\n"
               "         [--insecure] [--max-keys N (4096, at most 131072)] [--max-streams N (16)]\n"
               "         [--max-message-mb N (64)] [--read-ahead-mb N (128)] [--read-threads N]\n"
               "         [--rescan-seconds S (5)] [--keepalive-time-ms MS (30000)]\n"
               "         [--keepalive-timeout-ms MS (10000)]\n"
               "         [--write-stall-timeout-ms MS (30000)] [--log-requests]\n"
               "A non-loopback --listen (or --require-auth) needs --tls-cert, --tls-key and\n"
               "--token-file or --tls-client-ca, unless --insecure is given. --tls-client-ca:\n"
               "clients must present a certificate signed by that CA (mutual TLS); with a token\n"
               "file as well, both are required. --read-ahead-mb: stored bytes each FetchBricks\n"
               "stream reads ahead of what it has sent (at least one brick). Keepalive: the\n"
               "server pings each client connection every --keepalive-time-ms and drops it when\n"
               "a ping is not answered within --keepalive-timeout-ms, ending its streams and\n"
               "freeing their --max-streams slots. A client that answers pings but reads\n"
               "nothing is ended (DEADLINE_EXCEEDED, the stream's slot freed) once one message\n"
               "of a GetBrickIndex or FetchBricks stream, or the answer of a unary call\n"
               "(ListVolumes, GetVolume, health Check) after its handler's return, could not be\n"
               "sent for --write-stall-timeout-ms (10 to 3600000; flow control full); it must\n"
               "exceed the time the largest message takes on the slowest client's link.\n");
  return rc;
}

bool ParseUint(const char* s, uint32_t lo, uint32_t hi, uint32_t* out) {
  // Digits only, as gvx-render's: strtoul takes " 5", "+5" and "-0" as numbers too.
  if (!(*s >= '0' && *s <= '9')) return false;
  char* end = nullptr;
  errno = 0;
  unsigned long v = std::strtoul(s, &end, 10);
  if (errno || !end || *end || v < lo || v > hi) return false;
  *out = uint32_t(v);
  return true;
}

// Raises the soft open file limit to the hard one and returns the limit then in force. Every
// served store holds an open file, and 1024 (the usual soft default) is easily reached by a
// folder of stores: gRPC then could not open its eventfd and aborted at start.
uint64_t RaiseOpenFileLimit() {
  rlimit lim;
  if (getrlimit(RLIMIT_NOFILE, &lim) != 0) return 0;
  if (lim.rlim_cur != lim.rlim_max) {
    rlimit raised = lim;
    // An unlimited hard limit is not a value setrlimit takes for open files (the kernel's
    // nr_open caps it); 1 Mi is what such systems allow by default.
    raised.rlim_cur = lim.rlim_max == RLIM_INFINITY ? rlim_t(1) << 20 : lim.rlim_max;
    if (setrlimit(RLIMIT_NOFILE, &raised) == 0) lim = raised;
  }
  return lim.rlim_cur == RLIM_INFINITY ? 0 : uint64_t(lim.rlim_cur);
}

}  // namespace

int main(int argc, char** argv) {
  std::string root, listen = "127.0.0.1:50051", cert_file, key_file, client_ca_file, token_file;
  bool insecure = false, require_auth = false, log_requests = false;
  gvx::BrickStoreLimits limits;
  uint32_t max_message_mb = 64, rescan_seconds = 5, read_ahead_mb = 128;
  uint32_t keepalive_time_ms = 30000, keepalive_timeout_ms = 10000;
  uint32_t write_stall_timeout_ms = 30000;
  uint32_t read_threads = std::max(4u, 2 * std::thread::hardware_concurrency());
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    auto value = [&](const char* name) -> const char* {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "gvx-brickstore: %s needs a value\n", name);
        std::exit(Usage(2));
      }
      return argv[++i];
    };
    auto number = [&](const char* name, uint32_t lo, uint32_t hi, uint32_t* out) {
      const char* t = value(name);
      if (!ParseUint(t, lo, hi, out)) {
        std::fprintf(stderr, "gvx-brickstore: %s wants an integer in [%u, %u], not '%s'\n", name,
                     lo, hi, t);
        std::exit(2);
      }
    };
    if (a == "--root") root = value("--root");
    else if (a == "--listen") listen = value("--listen");
    else if (a == "--tls-cert") cert_file = value("--tls-cert");
    else if (a == "--tls-key") key_file = value("--tls-key");
    else if (a == "--tls-client-ca") client_ca_file = value("--tls-client-ca");
    else if (a == "--token-file") token_file = value("--token-file");
    else if (a == "--insecure") insecure = true;
    else if (a == "--require-auth") require_auth = true;
    else if (a == "--log-requests") log_requests = true;
    else if (a == "--max-keys") number("--max-keys", 1, gvx::kMaxKeysCap, &limits.max_keys);
    else if (a == "--max-streams") number("--max-streams", 1, 4096, &limits.max_streams);
    else if (a == "--max-message-mb") number("--max-message-mb", 4, 2047, &max_message_mb);
    else if (a == "--read-ahead-mb") number("--read-ahead-mb", 1, 65536, &read_ahead_mb);
    else if (a == "--read-threads") number("--read-threads", 1, 1024, &read_threads);
    else if (a == "--rescan-seconds") number("--rescan-seconds", 1, 86400, &rescan_seconds);
    else if (a == "--keepalive-time-ms")
      number("--keepalive-time-ms", 1000, 7200000, &keepalive_time_ms);
    else if (a == "--keepalive-timeout-ms")
      number("--keepalive-timeout-ms", 100, 600000, &keepalive_timeout_ms);
    else if (a == "--write-stall-timeout-ms")
      number("--write-stall-timeout-ms", 10, 3600000, &write_stall_timeout_ms);
    else if (a == "-h" || a == "--help") return Usage(0);
    else {
      std::fprintf(stderr, "gvx-brickstore: unknown argument '%s'\n", a.c_str());
      return Usage(2);
    }
  }
  if (root.empty()) {
    std::fprintf(stderr, "gvx-brickstore: --root is required\n");
    return Usage(2);
  }
  struct stat st;
  if (stat(root.c_str(), &st) != 0 || !S_ISDIR(st.st_mode)) {
    std::fprintf(stderr, "gvx-brickstore: --root %s is not a folder\n", root.c_str());
    return 2;
  }

  // --- the security policy ---------------------------------------------------------------------
  const gvx::ServerSecurityFlags security_flags{listen,     cert_file,    key_file, client_ca_file,
                                                token_file, require_auth, insecure};
  gvx::ServerSecurity sec;
  {
    gvx::Status s = gvx::SetUpServerSecurity(security_flags, &sec);
    if (!s.ok()) {
      std::fprintf(stderr, "gvx-brickstore: %s\n", s.message().c_str());
      return 2;
    }
    if (!sec.warning.empty()) std::fprintf(stderr, "gvx-brickstore: %s\n", sec.warning.c_str());
  }
  const bool tls = sec.tls, mtls = sec.client_cert;

  // Signals are taken by sigwait in the main thread; block them before any thread starts.
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGINT);
  sigaddset(&signals, SIGTERM);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);

  const int max_message = int(max_message_mb) << 20;
  limits.max_message_bytes = size_t(max_message);
  limits.read_ahead_bytes = uint64_t(read_ahead_mb) << 20;
  limits.write_stall_timeout_ms = int(write_stall_timeout_ms);
  gvx::VolumeCatalogOptions catalog_options;
  catalog_options.max_message_bytes = uint64_t(max_message);  // stores it cannot send are skipped
  // A quarter of the open files (at least 64) stay for gRPC's sockets and eventfds, the
  // streams' readers of replaced stores and the rest.
  const uint64_t open_files = RaiseOpenFileLimit();
  if (open_files != 0)
    catalog_options.max_stores = size_t(std::max<uint64_t>(
        1, open_files - std::min(open_files, std::max<uint64_t>(64, open_files / 4))));
  gvx::VolumeCatalog catalog(root, catalog_options);
  size_t served = catalog.Rescan();
  gvx::TaskPool pool{int(read_threads)};
  limits.max_inline_index_bytes = std::min<size_t>(limits.max_inline_index_bytes,
                                                   size_t(max_message) / 2);
  gvx::BrickStoreService service(&catalog, &pool, limits, sec.token, log_requests, mtls);

  grpc::EnableDefaultHealthCheckService(true);
  grpc::ServerBuilder builder;
  int port = 0;
  // No SO_REUSEPORT (gRPC's default is on): a second server on a port already taken, even
  // one bound with port 0, would silently share that port's connections with the first.
  builder.AddChannelArgument(GRPC_ARG_ALLOW_REUSEPORT, 0);
  builder.AddListeningPort(listen, sec.creds, &port);
  builder.RegisterService(&service);
  // The bound on every unary call's answer (--write-stall-timeout-ms): gRPC sends an answer
  // after the handler has returned, and an interceptor sees that send, the handler does not.
  builder.experimental().SetInterceptorCreators(service.Interceptors());
  builder.SetMaxReceiveMessageSize(gvx::kMaxRequestBytes);  // fits --max-keys' largest request
  builder.SetMaxSendMessageSize(max_message);
  // Keepalive: a stream whose client's host vanished (no FIN, no RST) would otherwise hold its
  // thread and its --max-streams slot for ever: blocked in Write on a full flow-control window,
  // the server sends nothing that TCP could find undelivered, so after --max-streams such
  // clients every stream was refused until a restart. The server pings every
  // --keepalive-time-ms (30 s), also on connections without data or calls, and drops the
  // connection after --keepalive-timeout-ms (10 s) without an answer; clients may ping as often
  // as every 10 s, with or without calls.
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIME_MS, int(keepalive_time_ms));
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIMEOUT_MS, int(keepalive_timeout_ms));
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_PERMIT_WITHOUT_CALLS, 1);
  builder.AddChannelArgument(GRPC_ARG_HTTP2_MAX_PINGS_WITHOUT_DATA, 0);
  builder.AddChannelArgument(GRPC_ARG_HTTP2_MIN_RECV_PING_INTERVAL_WITHOUT_DATA_MS, 10000);
  // Streams (FetchBricks and GetBrickIndex together, at most max_streams) can each hold a
  // thread for as long as their client is slow to read; the rest of the quota keeps unary
  // calls, health checks and the refusal of extra streams answered meanwhile.
  grpc::ResourceQuota quota("gvx-brickstore");
  quota.SetMaxThreads(int(limits.max_streams) * 2 + 16);
  builder.SetResourceQuota(quota);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  if (!server || port == 0) {
    std::fprintf(stderr, "gvx-brickstore: cannot listen on %s%s\n", listen.c_str(),
                 gvx::CannotListenHint(security_flags).c_str());
    return 1;
  }
  server->GetHealthCheckService()->SetServingStatus("gvx.brickstore.v1.BrickStore", true);
  // The "listening" line is what scripts wait for: the real port (for :0), or the socket's path
  // (docs/protocol.md, "Security").
  std::fprintf(stderr,
               "gvx-brickstore: listening on %s (%s%s%s), %zu volumes, %u read threads, "
               "max %u keys, %u streams, at most %zu stores (open file limit %llu)\n",
               gvx::ListeningEndpoint(listen, port).c_str(), tls ? "TLS" : "plaintext",
               mtls ? ", client certificate required" : "",
               sec.token.empty() ? "" : ", bearer token required", served, read_threads,
               limits.max_keys, limits.max_streams, catalog_options.max_stores,
               (unsigned long long)open_files);
  std::fflush(stderr);

  for (;;) {
    timespec timeout{time_t(rescan_seconds), 0};
    int sig = sigtimedwait(&signals, nullptr, &timeout);
    if (sig == SIGINT || sig == SIGTERM) break;
    catalog.Rescan();  // picks up new stores, drops removed ones
  }
  std::fprintf(stderr, "gvx-brickstore: shutting down\n");
  server->GetHealthCheckService()->Shutdown();
  server->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(2));
  return 0;
}
