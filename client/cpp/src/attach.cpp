// `attach`: AttachRequest, Attached, Reset, then ActionBatch/StepBatch in lock-step until the
// daemon sends Detached. A lost connection attaches again after a backoff (doubling up to
// `max_backoff`), at most `max_reconnects` times in a row.
#include "prr/attach.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <thread>

#include "prr/v1/environments.grpc.pb.h"

namespace prr {
namespace {

using v1::GameMessage;
using v1::TrainerMessage;
using Stream = grpc::ClientReaderWriter<GameMessage, TrainerMessage>;

// A broken stream is worth another attempt, and so is a game that was too slow once
// (DEADLINE_EXCEEDED); a refusal is not.
bool retryable(grpc::StatusCode code) {
  switch (code) {
    case grpc::StatusCode::UNAVAILABLE:
    case grpc::StatusCode::UNKNOWN:
    case grpc::StatusCode::CANCELLED:
    case grpc::StatusCode::INTERNAL:
    case grpc::StatusCode::ABORTED:
    case grpc::StatusCode::DEADLINE_EXCEEDED:
      return true;
    default:
      return false;
  }
}

// How one connection ended: detached (the reason), or broken (why, worth another attempt).
struct Ended {
  bool detached = false;
  std::string why;
};

void check_numbers(const std::vector<float>& v, size_t size, const std::string& what) {
  if (v.size() != size) {
    throw std::invalid_argument(what + " has " + std::to_string(v.size()) + " numbers, expected " +
                                std::to_string(size));
  }
  for (size_t k = 0; k < v.size(); ++k) {
    if (!std::isfinite(v[k])) throw std::invalid_argument(what + "[" + std::to_string(k) + "] is not finite");
  }
}

class Session {
 public:
  Session(VectorEnv& env, const AttachOptions& o, AttachReport* report)
      : env_(env), options_(o), report_(report), instances_(static_cast<size_t>(env.instances())),
        obs_size_(static_cast<size_t>(env.observation_size())), space_(env.action_space()) {
    if (env.instances() < 1) throw std::invalid_argument("VectorEnv::instances() must be 1 or more");
    if (env.observation_size() < 1) throw std::invalid_argument("VectorEnv::observation_size() must be 1 or more");
    if (space_.size < 1) throw std::invalid_argument("VectorEnv::action_space() has size 0");
    if (o.job_id.empty() == o.environment.empty()) {
      throw std::invalid_argument("AttachOptions: give exactly one of job_id and environment");
    }
    steps_.resize(instances_);
    actions_.actions.resize(instances_);
  }

  // One connection, from AttachRequest to Detached or a lost stream; `attached` tells whether
  // the handshake got through.
  Ended run(bool* attached) {
    auto channel = make_channel(options_.channel, true);
    auto stub = v1::Environments::NewStub(channel);
    grpc::ClientContext ctx;
    authorize(&ctx, options_.channel);
    std::unique_ptr<Stream> stream = stub->Attach(&ctx);
    bool finished = false;  // ended() and detached() finish the stream themselves
    try {
      return converse(*stream, attached, &finished);
    } catch (...) {
      // A broken contract (the daemon's or the game's): cancel the call, then leave.
      if (!finished) {
        ctx.TryCancel();
        stream->Finish();
      }
      throw;
    }
  }

  void log(const std::string& line) const {
    if (options_.log) {
      options_.log(line);
    } else {
      std::fprintf(stderr, "prr attach: %s\n", line.c_str());
    }
  }

 private:
  Ended converse(Stream& stream, bool* attached, bool* finished) {
    GameMessage out;
    *out.mutable_attach() = request();
    TrainerMessage in;
    if (!stream.Write(out) || !stream.Read(&in)) return ended(stream, "attaching", finished);
    if (in.has_detached()) return detached(stream, in, finished);
    if (!in.has_attached()) throw std::runtime_error("Environments.Attach: the daemon's first message is not Attached");
    check_attached(in.attached());
    *attached = true;
    ++report_->connections;
    log("attached to job " + in.attached().job_id() + " task " + in.attached().task() + " as " +
        in.attached().connection_id() + " (" + std::to_string(instances_) + " instances)");
    out.Clear();
    reset(out.mutable_reset());
    for (uint64_t expected = 1;; ++expected) {
      if (!stream.Write(out) || !stream.Read(&in)) return ended(stream, "stepping", finished);
      if (in.has_detached()) return detached(stream, in, finished);
      if (!in.has_actions() || in.actions().batch() != expected) {
        throw std::runtime_error("Environments.Attach: expected ActionBatch " + std::to_string(expected));
      }
      out.Clear();
      step(in.actions(), out.mutable_step());
    }
  }

  v1::AttachRequest request() const {
    v1::AttachRequest r;
    r.set_protocol_version(kProtocolVersion);
    r.set_job_id(options_.job_id);
    r.set_environment(options_.environment);
    r.set_task(options_.task);
    r.set_observation_size(static_cast<uint32_t>(obs_size_));
    if (space_.kind == ActionSpace::Kind::kDiscrete) {
      r.mutable_action_space()->mutable_discrete()->set_n(space_.size);
    } else {
      r.mutable_action_space()->mutable_continuous()->set_dim(space_.size);
    }
    r.set_instances(static_cast<uint32_t>(instances_));
    r.set_client_name(options_.client_name);
    r.set_client_version(options_.client_version);
    return r;
  }

  void check_attached(const v1::Attached& a) const {
    if (a.protocol_version() != kProtocolVersion) {
      throw std::runtime_error("Environments.Attach: the daemon answered protocol " +
                               std::to_string(a.protocol_version()) + ", this client speaks " +
                               std::to_string(kProtocolVersion));
    }
    if (a.instances() != instances_) {
      throw std::runtime_error("Environments.Attach: the daemon accepted " + std::to_string(a.instances()) +
                               " of " + std::to_string(instances_) + " instances");
    }
  }

  void reset(v1::Reset* out) {
    observations_.assign(instances_ * obs_size_, 0.0f);
    episode_ids_.assign(instances_, 0);
    env_.reset(observations_, episode_ids_);
    check_numbers(observations_, instances_ * obs_size_, "VectorEnv::reset: observations");
    if (episode_ids_.size() != instances_) {
      throw std::invalid_argument("VectorEnv::reset: " + std::to_string(episode_ids_.size()) +
                                  " episode ids for " + std::to_string(instances_) + " instances");
    }
    out->mutable_observations()->Add(observations_.begin(), observations_.end());
    out->mutable_episode_ids()->Add(episode_ids_.begin(), episode_ids_.end());
  }

  void step(const v1::ActionBatch& batch, v1::StepBatch* out) {
    if (static_cast<size_t>(batch.actions_size()) != instances_) {
      throw std::runtime_error("Environments.Attach: ActionBatch " + std::to_string(batch.batch()) + " has " +
                               std::to_string(batch.actions_size()) + " actions for " +
                               std::to_string(instances_) + " instances");
    }
    actions_.batch = batch.batch();
    actions_.policy_version = batch.policy_version();
    for (size_t i = 0; i < instances_; ++i) {
      const v1::Action& a = batch.actions(static_cast<int>(i));
      Action& mine = actions_.actions[i];
      const bool discrete = space_.kind == ActionSpace::Kind::kDiscrete;
      if (discrete ? (a.kind_case() != v1::Action::kDiscrete || a.discrete() >= space_.size)
                   : (a.kind_case() != v1::Action::kContinuous ||
                      static_cast<uint32_t>(a.continuous().values_size()) != space_.size)) {
        throw std::runtime_error("Environments.Attach: ActionBatch " + std::to_string(batch.batch()) +
                                 ": action " + std::to_string(i) + " does not fit the action space");
      }
      mine.discrete = discrete ? a.discrete() : 0;
      mine.continuous.assign(a.continuous().values().begin(), a.continuous().values().end());
    }
    const auto start = std::chrono::steady_clock::now();
    env_.step(actions_, steps_);
    report_->env_seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    if (steps_.size() != instances_) {
      throw std::invalid_argument("VectorEnv::step: " + std::to_string(steps_.size()) + " steps for " +
                                  std::to_string(instances_) + " instances");
    }
    out->set_batch(batch.batch());
    for (size_t i = 0; i < instances_; ++i) {
      const InstanceStep& s = steps_[i];
      const std::string who = "VectorEnv::step: instance " + std::to_string(i);
      check_numbers(s.observation, obs_size_, who + "'s observation");
      if (!std::isfinite(s.reward)) throw std::invalid_argument(who + "'s reward is not finite");
      v1::InstanceStep* w = out->add_steps();
      w->mutable_observation()->Add(s.observation.begin(), s.observation.end());
      w->set_reward(s.reward);
      w->set_terminated(s.terminated);
      w->set_truncated(s.truncated);
      if (s.truncated && !s.terminated) {
        check_numbers(s.final_observation, obs_size_, who + "'s final_observation");
        w->mutable_final_observation()->Add(s.final_observation.begin(), s.final_observation.end());
      }
      w->set_episode_id(s.episode_id);
      if (s.terminated || s.truncated) ++report_->episodes;
    }
    ++report_->batches;
    report_->steps += instances_;
    report_->policy_version = batch.policy_version();
  }

  Ended detached(Stream& stream, const TrainerMessage& in, bool* finished) {
    report_->reason = in.detached().reason();
    stream.WritesDone();
    stream.Finish();
    *finished = true;
    return {true, ""};
  }

  // The stream ended without Detached: a retry for a lost connection, a StatusError otherwise.
  static Ended ended(Stream& stream, const char* what, bool* finished) {
    const grpc::Status status = stream.Finish();
    *finished = true;
    if (status.ok()) return {false, std::string(what) + ": the daemon ended the stream without Detached"};
    if (retryable(status.error_code())) {
      return {false, std::string(what) + ": " + status_name(status.error_code()) + ": " + status.error_message()};
    }
    throw StatusError("Environments.Attach", status);
  }

  VectorEnv& env_;
  const AttachOptions& options_;
  AttachReport* report_;
  const size_t instances_, obs_size_;
  const ActionSpace space_;
  std::vector<float> observations_;
  std::vector<uint64_t> episode_ids_;
  Actions actions_;
  std::vector<InstanceStep> steps_;
};

}  // namespace

AttachReport attach(VectorEnv& env, const AttachOptions& options) {
  AttachReport report;
  Session session(env, options, &report);
  auto wait = options.backoff;
  for (int failures = 0;;) {
    bool attached = false;
    const Ended end = session.run(&attached);
    if (end.detached) return report;
    if (attached) {  // an attempt that got through the handshake starts a new count
      failures = 0;
      wait = options.backoff;
    }
    if (++failures > options.max_reconnects) {
      throw std::runtime_error("Environments.Attach: gave up after " + std::to_string(failures) +
                               " failed attempts in a row; the last: " + end.why);
    }
    session.log(end.why + "; attaching again in " + std::to_string(wait.count()) + " ms (attempt " +
                std::to_string(failures) + " of " + std::to_string(options.max_reconnects) + ")");
    ++report.reconnects;
    std::this_thread::sleep_for(wait);
    wait = std::min(options.max_backoff, wait * 2);
  }
}

}  // namespace prr
