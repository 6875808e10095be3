#include "prr/client.h"

#include <arpa/inet.h>
#include <netdb.h>
#include <sys/socket.h>

#include <algorithm>
#include <condition_variable>
#include <fstream>
#include <mutex>
#include <set>
#include <sstream>
#include <thread>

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

std::string without_scheme(const std::string& address) {
  for (const char* scheme : {"http://", "https://"}) {
    const std::string s(scheme);
    if (address.compare(0, s.size(), s) == 0) return address.substr(s.size());
  }
  return address;
}

// `host:port` as the numeric address gRPC's ipv4:/ipv6: targets take (`[v6]:port`), resolving a
// name; whether it is IPv6.
std::pair<std::string, bool> numeric(const std::string& part, const std::string& list) {
  const auto colon = part.rfind(':');
  if (colon == std::string::npos || colon == 0 || colon + 1 == part.size()) {
    throw std::invalid_argument("address " + part + " in " + list + ": host:port");
  }
  std::string host = part.substr(0, colon);
  const std::string port = part.substr(colon + 1);
  if (host.front() == '[' && host.back() == ']') host = host.substr(1, host.size() - 2);
  addrinfo hints{};
  hints.ai_socktype = SOCK_STREAM;
  addrinfo* found = nullptr;
  if (getaddrinfo(host.c_str(), port.c_str(), &hints, &found) != 0 || found == nullptr) {
    throw std::invalid_argument("address " + part + " in " + list + ": " + host + " does not resolve");
  }
  char text[INET6_ADDRSTRLEN] = {};
  const bool v6 = found->ai_family == AF_INET6;
  const void* ip = v6 ? static_cast<const void*>(&reinterpret_cast<sockaddr_in6*>(found->ai_addr)->sin6_addr)
                      : static_cast<const void*>(&reinterpret_cast<sockaddr_in*>(found->ai_addr)->sin_addr);
  inet_ntop(found->ai_family, ip, text, sizeof text);
  freeaddrinfo(found);
  return {v6 ? "[" + std::string(text) + "]:" + port : std::string(text) + ":" + port, v6};
}

}  // namespace

std::string channel_target(const std::string& address) {
  if (address.find(',') == std::string::npos) return without_scheme(address);
  std::string target;
  std::set<std::string> seen;
  int v6 = 0, n = 0;
  std::stringstream parts(address);
  for (std::string part; std::getline(parts, part, ',');) {
    const auto first = part.find_first_not_of(' ');
    part = first == std::string::npos ? "" : without_scheme(part.substr(first, part.find_last_not_of(' ') - first + 1));
    if (part.empty()) throw std::invalid_argument("address list " + address + ": an address is empty");
    if (!seen.insert(part).second) throw std::invalid_argument("address list " + address + ": " + part + " is there twice");
    const auto [ip, is_v6] = numeric(part, address);
    v6 += is_v6;
    ++n;
    target += (target.empty() ? "" : ",") + ip;
  }
  if (v6 != 0 && v6 != n) throw std::invalid_argument("address list " + address + ": it mixes IPv4 and IPv6");
  return (v6 ? "ipv6:" : "ipv4:") + target;
}

const std::string& service_config() {
  static const std::string config = R"({
    "loadBalancingConfig": [{"round_robin": {}}],
    "methodConfig": [{
      "name": [{"service": "prr.v1.Policy", "method": "GetAction"},
               {"service": "prr.v1.Policy", "method": "GetActions"}],
      "retryPolicy": {"maxAttempts": )" + std::to_string(kRetryAttempts) + R"(, "initialBackoff": "0.025s",
                      "maxBackoff": "0.1s", "backoffMultiplier": 2,
                      "retryableStatusCodes": ["UNAVAILABLE"]}
    }]
  })";
  return config;
}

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
  const std::string target = channel_target(options.address);
  grpc::ChannelArguments args;
  if (own_connection) args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
  args.SetServiceConfigJSON(service_config());
  if (target.compare(0, 5, "ipv4:") == 0 || target.compare(0, 5, "ipv6:") == 0) {
    // gRPC's default authority of a list target is the whole list, commas and all, which HTTP/2
    // servers refuse (RST_STREAM PROTOCOL_ERROR): the first replica as given stands in.
    const std::string first = options.address.substr(0, options.address.find(','));
    args.SetString(GRPC_ARG_DEFAULT_AUTHORITY, without_scheme(first.substr(first.find_first_not_of(' '))));
  }
  args.SetInt(GRPC_ARG_ENABLE_RETRIES, 1);
  std::shared_ptr<grpc::ChannelCredentials> credentials = grpc::InsecureChannelCredentials();
  if (options.tls || !options.tls_ca_file.empty()) {
    grpc::SslCredentialsOptions ssl;
    if (!options.tls_ca_file.empty()) ssl.pem_root_certs = file_text(options.tls_ca_file, "CA file");
    credentials = grpc::SslCredentials(ssl);
    if (!options.tls_server_name.empty()) {
      args.SetString(GRPC_SSL_TARGET_NAME_OVERRIDE_ARG, options.tls_server_name);
    }
  }
  return grpc::CreateCustomChannel(target, credentials, args);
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
  // Ended between requests, not by the game: a replica draining, or its connection gone.
  bool ended_idle() {
    std::lock_guard<std::mutex> lock(mu_);
    return done_ && !waiting_ && !closing_ &&
           (status_.ok() || status_.error_code() == grpc::StatusCode::UNAVAILABLE);
  }
  // Ended, with a request out, in a way another replica may answer: UNAVAILABLE, or an end the
  // game did not ask for.
  bool broken() {
    std::lock_guard<std::mutex> lock(mu_);
    return done_ && !closing_ && !answered_ &&
           (status_.error_code() == grpc::StatusCode::UNAVAILABLE || (waiting_ && status_.ok()));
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
  return std::unique_ptr<ActionStream>(new ActionStream(channel_, options_));
}

ActionStream::ActionStream(std::shared_ptr<grpc::Channel> channel, ChannelOptions options)
    : stub_(v1::Policy::NewStub(channel)),
      options_(std::move(options)),
      reactor_(std::make_unique<Reactor>(stub_.get(), options_)) {}
ActionStream::~ActionStream() { reactor_->cancel_and_wait(); }

bool ActionStream::reopen_if_broken() {
  if (streams_for_request_ >= kRetryAttempts || !reactor_->broken()) return false;
  ++streams_for_request_;
  ++reopens_;
  reactor_->cancel_and_wait();
  // The same short backoff as the unary retries: the channel takes the dead replica out of its
  // rotation in the meantime.
  std::this_thread::sleep_for(std::chrono::milliseconds(25 << (streams_for_request_ - 2)));
  reactor_ = std::make_unique<Reactor>(stub_.get(), options_);
  return reactor_->send(unanswered_);
}

bool ActionStream::send(const v1::GetActionRequest& request) {
  if (reactor_->ended_idle()) {
    // A stream the daemon ended between requests (a replica draining): open another.
    reactor_->cancel_and_wait();
    reactor_ = std::make_unique<Reactor>(stub_.get(), options_);
    ++reopens_;
  }
  if (!reactor_->send(request)) return false;
  unanswered_ = request;
  streams_for_request_ = 1;
  return true;
}
bool ActionStream::poll(v1::GetActionResponse* response, double* latency_seconds) {
  if (reactor_->poll(response, latency_seconds)) return true;
  reopen_if_broken();
  return false;
}
bool ActionStream::wait(v1::GetActionResponse* response, std::chrono::milliseconds timeout,
                        double* latency_seconds) {
  const auto until = Clock::now() + timeout;
  while (true) {
    const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(until - Clock::now());
    if (reactor_->wait(response, std::max(left, std::chrono::milliseconds(0)), latency_seconds)) return true;
    if (Clock::now() >= until || !reopen_if_broken()) return false;
  }
}
bool ActionStream::waiting() const { return reactor_->waiting(); }
bool ActionStream::ended() const { return reactor_->ended(); }
grpc::Status ActionStream::finish(std::chrono::milliseconds timeout) { return reactor_->finish(timeout); }

}  // namespace prr
