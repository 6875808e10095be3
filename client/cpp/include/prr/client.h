// prr's C++ client: a channel to prrd (bearer token, TLS), the Policy service (GetAction,
// GetActions, StreamActions) and the errors it raises. `prr/attach.h` adds remote environments.
// The messages are prr.v1's own (proto/prr/v1/*.proto), generated into `prr/v1/*.pb.h`.
#pragma once

#include <grpcpp/grpcpp.h>

#include <chrono>
#include <memory>
#include <stdexcept>
#include <string>

#include "prr/v1/policy.grpc.pb.h"

namespace prr {

/// Where prrd is and how to reach it.
struct ChannelOptions {
  /// `host:port` of prrd's gRPC listener (`http://` or `https://` in front is accepted); for
  /// serving replicas, several of them separated by commas (names resolved once, when the
  /// channel is made) or `dns:///host:port` (every address the name resolves to, re-resolved by
  /// gRPC). Calls are balanced round-robin, and GetAction and GetActions are retried by gRPC on
  /// the next replica when one is UNAVAILABLE (kRetryAttempts attempts in all).
  std::string address;
  /// The bearer token sent as `authorization: Bearer <token>` (empty: none).
  std::string token;
  /// A PEM file of the CA that signed the daemon's certificate: the channel speaks TLS. Empty:
  /// plain text, unless `tls` is set (then the system's roots are trusted).
  std::string tls_ca_file;
  /// Speak TLS even without `tls_ca_file`.
  bool tls = false;
  /// The name the certificate must carry, when it is not the host of `address` (e.g.
  /// `localhost` for `127.0.0.1:50051`).
  std::string tls_server_name;
  /// The deadline of each unary call (GetAction, GetActions); streams have none.
  std::chrono::milliseconds call_timeout{30000};
};

/// Attempts of an action call (the first included) and of a StreamActions request (one per
/// stream it is sent on).
constexpr int kRetryAttempts = 3;

/// The gRPC target of `address` (see ChannelOptions.address): `ipv4:a:1,b:2` for a list, the
/// address itself otherwise; std::invalid_argument for a malformed list or a name that does not
/// resolve.
std::string channel_target(const std::string& address);

/// The service config every channel carries: round_robin, and the retry policy of GetAction and
/// GetActions (UNAVAILABLE, kRetryAttempts attempts, 25 ms backoff doubling to 100 ms).
const std::string& service_config();

/// A call that prrd (or gRPC) ended with a status other than OK: the code and the daemon's
/// message. `what()` reads `Policy.GetAction: NOT_FOUND: model ...`.
class StatusError : public std::runtime_error {
 public:
  StatusError(const std::string& call, const grpc::Status& status);
  /// The status code, e.g. `grpc::StatusCode::UNAUTHENTICATED`.
  grpc::StatusCode code() const { return code_; }
  /// The daemon's message, e.g. the field and the reason of an INVALID_ARGUMENT.
  const std::string& details() const { return details_; }

 private:
  grpc::StatusCode code_;
  std::string details_;
};

/// The token in the file at `path`, trimmed; std::invalid_argument naming the file when it is
/// missing, empty or holds characters a header cannot carry.
std::string read_token(const std::string& path);

/// The status code's name, e.g. `UNAVAILABLE`.
const char* status_name(grpc::StatusCode code);

/// A channel to `options.address`, TLS when asked. `own_connection` keeps gRPC from sharing the
/// TCP connection with other channels to the same address (prrd caps the streams per
/// connection). std::invalid_argument for an empty address, an unreadable CA file or a token a
/// header cannot carry.
std::shared_ptr<grpc::Channel> make_channel(const ChannelOptions& options, bool own_connection = false);

/// Adds the options' bearer token (if any) to a call's context.
void authorize(grpc::ClientContext* context, const ChannelOptions& options);

class ActionStream;

/// The Policy service of one daemon: actions of a served model for observations. Its calls may
/// come from several threads at once.
class Policy {
 public:
  /// Connects lazily: the first call dials.
  explicit Policy(ChannelOptions options);
  /// Shares `channel` (e.g. one per process); `options` gives the token and the deadline.
  Policy(ChannelOptions options, std::shared_ptr<grpc::Channel> channel);

  /// One action for one observation; StatusError on any status but OK.
  v1::GetActionResponse get_action(const v1::GetActionRequest& request);
  /// The common case: `model`'s latest version, sampled (or `greedy`).
  v1::GetActionResponse get_action(const std::string& model, const std::string& task,
                                   const std::vector<float>& observation, bool greedy = false);
  /// One action per row of `request.observations`; StatusError on any status but OK.
  v1::GetActionsResponse get_actions(const v1::GetActionsRequest& request);
  /// A new StreamActions stream (one per match, say): requests answered in order.
  std::unique_ptr<ActionStream> stream_actions();

 private:
  // A unary call with the token and the deadline; StatusError unless OK.
  template <typename Response, typename Request, typename Method>
  Response unary(const char* name, const Request& request, Method method);

  ChannelOptions options_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::Policy::Stub> stub_;
};

/// One StreamActions stream driven from a game loop that must never block: `send` a request,
/// `poll` for its answer at the next frame (gRPC's threads deliver it), or `wait` for it.
/// One request is out at a time. A request the daemon refuses ends the stream with its status.
/// When the stream breaks with UNAVAILABLE (its replica died) or the daemon ends it while a
/// request is out (a replica draining), `poll`, `wait` and `send` open another stream, which the
/// channel puts on another replica, and send the unanswered request again: up to
/// kRetryAttempts streams per request, counted by `reopens()`.
class ActionStream {
 public:
  ~ActionStream();
  ActionStream(const ActionStream&) = delete;
  ActionStream& operator=(const ActionStream&) = delete;

  /// Sends `request` when the previous one was answered; false while it is out or once the
  /// stream ended.
  bool send(const v1::GetActionRequest& request);
  /// The answer to the last request, if it arrived (and how long it took, in seconds).
  bool poll(v1::GetActionResponse* response, double* latency_seconds = nullptr);
  /// Waits up to `timeout` for the answer; false when none came (the stream may have ended:
  /// `ended()`, `finish()`).
  bool wait(v1::GetActionResponse* response, std::chrono::milliseconds timeout,
            double* latency_seconds = nullptr);
  /// A request is out and unanswered.
  bool waiting() const;
  /// The stream ended (its status is `finish()`'s).
  bool ended() const;
  /// Closes the sending side and waits up to `timeout` for the stream to end (then cancels
  /// it); the stream's final status (OK after a clean close).
  grpc::Status finish(std::chrono::milliseconds timeout = std::chrono::seconds(10));
  /// Streams opened again after one broke.
  int reopens() const { return reopens_; }

 private:
  friend class Policy;
  class Reactor;
  ActionStream(std::shared_ptr<grpc::Channel> channel, ChannelOptions options);
  // Opens another stream and resends the unanswered request when the stream broke in a way
  // another replica may not; false when it did not (or the attempts are spent).
  bool reopen_if_broken();

  std::unique_ptr<v1::Policy::Stub> stub_;
  ChannelOptions options_;
  std::unique_ptr<Reactor> reactor_;
  v1::GetActionRequest unanswered_;
  int streams_for_request_ = 1;
  int reopens_ = 0;
};

}  // namespace prr
