// The bound both servers (gvx-brickstore, gvx-render) put on every answer they send to a client
// that stops reading: a stream's message write (BoundedWriter) and a unary call's answer
// (AnswerSendBoundFactory, an interceptor), each ended with DEADLINE_EXCEEDED once it has
// waited --write-stall-timeout-ms to be sent. Without it a client that gives the call no
// flow-control window, but answers pings (so keepalive keeps it) and sets no deadline, holds the
// call's server thread (and any slot it counts against) for as long as it stays connected.
//
// How: the synchronous API's Write, and the send gRPC makes of a unary answer after the handler
// has returned, have no timeout, and only a cancel ends them. So each arms a grpc::Alarm; if it
// goes off while the write or send is still blocked, the core call is cancelled with
// DEADLINE_EXCEEDED and the servers' message. ServerContext::TryCancel would always say
// CANCELLED; a cancel with a status of our own reaches the client as that status, since a
// server's transport sends it in trailers, which flow control does not hold back.
//
// Thread-safety: see each class. Alarm callbacks run on gRPC threads, possibly after the
// handler has returned; they share a StallWatch with their owner and cancel only while the call
// is still the owner's and the write they were armed for is still under way.
#pragma once

#include <grpc/grpc.h>
#include <grpcpp/alarm.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/support/server_interceptor.h>

#include <cstdint>
#include <memory>
#include <mutex>
#include <string>

namespace gvx {

// What a write-stall alarm shares with its owner.
struct StallWatch {
  std::mutex mu;              // the fields below
  grpc_call* call = nullptr;  // the call an alarm may cancel; null once its owner is done with it
  std::string why;            // the status message (set before the first alarm)
  uint64_t armed = 0;         // the arming under way (the owner's count); 0: none
  bool stalled = false;       // an alarm went off and cancelled the call
};

// Sets `alarm` to go off `limit_ms` from now and then, under w->mu, cancel w->call with
// DEADLINE_EXCEEDED and w->why, if the call is still set and w->armed is still `armed` (the
// write or send it was set for has not ended). Destroying the alarm cancels it.
void SetStallAlarm(grpc::Alarm* alarm, const std::shared_ptr<StallWatch>& w, uint64_t armed,
                   int limit_ms);

// The message writes of one server stream (a grpc::ServerWriter or ServerReaderWriter), each
// bounded in time: a Write still blocked `limit_ms` after it began (the client reads nothing
// and the stream's flow-control window is full) cancels the call with DEADLINE_EXCEEDED and
// `why`, which makes the Write return false; Stalled() then says so, and the handler should
// return StallStatus() (what the client got) after logging it once.
//
// Thread-safety: Write and Stalled are called by the handler's thread only; the destructor
// (before the handler returns) detaches the alarm callbacks from the call.
template <typename Stream>
class BoundedWriter {
 public:
  BoundedWriter(grpc::ServerContext* ctx, Stream* stream, int limit_ms, std::string why)
      : st_(std::make_shared<StallWatch>()), stream_(stream), limit_ms_(limit_ms) {
    st_->call = ctx->c_call();
    st_->why = std::move(why);
  }
  ~BoundedWriter() {
    std::lock_guard<std::mutex> l(st_->mu);
    st_->call = nullptr;
  }
  BoundedWriter(const BoundedWriter&) = delete;
  BoundedWriter& operator=(const BoundedWriter&) = delete;

  // stream->Write(message); false when the client is gone or the write stalled (Stalled()).
  template <typename Message>
  bool Write(const Message& message) {
    const uint64_t id = ++writes_;
    {
      std::lock_guard<std::mutex> l(st_->mu);
      st_->armed = id;
    }
    grpc::Alarm alarm;  // destroyed (so cancelled) once the Write has returned
    SetStallAlarm(&alarm, st_, id, limit_ms_);
    // A Write that completes just as the alarm fires may still see the call cancelled before
    // `armed` is cleared below; the next Write then fails and the stream ends as stalled,
    // which is within the bound the option documents.
    const bool ok = stream_->Write(message);
    std::lock_guard<std::mutex> l(st_->mu);
    st_->armed = 0;
    return ok;
  }
  // Whether a write stalled, and the call was cancelled for it.
  bool Stalled() const {
    std::lock_guard<std::mutex> l(st_->mu);
    return st_->stalled;
  }
  // The status the call was cancelled with when Stalled().
  grpc::Status StallStatus() const {
    return grpc::Status(grpc::StatusCode::DEADLINE_EXCEEDED, st_->why);
  }

 private:
  std::shared_ptr<StallWatch> st_;  // armed: the number of the write under way
  Stream* stream_;
  int limit_ms_;
  uint64_t writes_ = 0;  // writes begun
};

// Installs, on every unary call of the server, the bound on its answer's send: once the handler
// has returned an answer, a send still blocked `limit_ms` later cancels the call with
// DEADLINE_EXCEEDED ("the METHOD answer could not be sent for N ms: the client reads nothing
// (--write-stall-timeout-ms)"), freeing its server thread, and the call's end logs one line
// "PROGRAM: a METHOD answer could not be sent ...". METHOD is the path without its leading '/'
// and, for `service` (a full service name, "gvx.brickstore.v1.BrickStore"), without the
// service: "ListVolumes", "grpc.health.v1.Health/Check". Streaming calls get nothing: their
// handlers bound each write themselves (BoundedWriter), or hold no server thread (the health
// service's Watch, a callback-API method). Install with ServerBuilder::experimental()
// .SetInterceptorCreators. Thread-safe; gRPC owns the interceptors it creates.
class AnswerSendBoundFactory final : public grpc::experimental::ServerInterceptorFactoryInterface {
 public:
  AnswerSendBoundFactory(int limit_ms, std::string program, std::string service)
      : limit_ms_(limit_ms), program_(std::move(program)), service_(std::move(service)) {}
  grpc::experimental::Interceptor* CreateServerInterceptor(
      grpc::experimental::ServerRpcInfo* info) override;

 private:
  int limit_ms_;
  const std::string program_;  // the log line's prefix: "gvx-brickstore"
  const std::string service_;  // whose methods are named without it
};

}  // namespace gvx
