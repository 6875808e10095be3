// `play`: K matches in one real-time loop at 60 frames a second; the agent's fighter takes its
// actions from prrd over Policy.StreamActions (one prr::ActionStream of client/cpp per match, on
// gRPC's callback API, so the loop never blocks on the network), the opponent is the scripted
// AI. A match asks for an action every 60/H frames; an answer that is not there at the next
// frame is a miss, and the fighter repeats its last action (a late answer is used once it
// arrives). Matches are staggered so that their decision frames spread over the interval.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <memory>
#include <thread>
#include <vector>

#include "duel/observation.h"
#include "modes.h"
#include "prr/client.h"

namespace duel {
namespace {

using Clock = std::chrono::steady_clock;
using prr::v1::GetActionRequest;
using prr::v1::GetActionResponse;

struct PlaySettings {
  prr::ChannelOptions channel;
  std::string model, task;
  uint32_t version = 0;
  bool greedy = false, json = false;
  int matches = 1;
  int per_connection = 64;
  double seconds = 10;
  int decision_hz = 15;
  uint64_t seed = 0;
  MatchConfig match;
};

struct MatchSlot {
  std::unique_ptr<Match> match;
  std::unique_ptr<prr::ActionStream> stream;
  int action = kIdle;
  bool checked = true;  // the last request was already judged on time or missed
  uint64_t episodes = 0;
};

struct Totals {
  long long decisions = 0, on_time = 0, missed = 0, skipped = 0, episodes = 0, wins = 0;
  long long frames = 0, overruns = 0, stream_errors = 0;
  double return_sum = 0;
  std::vector<double> latencies;
};

double percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const size_t i = std::min(v.size() - 1, static_cast<size_t>(q * static_cast<double>(v.size())));
  return v[i];
}

// One frame of one match: judge the last request, maybe ask again, advance the game.
void frame_of(MatchSlot& m, const PlaySettings& s, int index, long long frame, int interval,
              Totals* t, GetActionRequest* request) {
  GetActionResponse answer;
  double latency = 0;
  const bool answered = m.stream->poll(&answer, &latency);
  if (answered) {
    const uint32_t a = answer.action().discrete();
    m.action = a < static_cast<uint32_t>(kActions) ? static_cast<int>(a) : kIdle;
    t->latencies.push_back(latency);
  }
  if (!m.checked) {  // the first frame after a request: was it answered within the frame?
    m.checked = true;
    if (answered) ++t->on_time; else ++t->missed;
  }
  if ((frame + index) % interval == 0) {
    ++t->decisions;
    float obs[kObservationSize];
    m.match->observe(obs);
    request->mutable_observation()->Clear();
    request->mutable_observation()->Add(obs, obs + kObservationSize);
    if (m.stream->send(*request)) m.checked = false; else ++t->skipped;
  }
  const StepResult r = m.match->frame(m.action);
  if (r.terminated || r.truncated) {
    ++t->episodes;
    t->wins += m.match->state().winner() == 0 ? 1 : 0;
    t->return_sum += m.match->episode_return();
    m.match->reset(s.seed * 1000003ULL + static_cast<uint64_t>(index) * 7919ULL + ++m.episodes);
  }
}

void report(const PlaySettings& s, const Totals& t, double wall) {
  const double win_rate = t.episodes ? static_cast<double>(t.wins) / static_cast<double>(t.episodes) : 0;
  const double mean_return = t.episodes ? t.return_sum / static_cast<double>(t.episodes) : 0;
  const double p50 = percentile(t.latencies, 0.50) * 1e3, p99 = percentile(t.latencies, 0.99) * 1e3;
  const double max = percentile(t.latencies, 1.0) * 1e3;
  if (s.json) {
    std::printf("{\"matches\":%d,\"seconds\":%.3f,\"frames\":%lld,\"overruns\":%lld,\"decisions\":%lld,"
                "\"answers\":%zu,\"on_time\":%lld,\"misses\":%lld,\"skipped\":%lld,\"episodes\":%lld,"
                "\"wins\":%lld,\"win_rate\":%.4f,\"mean_return\":%.4f,\"latency_p50_ms\":%.3f,"
                "\"latency_p99_ms\":%.3f,\"latency_max_ms\":%.3f,\"stream_errors\":%lld}\n",
                s.matches, wall, t.frames, t.overruns, t.decisions, t.latencies.size(), t.on_time,
                t.missed, t.skipped, t.episodes, t.wins, win_rate, mean_return, p50, p99, max,
                t.stream_errors);
    return;
  }
  std::printf("play: %d matches of %s vs scripted %s (difficulty %.2f), %.1f s at 60 frames/s, decisions at %d Hz, %s\n",
              s.matches, role_name(s.match.me), role_name(s.match.opponent), s.match.opponent_difficulty,
              wall, s.decision_hz, s.greedy ? "greedy" : "sampled");
  std::printf("episodes %lld, wins %lld (win rate %.3f), mean return %.3f\n", t.episodes, t.wins,
              win_rate, mean_return);
  std::printf("decisions %lld: answered within the frame %lld, missed %lld, not sent (previous still out) %lld\n",
              t.decisions, t.on_time, t.missed, t.skipped);
  std::printf("decision latency p50 %.3f ms, p99 %.3f ms, max %.3f ms (%zu answers)\n", p50, p99, max,
              t.latencies.size());
  std::printf("frames %lld per match, loop overruns %lld, stream errors %lld\n", t.frames, t.overruns,
              t.stream_errors);
}

PlaySettings settings_of(int argc, char** argv) {
  const Options o(argc, argv, 2,
                  {"addr", "token-file", "model", "task", "version", "matches", "seconds", "decision-hz",
                   "me", "opponent", "seed", "difficulty", "episode-seconds", "matches-per-connection"},
                  {"greedy", "json"});
  PlaySettings s;
  s.channel.address = o.required("addr");
  if (o.has("token-file")) s.channel.token = token_of(o.required("token-file"));
  s.model = o.required("model");
  s.task = o.required("task");
  s.version = static_cast<uint32_t>(o.integer("version", 0, 0, 0xffffffffLL));
  s.greedy = o.has("greedy");
  s.json = o.has("json");
  s.matches = static_cast<int>(o.integer("matches", 1, 1, 4096));
  s.per_connection = static_cast<int>(o.integer("matches-per-connection", 64, 1, 128));
  s.seconds = o.real("seconds", 10.0, 0.1, 86400.0);
  s.decision_hz = static_cast<int>(o.integer("decision-hz", 15, 1, 60));
  if (60 % s.decision_hz != 0) throw UsageError("--decision-hz must divide 60 (1, 2, 3, 4, 5, 6, 10, 12, 15, 20, 30, 60)");
  if (!parse_role(o.str("me", "HX"), &s.match.me)) throw UsageError("--me must be HX, TY or SM");
  if (!parse_role(o.str("opponent", "HX"), &s.match.opponent)) throw UsageError("--opponent must be HX, TY or SM");
  s.seed = static_cast<uint64_t>(o.integer("seed", 0, 0, 1LL << 40));
  s.match.opponent_difficulty = static_cast<float>(o.real("difficulty", 0.6, 0.0, 1.0));
  s.match.time_limit_seconds = static_cast<float>(o.real("episode-seconds", 20.0, 0.1, 3600.0));
  return s;
}

}  // namespace

int run_play(int argc, char** argv) {
  const PlaySettings s = settings_of(argc, argv);
  // prrd caps StreamActions streams per connection (--max-action-streams-per-connection, 128):
  // every `per_connection` matches get a connection of their own (a local subchannel pool keeps
  // gRPC from sharing one).
  std::vector<std::unique_ptr<prr::Policy>> connections;
  for (int i = 0; i < s.matches; i += s.per_connection) {
    auto channel = prr::make_channel(s.channel, true);
    if (!channel->WaitForConnected(std::chrono::system_clock::now() + std::chrono::seconds(10))) {
      throw std::runtime_error("cannot connect to " + s.channel.address + " within 10 s");
    }
    connections.push_back(std::make_unique<prr::Policy>(s.channel, channel));
  }
  std::vector<MatchSlot> slots(static_cast<size_t>(s.matches));
  for (int i = 0; i < s.matches; ++i) {
    MatchSlot& slot = slots[static_cast<size_t>(i)];
    slot.match = std::make_unique<Match>(s.match, s.seed * 1000003ULL + static_cast<uint64_t>(i) * 7919ULL);
    slot.stream = connections[static_cast<size_t>(i / s.per_connection)]->stream_actions();
  }
  GetActionRequest request;
  request.set_model(s.model);
  request.set_version(s.version);
  request.set_task(s.task);
  request.set_greedy(s.greedy);
  Totals t;
  const int interval = 60 / s.decision_hz;
  const auto period = std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(1.0 / kFramesPerSecond));
  const long long frames = static_cast<long long>(s.seconds * kFramesPerSecond);
  const auto start = Clock::now();
  auto next = start;
  for (long long f = 0; f < frames; ++f) {
    for (int i = 0; i < s.matches; ++i) frame_of(slots[static_cast<size_t>(i)], s, i, f, interval, &t, &request);
    ++t.frames;
    next += period;
    if (Clock::now() > next) ++t.overruns;
    std::this_thread::sleep_until(next);
  }
  const double wall = std::chrono::duration<double>(Clock::now() - start).count();
  for (MatchSlot& m : slots) {
    const grpc::Status status = m.stream->finish(std::chrono::seconds(10));
    if (!status.ok()) {
      if (t.stream_errors++ == 0) {
        std::fprintf(stderr, "duel-game play: a stream ended with %s: %s\n", prr::status_name(status.error_code()),
                     status.error_message().c_str());
      }
    }
  }
  report(s, t, wall);
  return t.stream_errors == 0 ? 0 : 1;
}

}  // namespace duel
