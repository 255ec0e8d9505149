// Status: the error type of GVX's core. A Status is OK or carries a message that names the file
// (or brick) and the problem, for the user. Cheap to copy; immutable; thread-safe to share.
#pragma once

#include <string>
#include <utility>

namespace gvx {

class Status {
 public:
  Status() = default;
  static Status Ok() { return Status(); }
  static Status Error(std::string message) { return Status(std::move(message)); }

  bool ok() const { return !failed_; }
  const std::string& message() const { return message_; }

  // Prefixes the message with context ("reading brick (0,1,2,3): ...").
  Status WithContext(const std::string& context) const {
    if (ok()) return *this;
    return Status(context + ": " + message_);
  }

 private:
  explicit Status(std::string message) : failed_(true), message_(std::move(message)) {}
  bool failed_ = false;
  std::string message_;
};

#define GVX_RETURN_IF_ERROR(expr)      \
  do {                                 \
    ::gvx::Status gvx_status_ = (expr); \
    if (!gvx_status_.ok()) return gvx_status_; \
  } while (0)

}  // namespace gvx
