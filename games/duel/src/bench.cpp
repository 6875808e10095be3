// `render` and `bench`: the modes that need no daemon.
#include <chrono>
#include <cstdio>
#include <vector>

#include "duel/observation.h"
#include "duel/render.h"
#include "duel/scripted.h"
#include "modes.h"

namespace duel {

int run_render(int argc, char** argv) {
  const Options o(argc, argv, 2, {"seed", "frames", "me", "opponent"}, {});
  Role me = Role::HX, opp = Role::TY;
  if (!parse_role(o.str("me", "HX"), &me)) throw UsageError("--me must be HX, TY or SM");
  if (!parse_role(o.str("opponent", "TY"), &opp)) throw UsageError("--opponent must be HX, TY or SM");
  const auto seed = static_cast<uint64_t>(o.integer("seed", 1, 0, 1LL << 62));
  const int frames = static_cast<int>(o.integer("frames", 240, 0, 100000));
  Rng rng(seed);
  State s = initial_state(me, opp, 20.0f, rng);
  // Both fighters played by the scripted AI at the hard level.
  std::array<int, 2> actions{kIdle, kIdle};
  for (int f = 0; f < frames && !s.over(); ++f) {
    if (s.frame % 4 == 0) actions = {scripted_action(s, 0, 0.9f, rng), scripted_action(s, 1, 0.9f, rng)};
    advance_frame(s, actions);
  }
  std::fputs(render(s).c_str(), stdout);
  return 0;
}

// Environment steps (4 frames, the scripted opponent and the 101-number observation each) per
// second on one thread; the agent's actions are uniformly random (`--agent random`), idle, the
// scripted AI of its role at difficulty 0.9 (`--agent scripted`) or the two-rule walk-in fighter
// (`--agent walk-in`), with the episodes' mean return.
int run_bench(int argc, char** argv) {
  const Options o(argc, argv, 2, {"seconds", "instances", "me", "opponent", "agent", "difficulty"}, {});
  Role me = Role::HX, opp = Role::TY;
  if (!parse_role(o.str("me", "HX"), &me)) throw UsageError("--me must be HX, TY or SM");
  if (!parse_role(o.str("opponent", "TY"), &opp)) throw UsageError("--opponent must be HX, TY or SM");
  const double seconds = o.real("seconds", 3.0, 0.1, 3600.0);
  const int n = static_cast<int>(o.integer("instances", 64, 1, 4096));
  const std::string agent = o.str("agent", "random");
  if (agent != "random" && agent != "scripted" && agent != "idle" && agent != "walk-in") {
    throw UsageError("--agent must be random, idle, scripted or walk-in, got `" + agent + "`");
  }
  MatchConfig config;
  config.me = me;
  config.opponent = opp;
  config.opponent_difficulty = static_cast<float>(o.real("difficulty", 0.6, 0.0, 1.0));
  const float agent_difficulty = 0.9f;
  std::vector<Match> matches;
  for (int i = 0; i < n; ++i) matches.emplace_back(config, static_cast<uint64_t>(i));
  std::vector<float> obs(static_cast<size_t>(n) * kObservationSize);
  Rng rng(12345);
  long long steps = 0, episodes = 0, frames = 0, wins = 0;
  double returns = 0;
  const auto start = std::chrono::steady_clock::now();
  double elapsed = 0;
  while (elapsed < seconds) {
    for (int i = 0; i < n; ++i) {
      Match& m = matches[static_cast<size_t>(i)];
      const int before = m.state().frame;
      const int action = agent == "random" ? rng.below(kActions)
                         : agent == "idle"   ? kIdle
                         : agent == "walk-in" ? walk_in_action(m.state(), 0)
                                             : scripted_action(m.state(), 0, agent_difficulty, rng);
      const StepResult r = m.step(action);
      frames += m.state().frame - before;
      if (r.terminated || r.truncated) {
        returns += m.episode_return();
        wins += m.state().winner() == 0 ? 1 : 0;
        m.reset(static_cast<uint64_t>(n + episodes++));
      }
      m.observe(&obs[static_cast<size_t>(i) * kObservationSize]);
    }
    steps += n;
    elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  }
  std::printf("duel bench: %s (%s agent) vs scripted %s (difficulty %.2f), %d instances, one thread, %.1f s\n",
              role_name(me), agent.c_str(), role_name(opp), config.opponent_difficulty, n, elapsed);
  std::printf("%.0f env steps/s (%d frames each), %.0f frames/s, %lld episodes\n",
              static_cast<double>(steps) / elapsed, config.frames_per_step,
              static_cast<double>(frames) / elapsed, episodes);
  if (episodes > 0) {
    std::printf("mean return %.3f, win rate %.3f over the %lld episodes\n",
                returns / static_cast<double>(episodes),
                static_cast<double>(wins) / static_cast<double>(episodes), episodes);
  }
  return 0;
}

}  // namespace duel
