// The write-stall bound of both servers: the alarm and the unary answers' interceptor.
#include "brickstore/server/write_stall.h"

#include <cstdio>
#include <cstring>

namespace gvx {

void SetStallAlarm(grpc::Alarm* alarm, const std::shared_ptr<StallWatch>& w, uint64_t armed,
                   int limit_ms) {
  alarm->Set(gpr_time_add(gpr_now(GPR_CLOCK_MONOTONIC),
                          gpr_time_from_millis(limit_ms, GPR_TIMESPAN)),
             [w, armed](bool fired) {
               if (!fired) return;
               std::lock_guard<std::mutex> l(w->mu);
               if (!w->call || w->armed != armed) return;
               w->stalled = true;
               grpc_call_cancel_with_status(w->call, GRPC_STATUS_DEADLINE_EXCEEDED,
                                            w->why.c_str(), nullptr);
             });
}

namespace {

// The method an interceptor reports: `service`'s by its own name ("ListVolumes"), others' with
// their service ("grpc.health.v1.Health/Check").
std::string MethodName(const char* path, const std::string& service) {
  const std::string own = "/" + service + "/";
  const std::string p = path ? path : "";
  if (p.compare(0, own.size(), own) == 0) return p.substr(own.size());
  return p.empty() || p[0] != '/' ? p : p.substr(1);
}

// The send of one unary call's answer, bounded in time as BoundedWriter bounds a stream's Write.
// The synchronous API sends a unary call's answer after the handler has returned, and the server
// thread then waits for that send. Even an empty answer is 5 bytes of DATA, which the window
// holds back. The handler itself never sees the send, and may not touch its ServerContext once
// it returns; an interceptor does see it and lives exactly as long as the call's ServerContext.
// So at PRE_SEND_MESSAGE (the handler has returned an answer; error statuses carry no message
// and flow control does not hold them back) it arms a grpc::Alarm, and if that goes off before
// the send has completed (POST_SEND_MESSAGE) the call is cancelled with DEADLINE_EXCEEDED, which
// ends the send and frees the thread. The bound counts from the handler's return, so a long
// handler (a render up to the request's timeout) is not cut short. Other interceptors see the
// send fail (gvx-render's OpenAnswerWatch frees the session of an OpenSession so ended).
//
// Lifetime and thread-safety: Intercept and the destructor run on the call's server thread (for
// a callback-API method such as the health service's, on a gRPC thread); the alarm's callback on
// a gRPC thread, at any time until the alarm is destroyed. The interceptor holds a reference on
// the core call from Arm to Disarm, so the callback's cancel (under StallWatch::mu, only while
// StallWatch::call is set) always has a live call, whenever gRPC destroys the ServerContext.
// Disarm (at POST_SEND_MESSAGE, or at the latest when gRPC destroys the interceptor with the
// ServerContext; never from inside the alarm's callback) clears StallWatch::call, destroys the
// alarm and drops the reference; a callback that fires meanwhile finds StallWatch::call null and
// does nothing.
class AnswerSendBound final : public grpc::experimental::Interceptor {
 public:
  AnswerSendBound(grpc::experimental::ServerRpcInfo* info, int limit_ms,
                  const std::string& program, const std::string& service)
      : info_(info),
        st_(std::make_shared<StallWatch>()),
        method_(MethodName(info->method(), service)),
        program_(program),
        limit_ms_(limit_ms) {
    st_->why = "the " + method_ + " answer could not be sent for " + std::to_string(limit_ms) +
               " ms: the client reads nothing (--write-stall-timeout-ms)";
  }
  ~AnswerSendBound() override {
    Disarm();
    std::lock_guard<std::mutex> l(st_->mu);
    if (st_->stalled) {
      const bool vowel = std::strchr("AEIOUaeiou", method_.empty() ? 'x' : method_[0]) != nullptr;
      std::fprintf(stderr,
                   "%s: %s %s answer could not be sent for %d ms (its client reads "
                   "nothing); call ended (--write-stall-timeout-ms)\n",
                   program_.c_str(), vowel ? "an" : "a", method_.c_str(), limit_ms_);
      std::fflush(stderr);
    }
  }
  AnswerSendBound(const AnswerSendBound&) = delete;
  AnswerSendBound& operator=(const AnswerSendBound&) = delete;

  void Intercept(grpc::experimental::InterceptorBatchMethods* methods) override {
    using Hook = grpc::experimental::InterceptionHookPoints;
    if (methods->QueryInterceptionHookPoint(Hook::PRE_SEND_MESSAGE)) Arm();
    if (methods->QueryInterceptionHookPoint(Hook::POST_SEND_MESSAGE)) Disarm();
    methods->Proceed();
  }

 private:
  void Arm() {
    grpc_call* call = info_->server_context()->c_call();
    if (alarm_ || !call) return;  // one message per unary call
    grpc_call_ref(call);
    {
      std::lock_guard<std::mutex> l(st_->mu);
      st_->call = call;
      st_->armed = 1;
    }
    alarm_ = std::make_unique<grpc::Alarm>();
    SetStallAlarm(alarm_.get(), st_, 1, limit_ms_);
  }
  // A send that completes just as the alarm fires may still be cancelled (a no-op on a call
  // that is over) and logged as stalled: within the bound the option documents.
  void Disarm() {
    grpc_call* call;
    {
      std::lock_guard<std::mutex> l(st_->mu);
      call = st_->call;
      st_->call = nullptr;
    }
    alarm_.reset();  // cancels it if it has not gone off
    if (call) grpc_call_unref(call);
  }

  grpc::experimental::ServerRpcInfo* info_;  // owns this interceptor
  std::shared_ptr<StallWatch> st_;  // call: referenced while armed; null once the send is over
  std::unique_ptr<grpc::Alarm> alarm_;  // set from Arm to Disarm
  const std::string method_;            // for the status and the log line
  const std::string program_;           // the log line's prefix
  int limit_ms_;
};

}  // namespace

grpc::experimental::Interceptor* AnswerSendBoundFactory::CreateServerInterceptor(
    grpc::experimental::ServerRpcInfo* info) {
  if (info->type() != grpc::experimental::ServerRpcInfo::Type::UNARY) return nullptr;
  return new AnswerSendBound(info, limit_ms_, program_, service_);
}

}  // namespace gvx
