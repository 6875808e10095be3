#include "prr/client.h"

#include <condition_variable>
#include <fstream>
#include <mutex>
#include <sstream>

namespace prr {
namespace {

using Clock = std::chrono::steady_clock;

std::string file_text(const std::string& path, const char* what) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::invalid_argument(std::string(what) + " " + path + ": cannot be read");
  std::stringstream text;
  text << in.rdbuf();
  return text.str();
}

// gRPC sends metadata values as they are: a token with a control character or a space would
// make a malformed header, so it is refused here with its position.
void check_token(const std::string& token, const std::string& where) {
  for (size_t i = 0; i < token.size(); ++i) {
    const unsigned char c = static_cast<unsigned char>(token[i]);
    if (c < 0x21 || c > 0x7e) {
      throw std::invalid_argument(where + ": character " + std::to_string(i + 1) +
                                  " is not visible ASCII");
    }
  }
}

}  // namespace

StatusError::StatusError(const std::string& call, const grpc::Status& status)
    : std::runtime_error(call + ": " + status_name(status.error_code()) + ": " + status.error_message()),
      code_(status.error_code()),
      details_(status.error_message()) {}

std::string read_token(const std::string& path) {
  std::string t = file_text(path, "token file");
  const auto first = t.find_first_not_of(" \t\r\n");
  if (first == std::string::npos) throw std::invalid_argument("token file " + path + " is empty");
  t = t.substr(first, t.find_last_not_of(" \t\r\n") - first + 1);
  check_token(t, "token file " + path);
  return t;
}

const char* status_name(grpc::StatusCode code) {
  switch (code) {
    case grpc::StatusCode::OK: return "OK";
    case grpc::StatusCode::CANCELLED: return "CANCELLED";
    case grpc::StatusCode::UNKNOWN: return "UNKNOWN";
    case grpc::StatusCode::INVALID_ARGUMENT: return "INVALID_ARGUMENT";
    case grpc::StatusCode::DEADLINE_EXCEEDED: return "DEADLINE_EXCEEDED";
    case grpc::StatusCode::NOT_FOUND: return "NOT_FOUND";
    case grpc::StatusCode::ALREADY_EXISTS: return "ALREADY_EXISTS";
    case grpc::StatusCode::PERMISSION_DENIED: return "PERMISSION_DENIED";
    case grpc::StatusCode::UNAUTHENTICATED: return "UNAUTHENTICATED";
    case grpc::StatusCode::RESOURCE_EXHAUSTED: return "RESOURCE_EXHAUSTED";
    case grpc::StatusCode::FAILED_PRECONDITION: return "FAILED_PRECONDITION";
    case grpc::StatusCode::ABORTED: return "ABORTED";
    case grpc::StatusCode::OUT_OF_RANGE: return "OUT_OF_RANGE";
    case grpc::StatusCode::UNIMPLEMENTED: return "UNIMPLEMENTED";
    case grpc::StatusCode::INTERNAL: return "INTERNAL";
    case grpc::StatusCode::UNAVAILABLE: return "UNAVAILABLE";
    case grpc::StatusCode::DATA_LOSS: return "DATA_LOSS";
    default: return "UNRECOGNISED";
  }
}

std::shared_ptr<grpc::Channel> make_channel(const ChannelOptions& options, bool own_connection) {
  if (options.address.empty()) throw std::invalid_argument("ChannelOptions.address is empty");
  check_token(options.token, "ChannelOptions.token");
  grpc::ChannelArguments args;
  if (own_connection) args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
  std::shared_ptr<grpc::ChannelCredentials> credentials = grpc::InsecureChannelCredentials();
  if (options.tls || !options.tls_ca_file.empty()) {
    grpc::SslCredentialsOptions ssl;
    if (!options.tls_ca_file.empty()) ssl.pem_root_certs = file_text(options.tls_ca_file, "CA file");
    credentials = grpc::SslCredentials(ssl);
    if (!options.tls_server_name.empty()) {
      args.SetString(GRPC_SSL_TARGET_NAME_OVERRIDE_ARG, options.tls_server_name);
    }
  }
  return grpc::CreateCustomChannel(options.address, credentials, args);
}

void authorize(grpc::ClientContext* context, const ChannelOptions& options) {
  if (!options.token.empty()) context->AddMetadata("authorization", "Bearer " + options.token);
}

Policy::Policy(ChannelOptions options) : Policy(options, make_channel(options)) {}

Policy::Policy(ChannelOptions options, std::shared_ptr<grpc::Channel> channel)
    : options_(std::move(options)), channel_(std::move(channel)), stub_(v1::Policy::NewStub(channel_)) {
  check_token(options_.token, "ChannelOptions.token");
}

v1::GetActionResponse Policy::get_action(const v1::GetActionRequest& request) {
  return unary<v1::GetActionResponse>("Policy.GetAction", request, &v1::Policy::Stub::GetAction);
}

v1::GetActionResponse Policy::get_action(const std::string& model, const std::string& task,
                                         const std::vector<float>& observation, bool greedy) {
  v1::GetActionRequest request;
  request.set_model(model);
  request.set_task(task);
  request.mutable_observation()->Add(observation.begin(), observation.end());
  request.set_greedy(greedy);
  return get_action(request);
}

v1::GetActionsResponse Policy::get_actions(const v1::GetActionsRequest& request) {
  return unary<v1::GetActionsResponse>("Policy.GetActions", request, &v1::Policy::Stub::GetActions);
}

template <typename Response, typename Request, typename Method>
Response Policy::unary(const char* name, const Request& request, Method method) {
  grpc::ClientContext ctx;
  authorize(&ctx, options_);
  ctx.set_deadline(std::chrono::system_clock::now() + options_.call_timeout);
  Response response;
  const grpc::Status status = ((*stub_).*method)(&ctx, request, &response);
  if (!status.ok()) throw StatusError(name, status);
  return response;
}

// The stream on gRPC's callback API: the game's thread writes and polls under the mutex, gRPC's
// threads complete reads and writes.
class ActionStream::Reactor : public grpc::ClientBidiReactor<v1::GetActionRequest, v1::GetActionResponse> {
 public:
  Reactor(v1::Policy::Stub* stub, const ChannelOptions& options) {
    authorize(&ctx_, options);
    stub->async()->StreamActions(&ctx_, this);
    StartRead(&incoming_);
    StartCall();
  }

  bool send(const v1::GetActionRequest& request) {
    std::lock_guard<std::mutex> lock(mu_);
    if (waiting_ || writing_ || done_ || closing_) return false;
    request_ = request;
    waiting_ = writing_ = true;
    answered_ = false;
    sent_ = Clock::now();
    StartWrite(&request_);
    return true;
  }
  bool take(v1::GetActionResponse* response, double* latency) {
    if (!answered_) return false;
    answered_ = false;
    response->Swap(&answer_);
    if (latency) *latency = latency_;
    return true;
  }
  bool poll(v1::GetActionResponse* response, double* latency) {
    std::lock_guard<std::mutex> lock(mu_);
    return take(response, latency);
  }
  bool wait(v1::GetActionResponse* response, std::chrono::milliseconds timeout, double* latency) {
    std::unique_lock<std::mutex> lock(mu_);
    cv_.wait_for(lock, timeout, [&] { return answered_ || done_; });
    return take(response, latency);
  }
  bool waiting() {
    std::lock_guard<std::mutex> lock(mu_);
    return waiting_;
  }
  bool ended() {
    std::lock_guard<std::mutex> lock(mu_);
    return done_;
  }
  grpc::Status finish(std::chrono::milliseconds timeout) {
    std::unique_lock<std::mutex> lock(mu_);
    if (!done_ && !closing_) {
      closing_ = true;
      if (!writing_) StartWritesDone();  // else OnWriteDone closes
    }
    if (!cv_.wait_for(lock, timeout, [&] { return done_; })) {
      ctx_.TryCancel();
      cv_.wait(lock, [&] { return done_; });
    }
    return status_;
  }
  // Cancels a stream still open: the reactor must outlive every callback.
  void cancel_and_wait() {
    std::unique_lock<std::mutex> lock(mu_);
    if (!done_) ctx_.TryCancel();
    cv_.wait(lock, [&] { return done_; });
  }

  void OnWriteDone(bool ok) override {
    std::lock_guard<std::mutex> lock(mu_);
    writing_ = false;
    if (ok && closing_) StartWritesDone();
  }
  void OnReadDone(bool ok) override {
    if (!ok) return;  // the stream ends; OnDone follows
    std::lock_guard<std::mutex> lock(mu_);
    latency_ = std::chrono::duration<double>(Clock::now() - sent_).count();
    answer_.Swap(&incoming_);
    answered_ = true;
    waiting_ = false;
    StartRead(&incoming_);
    cv_.notify_all();
  }
  void OnDone(const grpc::Status& s) override {
    std::lock_guard<std::mutex> lock(mu_);
    status_ = s;
    done_ = true;
    cv_.notify_all();
  }

 private:
  grpc::ClientContext ctx_;
  v1::GetActionRequest request_;
  v1::GetActionResponse incoming_, answer_;
  std::mutex mu_;
  std::condition_variable cv_;
  bool waiting_ = false, writing_ = false, answered_ = false, done_ = false, closing_ = false;
  Clock::time_point sent_;
  double latency_ = 0;
  grpc::Status status_;
};

std::unique_ptr<ActionStream> Policy::stream_actions() {
  return std::unique_ptr<ActionStream>(new ActionStream(std::make_unique<ActionStream::Reactor>(stub_.get(), options_)));
}

ActionStream::ActionStream(std::unique_ptr<Reactor> reactor) : reactor_(std::move(reactor)) {}
ActionStream::~ActionStream() { reactor_->cancel_and_wait(); }
bool ActionStream::send(const v1::GetActionRequest& request) { return reactor_->send(request); }
bool ActionStream::poll(v1::GetActionResponse* response, double* latency_seconds) {
  return reactor_->poll(response, latency_seconds);
}
bool ActionStream::wait(v1::GetActionResponse* response, std::chrono::milliseconds timeout,
                        double* latency_seconds) {
  return reactor_->wait(response, timeout, latency_seconds);
}
bool ActionStream::waiting() const { return reactor_->waiting(); }
bool ActionStream::ended() const { return reactor_->ended(); }
grpc::Status ActionStream::finish(std::chrono::milliseconds timeout) { return reactor_->finish(timeout); }

}  // namespace prr
