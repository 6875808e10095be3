// The environment: the agent's fighter against the scripted AI, with the reward of game.h.
#include "duel/observation.h"
#include "duel/scripted.h"

namespace duel {

Match::Match(const MatchConfig& config, uint64_t seed) : config_(config) { reset(seed); }

void Match::reset(uint64_t seed) {
  rng_ = Rng(seed);
  state_ = initial_state(config_.me, config_.opponent, config_.time_limit_seconds, rng_);
  opponent_action_ = kIdle;
  return_ = 0;
}

StepResult Match::frame(int action) {
  StepResult r;
  if (state_.over()) return r;
  if (state_.frame % 4 == 0) {
    opponent_action_ = scripted_action(state_, 1, config_.opponent_difficulty, rng_);
  }
  const std::array<float, 2> before = state_.damage_dealt;
  advance_frame(state_, {action, opponent_action_});
  const float dealt = state_.damage_dealt[0] - before[0];
  const float taken = state_.damage_dealt[1] - before[1];
  r.reward = kDamageRewardScale * (dealt / role_spec(config_.opponent).max_health -
                                   taken / role_spec(config_.me).max_health);
  if (state_.over()) {
    if (state_.winner() == 0) r.reward += kWinBonus;
    r.terminated = state_.knockout();
    r.truncated = !r.terminated;
  }
  return_ += r.reward;
  return r;
}

StepResult Match::step(int action) {
  StepResult total;
  for (int k = 0; k < config_.frames_per_step && !state_.over(); ++k) {
    const StepResult r = frame(action);
    total.reward += r.reward;
    total.terminated = r.terminated;
    total.truncated = r.truncated;
  }
  return total;
}

void Match::observe(float* out) const { duel::observe(state_, 0, out); }

}  // namespace duel
