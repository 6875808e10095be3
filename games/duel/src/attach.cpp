// `attach`: hosts N matches as the remote environment of a prrd job (prr.v1.Environments.Attach,
// proto/prr/v1/environments.proto): AttachRequest, Attached, Reset, then ActionBatch/StepBatch in
// lock-step until the daemon sends Detached. A lost connection or UNAVAILABLE attaches again
// after a backoff (200 ms doubling to 5 s), at most --max-reconnects times in a row.
#include <grpcpp/grpcpp.h>

#include <chrono>
#include <cstdio>
#include <deque>
#include <numeric>
#include <stdexcept>
#include <thread>
#include <vector>

#include "duel/observation.h"
#include "modes.h"
#include "net.h"
#include "prr/v1/environments.grpc.pb.h"

namespace duel {
namespace {

using prr::v1::GameMessage;
using prr::v1::TrainerMessage;
using Stream = grpc::ClientReaderWriter<GameMessage, TrainerMessage>;

constexpr uint32_t kProtocolVersion = 1;

struct AttachSettings {
  std::string addr, token, job, environment, task, returns_csv;
  MatchConfig match;
  int instances = 1;
  uint64_t seed = 0;
  int max_reconnects = 10;
};

struct Stats {
  long long batches = 0, steps = 0, episodes = 0;
  int connections = 0, reconnects = 0;
  double env_seconds = 0;
  std::deque<float> recent;  // returns of the last 100 episodes
  std::string detached;
  std::FILE* csv = nullptr;  // --returns-csv: one line per episode that ended
  uint64_t policy_version = 0;
};

enum class Outcome { kDetached, kRetry };

// The N matches of this process and their episode bookkeeping.
class Instances {
 public:
  explicit Instances(const AttachSettings& s) : settings_(s) {
    for (int i = 0; i < s.instances; ++i) matches_.emplace_back(s.match, 0);
    episode_ids_.resize(static_cast<size_t>(s.instances));
  }
  // Every instance starts a new episode (at every connection: the daemon discarded the others).
  void reset_all(prr::v1::Reset* out) {
    for (size_t i = 0; i < matches_.size(); ++i) {
      new_episode(i);
      append(i, out->mutable_observations());
      out->add_episode_ids(episode_ids_[i]);
    }
  }
  void step(const prr::v1::ActionBatch& batch, prr::v1::StepBatch* out, Stats* stats);
  int size() const { return static_cast<int>(matches_.size()); }

 private:
  void new_episode(size_t i) {
    episode_ids_[i] = next_episode_++;
    matches_[i].reset(settings_.seed * 1000003ULL + episode_ids_[i]);
  }
  void append(size_t i, google::protobuf::RepeatedField<float>* out) {
    float obs[kObservationSize];
    matches_[i].observe(obs);
    out->Add(obs, obs + kObservationSize);
  }
  const AttachSettings& settings_;
  std::vector<Match> matches_;
  std::vector<uint64_t> episode_ids_;
  uint64_t next_episode_ = 0;
};

void Instances::step(const prr::v1::ActionBatch& batch, prr::v1::StepBatch* out, Stats* stats) {
  if (batch.actions_size() != size()) {
    throw std::runtime_error("ActionBatch " + std::to_string(batch.batch()) + " has " +
                             std::to_string(batch.actions_size()) + " actions for " +
                             std::to_string(size()) + " instances");
  }
  const auto start = std::chrono::steady_clock::now();
  out->set_batch(batch.batch());
  for (size_t i = 0; i < matches_.size(); ++i) {
    const prr::v1::Action& a = batch.actions(static_cast<int>(i));
    if (a.kind_case() != prr::v1::Action::kDiscrete || a.discrete() >= kActions) {
      throw std::runtime_error("ActionBatch " + std::to_string(batch.batch()) + ": action " +
                               std::to_string(i) + " is not a discrete action below 19");
    }
    const StepResult r = matches_[i].step(static_cast<int>(a.discrete()));
    prr::v1::InstanceStep* step = out->add_steps();
    step->set_reward(r.reward);
    step->set_episode_id(episode_ids_[i]);
    if (r.terminated || r.truncated) {
      step->set_terminated(r.terminated);
      step->set_truncated(r.truncated);
      if (r.truncated) append(i, step->mutable_final_observation());
      ++stats->episodes;
      stats->recent.push_back(matches_[i].episode_return());
      if (stats->csv) {
        const State& st = matches_[i].state();
        std::fprintf(stats->csv, "%lld,%zu,%llu,%llu,%.6f,%d,%d\n", stats->episodes, i,
                     static_cast<unsigned long long>(episode_ids_[i]),
                     static_cast<unsigned long long>(stats->policy_version),
                     matches_[i].episode_return(), st.winner() == 0 ? 1 : 0, st.frame);
      }
      if (stats->recent.size() > 100) stats->recent.pop_front();
      new_episode(i);
    }
    append(i, step->mutable_observation());
  }
  stats->env_seconds +=
      std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
}

prr::v1::AttachRequest attach_request(const AttachSettings& s) {
  prr::v1::AttachRequest r;
  r.set_protocol_version(kProtocolVersion);
  r.set_job_id(s.job);
  r.set_environment(s.environment);
  r.set_task(s.task);
  r.set_observation_size(kObservationSize);
  r.mutable_action_space()->mutable_discrete()->set_n(kActions);
  r.set_instances(static_cast<uint32_t>(s.instances));
  r.set_client_name(std::string("duel-game-") + role_name(s.match.me) + "-vs-" +
                    role_name(s.match.opponent));
  r.set_client_version("1");
  return r;
}

// The stream ended: a retry for UNAVAILABLE or an end without Detached, an error otherwise.
Outcome ended(Stream& stream, const char* what) {
  const grpc::Status status = stream.Finish();
  if (status.ok() || status.error_code() == grpc::StatusCode::UNAVAILABLE) {
    std::fprintf(stderr, "duel-game attach: %s: %s\n", what,
                 status.ok() ? "the daemon ended the stream without Detached"
                             : status.error_message().c_str());
    return Outcome::kRetry;
  }
  throw std::runtime_error(std::string("Attach refused (") + status_name(status.error_code()) +
                           "): " + status.error_message());
}

void check_attached(const prr::v1::Attached& a, int instances) {
  if (a.protocol_version() != kProtocolVersion) {
    throw std::runtime_error("the daemon answered protocol " + std::to_string(a.protocol_version()));
  }
  if (a.instances() != static_cast<uint32_t>(instances)) {
    throw std::runtime_error("the daemon accepted " + std::to_string(a.instances()) + " of " +
                             std::to_string(instances) + " instances");
  }
}

// One connection, from AttachRequest to Detached or a lost stream.
Outcome attach_once(prr::v1::Environments::Stub& stub, const AttachSettings& s, Instances& games,
                    Stats* stats, bool* attached) {
  grpc::ClientContext ctx;
  if (!s.token.empty()) ctx.AddMetadata("authorization", "Bearer " + s.token);
  std::unique_ptr<Stream> stream = stub.Attach(&ctx);
  GameMessage out;
  *out.mutable_attach() = attach_request(s);
  TrainerMessage in;
  if (!stream->Write(out) || !stream->Read(&in)) return ended(*stream, "attaching");
  if (in.has_detached()) {
    stats->detached = in.detached().reason();
    stream->WritesDone();
    stream->Finish();
    return Outcome::kDetached;
  }
  if (!in.has_attached()) throw std::runtime_error("the daemon's first message is not Attached");
  check_attached(in.attached(), games.size());
  *attached = true;
  ++stats->connections;
  std::fprintf(stderr, "duel-game attach: attached to job %s task %s as %s (%d instances)\n",
               in.attached().job_id().c_str(), in.attached().task().c_str(),
               in.attached().connection_id().c_str(), games.size());
  out.Clear();
  games.reset_all(out.mutable_reset());
  for (uint64_t expected = 1;; ++expected) {
    if (!stream->Write(out) || !stream->Read(&in)) return ended(*stream, "stepping");
    if (in.has_detached()) {
      stats->detached = in.detached().reason();
      stream->WritesDone();
      stream->Finish();
      return Outcome::kDetached;
    }
    if (!in.has_actions() || in.actions().batch() != expected) {
      ctx.TryCancel();
      throw std::runtime_error("expected ActionBatch " + std::to_string(expected));
    }
    out.Clear();
    stats->policy_version = in.actions().policy_version();
    games.step(in.actions(), out.mutable_step(), stats);
    ++stats->batches;
    stats->steps += games.size();
  }
}

AttachSettings settings_of(int argc, char** argv) {
  const Options o(argc, argv, 2,
                  {"addr", "token-file", "job", "env", "task", "me", "opponent", "instances", "seed",
                   "difficulty", "episode-seconds", "max-reconnects", "returns-csv"},
                  {});
  AttachSettings s;
  s.addr = o.required("addr");
  s.token = read_token(o.required("token-file"));
  s.job = o.str("job", "");
  s.environment = o.str("env", "");
  if (s.job.empty() == s.environment.empty()) throw UsageError("give exactly one of --job and --env");
  s.task = o.str("task", "");
  if (!parse_role(o.required("me"), &s.match.me)) throw UsageError("--me must be HX, TY or SM");
  if (!parse_role(o.required("opponent"), &s.match.opponent)) {
    throw UsageError("--opponent must be HX, TY or SM");
  }
  s.instances = static_cast<int>(o.integer("instances", 8, 1, 1024));
  s.seed = static_cast<uint64_t>(o.integer("seed", 0, 0, 1LL << 40));
  s.match.opponent_difficulty = static_cast<float>(o.real("difficulty", 0.6, 0.0, 1.0));
  s.match.time_limit_seconds = static_cast<float>(o.real("episode-seconds", 20.0, 0.1, 3600.0));
  s.max_reconnects = static_cast<int>(o.integer("max-reconnects", 10, 0, 1000000));
  s.returns_csv = o.str("returns-csv", "");
  return s;
}

}  // namespace

int run_attach(int argc, char** argv) {
  const AttachSettings s = settings_of(argc, argv);
  auto channel = grpc::CreateChannel(s.addr, grpc::InsecureChannelCredentials());
  auto stub = prr::v1::Environments::NewStub(channel);
  Instances games(s);
  Stats stats;
  if (!s.returns_csv.empty()) {
    stats.csv = std::fopen(s.returns_csv.c_str(), "w");
    if (!stats.csv) throw UsageError("--returns-csv " + s.returns_csv + ": cannot be written");
    std::fputs("episode,instance,episode_id,policy_version,return,win,frames\n", stats.csv);
  }
  const auto start = std::chrono::steady_clock::now();
  for (int failures = 0;;) {
    bool attached = false;
    if (attach_once(*stub, s, games, &stats, &attached) == Outcome::kDetached) break;
    failures = attached ? 1 : failures + 1;
    if (failures > s.max_reconnects) {
      std::fprintf(stderr, "duel-game attach: gave up after %d reconnect attempts\n", s.max_reconnects);
      return 1;
    }
    const double delay = std::min(5.0, 0.2 * static_cast<double>(1 << std::min(failures - 1, 5)));
    std::fprintf(stderr, "duel-game attach: reconnecting in %.1f s (attempt %d of %d)\n", delay,
                 failures, s.max_reconnects);
    ++stats.reconnects;
    std::this_thread::sleep_for(std::chrono::duration<double>(delay));
  }
  if (stats.csv) std::fclose(stats.csv);
  const double total = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  const double mean = stats.recent.empty() ? 0.0
                                           : std::accumulate(stats.recent.begin(), stats.recent.end(), 0.0) /
                                                 static_cast<double>(stats.recent.size());
  std::printf("detached: %s\n", stats.detached.c_str());
  std::printf("batches %lld, steps %lld, episodes %lld, mean return of the last %zu %.3f\n",
              stats.batches, stats.steps, stats.episodes, stats.recent.size(), mean);
  std::printf("connections %d, reconnects %d, %.1f s in all, %.2f s stepping the game\n",
              stats.connections, stats.reconnects, total, stats.env_seconds);
  return 0;
}

}  // namespace duel
