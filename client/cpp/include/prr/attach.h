// Remote environments: a game implements VectorEnv for N instances of its environment and calls
// `attach`, which feeds a prrd training job over prr.v1.Environments.Attach
// (proto/prr/v1/environments.proto) until the daemon detaches the game, attaching again with a
// bounded backoff when the daemon goes away (a restart).
#pragma once

#include <chrono>
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "prr/client.h"

namespace prr {

/// The protocol version this library speaks.
constexpr uint32_t kProtocolVersion = 1;

/// An environment's action space: `size` discrete actions, or a real vector of `size` numbers.
struct ActionSpace {
  /// Discrete or continuous.
  enum class Kind { kDiscrete, kContinuous };
  /// Which one.
  Kind kind = Kind::kDiscrete;
  /// The number of actions, or the vector's dimension.
  uint32_t size = 0;
  /// `n` discrete actions.
  static ActionSpace discrete(uint32_t n) { return {Kind::kDiscrete, n}; }
  /// A real vector of `dim` numbers.
  static ActionSpace continuous(uint32_t dim) { return {Kind::kContinuous, dim}; }
};

/// The action the daemon chose for one instance: `discrete` for a discrete space (below its
/// size), `continuous` (the space's `size` numbers) for a continuous one.
struct Action {
  /// The index of a discrete action.
  uint32_t discrete = 0;
  /// A continuous action.
  std::vector<float> continuous;
};

/// One `ActionBatch`: an action per instance, in instance order.
struct Actions {
  /// The batch's number on this connection (1, 2, ...).
  uint64_t batch = 0;
  /// The number of PPO updates behind the policy that chose them (in the job's current phase).
  uint64_t policy_version = 0;
  /// `actions[i]` is for instance `i`.
  std::vector<Action> actions;
};

/// What one instance did with its action, as Gymnasium's vector environments with autoreset
/// report it.
struct InstanceStep {
  /// The next observation (`observation_size` numbers); when the episode ended, the first of
  /// the next episode.
  std::vector<float> observation;
  /// The reward for the action.
  float reward = 0;
  /// The episode ended in a terminal state.
  bool terminated = false;
  /// The episode was cut off (a time limit): `final_observation` is where.
  bool truncated = false;
  /// The observation the episode was cut off at (needed when `truncated`).
  std::vector<float> final_observation;
  /// The episode the action was taken in (any numbering the game likes, for its records).
  uint64_t episode_id = 0;
};

/// A game's environment instances, stepped together. `attach` calls `reset` at every
/// connection (the daemon drops the unfinished episodes of a connection that broke), then
/// `step` once per ActionBatch. Numbers must be finite.
class VectorEnv {
 public:
  virtual ~VectorEnv() = default;
  /// The number of instances (1 or more).
  virtual int instances() const = 0;
  /// The length of one observation.
  virtual int observation_size() const = 0;
  /// The action space.
  virtual ActionSpace action_space() const = 0;
  /// Starts an episode in every instance: fills `observations` (`instances() *
  /// observation_size()` numbers, row `i` is instance `i`'s) and `episode_ids` (one each).
  virtual void reset(std::vector<float>& observations, std::vector<uint64_t>& episode_ids) = 0;
  /// Applies `actions.actions[i]` to instance `i` and fills `steps[i]` (`steps` has one entry
  /// per instance, reused from the last batch); an instance whose episode ends starts the next.
  virtual void step(const Actions& actions, std::vector<InstanceStep>& steps) = 0;
};

/// Which job to feed and how hard to try.
struct AttachOptions {
  /// The daemon, and the admin or environment token (`prrd serve --env-token-file`).
  ChannelOptions channel;
  /// The job's id; or empty, with `environment`.
  std::string job_id;
  /// The remote environment's name (`remote:NAME` of a job): the oldest job that waits for it.
  std::string environment;
  /// The task (needed for an acquisition with several remote tasks).
  std::string task;
  /// The game's name and version, for the daemon's logs and WatchJob.
  std::string client_name = "prr-cpp", client_version = "1";
  /// Failed attempts in a row (connecting, or a stream that broke before the daemon detached
  /// the game) after which `attach` gives up; an attempt that attached starts a new count.
  int max_reconnects = 10;
  /// The wait after the first failed attempt; it doubles up to `max_backoff`.
  std::chrono::milliseconds backoff{200}, max_backoff{5000};
  /// Where progress lines go (attached, reconnecting); empty: standard error, `prr attach: `.
  std::function<void(const std::string&)> log;
};

/// How an attachment ended, over every connection.
struct AttachReport {
  /// The daemon's reason for detaching the game, e.g. `job 7 succeeded`.
  std::string reason;
  /// Action batches answered, instance steps taken, episodes ended.
  uint64_t batches = 0, steps = 0, episodes = 0;
  /// Handshakes that attached, and waits before another attempt.
  int connections = 0, reconnects = 0;
  /// Seconds spent in VectorEnv::step.
  double env_seconds = 0;
  /// The policy version of the last ActionBatch.
  uint64_t policy_version = 0;
};

/// Runs `env` as the remote environment of the job `options` names until the daemon detaches
/// it. A refusal (NOT_FOUND, UNAUTHENTICATED, FAILED_PRECONDITION, INVALID_ARGUMENT, ...) is a
/// StatusError at once; a lost connection (UNAVAILABLE and the like) is attempted again after
/// the backoff, and std::runtime_error ends it after `max_reconnects` failures in a row. A
/// VectorEnv that breaks its contract (a wrong size, a number that is not finite) is a
/// std::invalid_argument naming the instance and the field.
AttachReport attach(VectorEnv& env, const AttachOptions& options);

}  // namespace prr
