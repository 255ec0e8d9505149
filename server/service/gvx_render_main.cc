// gvx-render --brickstore HOST:PORT [--listen 127.0.0.1:PORT] [--device auto|cuda|cpu]
//   [--cache-gb X] [--host-cache-gb X] [--max-volumes N] [--max-sessions N] [--max-pixels N]
//   [--max-index-mb N] [--settle-ms MS]
//   [--session-idle-s S] [--first-view-timeout-ms MS] [--write-stall-timeout-ms MS]
//   [--keepalive-time-ms MS] [--keepalive-timeout-ms MS]
//   [--tls-cert F --tls-key F] [--tls-client-ca F] [--token-file F] [--require-auth] [--insecure]
//   [--brickstore-ca F] [--brickstore-client-cert F --brickstore-client-key F]
//   [--brickstore-token-file F] [--log-requests]
// The render node: serves gvx.render.v1 (+ grpc.health.v1), fetching bricks from gvx-brickstore.
//
// Security policy, checked before listening (as gvx-brickstore's): a non-loopback --listen (or
// --require-auth) needs TLS (cert + key) and client authentication (a bearer token file, or
// client certificates verified against --tls-client-ca, or both), unless --insecure is given
// explicitly; otherwise the process exits with status 2 and says why. Tokens are never
// printed; logs carry volume ids, counts and durations only.
//
// Streams that hold a server thread without use are ended: one whose first ViewUpdate has not
// come within --first-view-timeout-ms, and one whose client reads no frames, once a frame's
// write has been blocked (flow control full) for --write-stall-timeout-ms (DEADLINE_EXCEEDED,
// its session freed); so is a unary call (RenderImage, OpenSession, ListVolumes, CloseSession,
// health Check) whose answer has not gone out that long after its handler returned
// (DEADLINE_EXCEEDED, its server thread freed; a session that OpenSession opened is freed too). A
// client whose host vanished (no FIN, no RST) is found by keepalive pings: the node pings every
// --keepalive-time-ms and drops a connection whose ping is not answered within
// --keepalive-timeout-ms, which ends its streams and frees their sessions.
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <grpcpp/resource_quota.h>
#include <signal.h>

#include <cerrno>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>
#include <string>
#include <thread>

#include "brickstore/core/cli_args.h"
#include "brickstore/server/auth.h"
#include "server/service/remote_brick_source.h"
#include "server/service/render_service.h"

namespace {

int Usage(int rc) {
  std::fprintf(rc ? stderr : stdout,
               "usage: gvx-render --brickstore HOST:PORT\n"
               "         [--listen HOST:PORT|unix:PATH (127.0.0.1:50052)]\n"
               "         [--device auto|cuda|cpu] [--cache-gb X (4)] [--max-volumes N (4)]\n"
               "         [--host-cache-gb X (2)] [--max-index-mb N (4096)]\n"
               "         [--max-sessions N (16)]\n"
               "         [--max-pixels N (8294400)] [--settle-ms MS (120)] [--session-idle-s S (600)]\n"
               "         [--first-view-timeout-ms MS (10000)] [--write-stall-timeout-ms MS (30000)]\n"
               "         [--keepalive-time-ms MS (30000)] [--keepalive-timeout-ms MS (10000)]\n"
               "         [--tls-cert FILE --tls-key FILE] [--tls-client-ca FILE] [--token-file FILE]\n"
               "         [--require-auth] [--insecure] [--brickstore-ca FILE]\n"
               "         [--brickstore-client-cert FILE --brickstore-client-key FILE]\n"
               "         [--brickstore-token-file FILE] [--log-requests]\n"
               "--cache-gb is the node's brick cache over all volumes: at most --max-volumes are\n"
               "loaded at once, each with cache-gb / max-volumes GB. A volume without sessions stays\n"
               "loaded until its share is needed for another volume (or --session-idle-s passes);\n"
               "when all max-volumes have sessions, opening another volume is RESOURCE_EXHAUSTED.\n"
               "At most 2 x --max-sessions Interact streams run at once (more are refused with\n"
               "RESOURCE_EXHAUSTED); a stream whose first ViewUpdate has not come within\n"
               "--first-view-timeout-ms ends. A stream whose client reads no frames ends\n"
               "(DEADLINE_EXCEEDED, its session freed) once one frame could not be sent for\n"
               "--write-stall-timeout-ms (flow control full); it must exceed the time the largest\n"
               "frame takes on the slowest client's link. The answer of a unary call\n"
               "(RenderImage, OpenSession, ListVolumes, CloseSession, health Check) not sent\n"
               "within --write-stall-timeout-ms of its handler's return ends the call the same\n"
               "way (DEADLINE_EXCEEDED, its server thread freed, and the session an OpenSession\n"
               "opened); RenderImage's render before it is bounded by the call's deadline and\n"
               "timeout_ms only.\n"
               "Keepalive: the node pings each client connection every --keepalive-time-ms\n"
               "(also on quiet streams and idle connections) and drops it when a ping is not\n"
               "answered within --keepalive-timeout-ms, ending its streams and freeing their\n"
               "sessions: a client whose host vanished is found within about the sum of the two.\n"
               "--host-cache-gb keeps decoded bricks in host memory (shared the same way), so a\n"
               "brick evicted from the device cache comes back without a brick store fetch; 0: off.\n"
               "--max-index-mb: the largest brick index (32 bytes a brick of each pyramid) of a\n"
               "volume the node opens, at most 1048576; it is held once, as it is read and for as\n"
               "long as the volume is loaded.\n"
               "A larger one, known from the volume's geometry before it is read, is refused\n"
               "(RESOURCE_EXHAUSTED).\n"
               "A non-loopback --listen (or --require-auth) needs --tls-cert, --tls-key and\n"
               "--token-file or --tls-client-ca, unless --insecure is given. --tls-client-ca:\n"
               "clients must present a certificate signed by that CA (mutual TLS); with a token\n"
               "file as well, both are required. --brickstore-ca / --brickstore-client-cert /\n"
               "--brickstore-client-key / --brickstore-token-file: TLS, client certificate and\n"
               "token for a brick store that requires them.\n");
  return rc;
}

bool ParseUint(const char* s, uint64_t lo, uint64_t hi, uint64_t* out) {
  // Digits only: strtoull takes "" as 0 and "-0" or " 5" as numbers.
  if (!(*s >= '0' && *s <= '9')) return false;
  char* end = nullptr;
  errno = 0;
  unsigned long long v = std::strtoull(s, &end, 10);
  if (errno || !end || *end || v < lo || v > hi) return false;
  *out = v;
  return true;
}

}  // namespace

// The largest message the node sends, and so the most pixels an image may have: a RAW
// RGBA_FLOAT32 frame with depth takes 20 bytes a pixel, plus 1 MiB for the rest of the message.
constexpr uint64_t kMaxSendBytes = 256ull << 20;
constexpr uint64_t kMaxFramePixels = (kMaxSendBytes - (1ull << 20)) / 20;

int main(int argc, char** argv) {
  std::string brickstore, listen = "127.0.0.1:50052", cert_file, key_file, client_ca_file,
                          token_file, bs_ca, bs_cert, bs_key, bs_token_file;
  bool insecure = false, require_auth = false;
  int keepalive_time_ms = 30000, keepalive_timeout_ms = 10000;
  gvx::RenderNodeOptions opt;
  opt.limits.max_pixels = 3840ull * 2160;
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    auto value = [&](const char* name) -> const char* {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "gvx-render: %s needs a value\n", name);
        std::exit(Usage(2));
      }
      return argv[++i];
    };
    auto number = [&](const char* name, uint64_t lo, uint64_t hi) -> uint64_t {
      const char* t = value(name);
      uint64_t v;
      if (!ParseUint(t, lo, hi, &v)) {
        std::fprintf(stderr, "gvx-render: %s wants an integer in [%llu, %llu], not '%s'\n", name,
                     (unsigned long long)lo, (unsigned long long)hi, t);
        std::exit(2);
      }
      return v;
    };
    // A decimal number in (lo, hi], or [lo, hi] when lo_closed. DecimalNumber, as gvx-snap's:
    // strtod alone takes " 5", "0x10", "inf" and "nan" too.
    auto real = [&](const char* name, double lo, bool lo_closed, double hi) -> double {
      const char* t = value(name);
      double x = 0;
      if (!gvx::DecimalNumber(t, &x) || !(lo_closed ? x >= lo : x > lo) || !(x <= hi)) {
        std::fprintf(stderr, "gvx-render: %s wants a number in %c%g, %g], not '%s'\n", name,
                     lo_closed ? '[' : '(', lo, hi, t);
        std::exit(2);
      }
      return x;
    };
    if (a == "--brickstore") brickstore = value("--brickstore");
    else if (a == "--listen") listen = value("--listen");
    else if (a == "--device") opt.renderer.device = value("--device");
    else if (a == "--cache-gb") opt.cache_gb = real("--cache-gb", 0, false, gvx::kMaxCacheGb);
    else if (a == "--host-cache-gb") opt.host_cache_gb = real("--host-cache-gb", 0, true, 65536);
    else if (a == "--max-volumes") opt.max_volumes = uint32_t(number("--max-volumes", 1, 1024));
    else if (a == "--max-sessions") opt.max_sessions = uint32_t(number("--max-sessions", 1, 4096));
    else if (a == "--max-pixels") opt.limits.max_pixels = number("--max-pixels", 1, kMaxFramePixels);
    else if (a == "--max-index-mb") opt.max_index_mb = number("--max-index-mb", 1, 1u << 20);
    else if (a == "--settle-ms") opt.settle_ms = int(number("--settle-ms", 0, 10000));
    else if (a == "--session-idle-s") opt.session_idle_s = int(number("--session-idle-s", 1, 86400 * 7));
    else if (a == "--first-view-timeout-ms")
      opt.first_view_timeout_ms = int(number("--first-view-timeout-ms", 10, 600000));
    else if (a == "--write-stall-timeout-ms")
      opt.write_stall_timeout_ms = int(number("--write-stall-timeout-ms", 10, 3600000));
    else if (a == "--keepalive-time-ms")
      keepalive_time_ms = int(number("--keepalive-time-ms", 1000, 7200000));
    else if (a == "--keepalive-timeout-ms")
      keepalive_timeout_ms = int(number("--keepalive-timeout-ms", 100, 600000));
    else if (a == "--tls-cert") cert_file = value("--tls-cert");
    else if (a == "--tls-key") key_file = value("--tls-key");
    else if (a == "--tls-client-ca") client_ca_file = value("--tls-client-ca");
    else if (a == "--brickstore-client-cert") bs_cert = value("--brickstore-client-cert");
    else if (a == "--brickstore-client-key") bs_key = value("--brickstore-client-key");
    else if (a == "--token-file") token_file = value("--token-file");
    else if (a == "--brickstore-ca") bs_ca = value("--brickstore-ca");
    else if (a == "--brickstore-token-file") bs_token_file = value("--brickstore-token-file");
    else if (a == "--insecure") insecure = true;
    else if (a == "--require-auth") require_auth = true;
    else if (a == "--log-requests") opt.log_requests = true;
    else if (a == "-h" || a == "--help") return Usage(0);
    else {
      std::fprintf(stderr, "gvx-render: unknown argument '%s'\n", a.c_str());
      return Usage(2);
    }
  }
  if (brickstore.empty()) {
    std::fprintf(stderr, "gvx-render: --brickstore HOST:PORT is required\n");
    return Usage(2);
  }
  if (opt.renderer.device != "auto" && opt.renderer.device != "cuda" && opt.renderer.device != "cpu") {
    std::fprintf(stderr, "gvx-render: --device wants auto, cuda or cpu\n");
    return 2;
  }
  if (opt.renderer.device != "cpu" && !gvx::CudaDeviceAvailable()) {
    if (opt.renderer.device == "cuda") {
      std::fprintf(stderr, "gvx-render: --device cuda: no CUDA device (or built without CUDA)\n");
      return 2;
    }
  }
  if (bs_cert.empty() != bs_key.empty()) {
    std::fprintf(stderr, "gvx-render: --brickstore-client-cert and --brickstore-client-key go together\n");
    return 2;
  }

  // --- the security policy ---------------------------------------------------------------------
  const gvx::ServerSecurityFlags security_flags{listen,     cert_file,    key_file, client_ca_file,
                                                token_file, require_auth, insecure};
  gvx::ServerSecurity sec;
  {
    gvx::Status s = gvx::SetUpServerSecurity(security_flags, &sec);
    if (!s.ok()) {
      std::fprintf(stderr, "gvx-render: %s\n", s.message().c_str());
      return 2;
    }
    if (!sec.warning.empty()) std::fprintf(stderr, "gvx-render: %s\n", sec.warning.c_str());
  }
  const bool tls = sec.tls;
  opt.token = sec.token;
  opt.require_client_cert = sec.client_cert;
  std::string bs_token;
  if (!bs_token_file.empty()) {
    gvx::Status s = gvx::ReadTokenFile("--brickstore-token-file", bs_token_file, &bs_token);
    if (!s.ok()) {
      std::fprintf(stderr, "gvx-render: brick store token: %s\n", s.message().c_str());
      return 2;
    }
  }
  std::shared_ptr<grpc::ChannelCredentials> bs_creds;
  {
    gvx::Status s = gvx::ChannelCredentialsFromFiles(bs_ca, bs_cert, bs_key, &bs_creds);
    if (!s.ok()) {
      std::fprintf(stderr, "gvx-render: brick store credentials: %s\n", s.message().c_str());
      return 2;
    }
  }

  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGINT);
  sigaddset(&signals, SIGTERM);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);

  gvx::BrickStoreConnection conn(brickstore, bs_creds, bs_token);
  conn.Probe();
  gvx::RenderService service(&conn, opt);

  grpc::EnableDefaultHealthCheckService(true);
  grpc::ServerBuilder builder;
  int port = 0;
  // No SO_REUSEPORT (gRPC's default is on): a second server on a port already taken, even
  // one bound with port 0, would silently share that port's connections with the first.
  builder.AddChannelArgument(GRPC_ARG_ALLOW_REUSEPORT, 0);
  builder.AddListeningPort(listen, sec.creds, &port);
  builder.RegisterService(&service);
  // The bound on every unary call's answer (--write-stall-timeout-ms), and the release of a
  // session whose OpenSession answer could not be sent: gRPC sends an answer after the handler
  // has returned, and an interceptor sees that send, the handler does not.
  builder.experimental().SetInterceptorCreators(service.Interceptors());
  builder.SetMaxReceiveMessageSize(4 << 20);
  builder.SetMaxSendMessageSize(int(kMaxSendBytes));
  // Keepalive: a client whose host vanished (no FIN, no RST) would hold its stream's thread
  // until TCP gave up, hours later. The node pings every --keepalive-time-ms (30 s), also on a
  // stream with no data (a viewer looking at a converged frame), and drops the connection after
  // --keepalive-timeout-ms (10 s) without an answer; clients may ping as often as every 10 s,
  // with or without calls.
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIME_MS, keepalive_time_ms);
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIMEOUT_MS, keepalive_timeout_ms);
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_PERMIT_WITHOUT_CALLS, 1);
  builder.AddChannelArgument(GRPC_ARG_HTTP2_MAX_PINGS_WITHOUT_DATA, 0);
  builder.AddChannelArgument(GRPC_ARG_HTTP2_MIN_RECV_PING_INTERVAL_WITHOUT_DATA_MS, 10000);
  // Every running call holds a thread: at most 2 x max_sessions Interact streams
  // (RenderService::MaxStreams) and max_sessions RenderImage calls, plus 32 for the short calls,
  // health checks and gRPC's pollers.
  grpc::ResourceQuota quota("gvx-render");
  quota.SetMaxThreads(int(opt.max_sessions) * 3 + 32);
  builder.SetResourceQuota(quota);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  if (!server || port == 0) {
    std::fprintf(stderr, "gvx-render: cannot listen on %s%s\n", listen.c_str(),
                 gvx::CannotListenHint(security_flags).c_str());
    return 1;
  }
  server->GetHealthCheckService()->SetServingStatus("gvx.render.v1.Render", true);
  // The "listening" line is what scripts wait for: the real port (for :0), or the socket's path
  // (docs/protocol.md, "Security").
  std::fprintf(stderr,
               "gvx-render: listening on %s (%s%s%s), device %s, cache %.2f GB for at most %u "
               "volumes (%.2f GB each), host cache %.2f GB, max %u sessions, max %llu pixels, "
               "brick store %s\n",
               gvx::ListeningEndpoint(listen, port).c_str(), tls ? "TLS" : "plaintext",
               opt.require_client_cert ? ", client certificate required" : "",
               opt.token.empty() ? "" : ", bearer token required", opt.renderer.device.c_str(),
               opt.cache_gb, opt.max_volumes, opt.cache_gb / opt.max_volumes, opt.host_cache_gb,
               opt.max_sessions,
               (unsigned long long)opt.limits.max_pixels,
               conn.connected() ? "connected" : "unreachable");
  std::fflush(stderr);

  for (;;) {
    timespec timeout{1, 0};
    int sig = sigtimedwait(&signals, nullptr, &timeout);
    if (sig == SIGINT || sig == SIGTERM) break;
    service.ExpireIdle();
  }
  std::fprintf(stderr, "gvx-render: shutting down\n");
  server->GetHealthCheckService()->Shutdown();
  server->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(2));
  service.Shutdown();
  return 0;
}
