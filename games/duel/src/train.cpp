// `attach`: N matches as the remote environment of a prrd job, through prr::attach (client/cpp):
// the matches are a prr::VectorEnv, the library runs the protocol and attaches again after a
// lost connection, at most --max-reconnects times in a row.
#include <cstdio>
#include <deque>
#include <numeric>
#include <vector>

#include "duel/observation.h"
#include "modes.h"
#include "prr/attach.h"

namespace duel {
namespace {

struct AttachSettings {
  prr::AttachOptions options;
  std::string returns_csv;
  MatchConfig match;
  int instances = 1;
  uint64_t seed = 0;
};

// The N matches of this process and their episode bookkeeping.
class Matches : public prr::VectorEnv {
 public:
  Matches(const AttachSettings& s, std::FILE* csv) : seed_(s.seed), csv_(csv) {
    for (int i = 0; i < s.instances; ++i) matches_.emplace_back(s.match, 0);
    episode_ids_.resize(matches_.size());
  }
  int instances() const override { return static_cast<int>(matches_.size()); }
  int observation_size() const override { return kObservationSize; }
  prr::ActionSpace action_space() const override { return prr::ActionSpace::discrete(kActions); }
  // At every connection every match starts a new episode: the daemon discarded the others.
  void reset(std::vector<float>& observations, std::vector<uint64_t>& ids) override {
    for (size_t i = 0; i < matches_.size(); ++i) {
      new_episode(i);
      matches_[i].observe(&observations[i * kObservationSize]);
      ids[i] = episode_ids_[i];
    }
  }
  void step(const prr::Actions& batch, std::vector<prr::InstanceStep>& out) override {
    for (size_t i = 0; i < matches_.size(); ++i) {
      const StepResult r = matches_[i].step(static_cast<int>(batch.actions[i].discrete));
      prr::InstanceStep& step = out[i];
      step.reward = r.reward;
      step.episode_id = episode_ids_[i];
      step.terminated = r.terminated;
      step.truncated = r.truncated;
      if (r.truncated) observe(i, &step.final_observation);
      if (r.terminated || r.truncated) {
        recent_.push_back(matches_[i].episode_return());
        if (recent_.size() > 100) recent_.pop_front();
        if (csv_) {
          const State& st = matches_[i].state();
          std::fprintf(csv_, "%lld,%zu,%llu,%llu,%.6f,%d,%d\n", ++episodes_, i,
                       static_cast<unsigned long long>(episode_ids_[i]),
                       static_cast<unsigned long long>(batch.policy_version), matches_[i].episode_return(),
                       st.winner() == 0 ? 1 : 0, st.frame);
        }
        new_episode(i);
      }
      observe(i, &step.observation);
    }
  }
  // The mean return of the last 100 episodes, and how many there were.
  double mean_recent() const {
    return recent_.empty() ? 0.0
                           : std::accumulate(recent_.begin(), recent_.end(), 0.0) / static_cast<double>(recent_.size());
  }
  size_t recent() const { return recent_.size(); }

 private:
  void new_episode(size_t i) {
    episode_ids_[i] = next_episode_++;
    matches_[i].reset(seed_ * 1000003ULL + episode_ids_[i]);
  }
  void observe(size_t i, std::vector<float>* out) const {
    out->resize(kObservationSize);
    matches_[i].observe(out->data());
  }
  const uint64_t seed_;
  std::FILE* csv_;  // --returns-csv: one line per episode that ended
  std::vector<Match> matches_;
  std::vector<uint64_t> episode_ids_;
  uint64_t next_episode_ = 0;
  long long episodes_ = 0;
  std::deque<float> recent_;
};

AttachSettings settings_of(int argc, char** argv) {
  const Options o(argc, argv, 2,
                  {"addr", "token-file", "job", "env", "task", "me", "opponent", "instances", "seed",
                   "difficulty", "episode-seconds", "max-reconnects", "returns-csv"},
                  {});
  AttachSettings s;
  prr::AttachOptions& a = s.options;
  a.channel.address = o.required("addr");
  a.channel.token = token_of(o.required("token-file"));
  a.job_id = o.str("job", "");
  a.environment = o.str("env", "");
  if (a.job_id.empty() == a.environment.empty()) throw UsageError("give exactly one of --job and --env");
  a.task = o.str("task", "");
  if (!parse_role(o.required("me"), &s.match.me)) throw UsageError("--me must be HX, TY or SM");
  if (!parse_role(o.required("opponent"), &s.match.opponent)) {
    throw UsageError("--opponent must be HX, TY or SM");
  }
  s.instances = static_cast<int>(o.integer("instances", 8, 1, 1024));
  s.seed = static_cast<uint64_t>(o.integer("seed", 0, 0, 1LL << 40));
  s.match.opponent_difficulty = static_cast<float>(o.real("difficulty", 0.6, 0.0, 1.0));
  s.match.time_limit_seconds = static_cast<float>(o.real("episode-seconds", 20.0, 0.1, 3600.0));
  a.max_reconnects = static_cast<int>(o.integer("max-reconnects", 10, 0, 1000000));
  a.client_name = std::string("duel-game-") + role_name(s.match.me) + "-vs-" + role_name(s.match.opponent);
  a.log = [](const std::string& line) { std::fprintf(stderr, "duel-game attach: %s\n", line.c_str()); };
  s.returns_csv = o.str("returns-csv", "");
  return s;
}

}  // namespace

int run_attach(int argc, char** argv) {
  const AttachSettings s = settings_of(argc, argv);
  std::FILE* csv = nullptr;
  if (!s.returns_csv.empty()) {
    csv = std::fopen(s.returns_csv.c_str(), "w");
    if (!csv) throw UsageError("--returns-csv " + s.returns_csv + ": cannot be written");
    std::fputs("episode,instance,episode_id,policy_version,return,win,frames\n", csv);
  }
  Matches games(s, csv);
  const auto start = std::chrono::steady_clock::now();
  prr::AttachReport r;
  try {
    r = prr::attach(games, s.options);
  } catch (...) {
    if (csv) std::fclose(csv);
    throw;
  }
  if (csv) std::fclose(csv);
  const double total = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  std::printf("detached: %s\n", r.reason.c_str());
  std::printf("batches %llu, steps %llu, episodes %llu, mean return of the last %zu %.3f\n",
              static_cast<unsigned long long>(r.batches), static_cast<unsigned long long>(r.steps),
              static_cast<unsigned long long>(r.episodes), games.recent(), games.mean_recent());
  std::printf("connections %d, reconnects %d, %.1f s in all, %.2f s stepping the game\n", r.connections,
              r.reconnects, total, r.env_seconds);
  return 0;
}

}  // namespace duel
