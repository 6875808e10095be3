// The duel's rules: damage, blocks, cooldowns, knockouts, the reward's scale, determinism for a
// seed and the 101 observation numbers. A tiny harness: CHECK counts failures, main returns 1.
#include <cmath>
#include <cstdio>
#include <cstring>
#include <vector>

#include "duel/game.h"
#include "duel/observation.h"
#include "duel/scripted.h"

using namespace duel;

static int failures = 0;
#define CHECK(cond)                                                    \
  do {                                                                 \
    if (!(cond)) {                                                     \
      std::printf("%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond); \
      ++failures;                                                      \
    }                                                                  \
  } while (0)

// Two fighters on the ground, `gap` apart between their bodies, facing each other.
static State facing(Role a, Role b, float gap) {
  Rng rng(1);
  State s = initial_state(a, b, 20.0f, rng);
  const float wa = role_spec(a).width, wb = role_spec(b).width;
  s.fighters[0].x = 8.0f;
  s.fighters[1].x = 8.0f + wa + wb + gap;
  s.fighters[0].facing = 1;
  s.fighters[1].facing = -1;
  s.fighters[0].energy = s.fighters[1].energy = 100.0f;
  return s;
}

// Runs `frames` frames of fighter 0 doing `first` once then idling, fighter 1 doing `other`.
static void run(State& s, int first, int other, int frames) {
  for (int k = 0; k < frames; ++k) advance_frame(s, {k == 0 ? first : kIdle, other});
}

static void test_damage_and_block() {
  State s = facing(Role::HX, Role::TY, 1.0f);
  run(s, kLight, kIdle, 20);
  CHECK(std::fabs(s.fighters[1].health - (90.0f - 5.0f)) < 1e-4f);
  CHECK(std::fabs(s.damage_dealt[0] - 5.0f) < 1e-4f);
  CHECK(s.damage_dealt[1] == 0.0f);
  State b = facing(Role::HX, Role::TY, 1.0f);
  run(b, kLight, kBlock, 20);  // a blocked slash deals 20%
  CHECK(std::fabs(b.fighters[1].health - (90.0f - 1.0f)) < 1e-4f);
  State g = facing(Role::HX, Role::TY, 0.5f);
  run(g, kGrab, kBlock, 30);  // a throw goes through the block
  CHECK(std::fabs(g.fighters[1].health - 80.0f) < 1e-4f);
  State far = facing(Role::HX, Role::TY, 3.0f);
  run(far, kLight, kIdle, 20);  // out of reach: no damage
  CHECK(far.fighters[1].health == 90.0f);
  State air = facing(Role::HX, Role::SM, 1.0f);
  for (int k = 0; k < 20; ++k) advance_frame(air, {k == 3 ? kLight : kIdle, k == 0 ? kJump : kIdle});
  CHECK(air.fighters[1].health == 70.0f);  // a ground slash passes under a jump
}

static void test_projectile() {
  State s = facing(Role::TY, Role::HX, 6.0f);
  run(s, kSkill0, kIdle, 80);  // fire bolt flies 6 units and hits for 7
  CHECK(std::fabs(s.fighters[1].health - 93.0f) < 1e-4f);
  State j = facing(Role::TY, Role::HX, 6.0f);
  for (int k = 0; k < 80; ++k) advance_frame(j, {k == 0 ? kSkill0 : kIdle, k == 14 ? kJump : kIdle});
  CHECK(j.fighters[1].health == 100.0f);  // jumped over it
}

static void test_cooldowns_and_energy() {
  State s = facing(Role::HX, Role::TY, 8.0f);
  const int wave = kSkill0 + 2;
  CHECK(can_start(s.fighters[0], wave));
  advance_frame(s, {wave, kIdle});
  CHECK(s.fighters[0].move == wave);
  CHECK(std::fabs(s.fighters[0].energy - (100.0f - 20.0f + 8.0f / 60.0f)) < 1e-3f);
  int frames = 1;
  while (s.fighters[0].move != kNoMove) {
    advance_frame(s, {kIdle, kIdle});
    ++frames;
  }
  advance_frame(s, {wave, kIdle});  // still cooling down: acts as idle
  ++frames;
  CHECK(s.fighters[0].move == kNoMove);
  CHECK(!can_start(s.fighters[0], wave));
  while (frames < 150) {
    advance_frame(s, {kIdle, kIdle});
    ++frames;
  }
  CHECK(can_start(s.fighters[0], wave));
  s.fighters[0].energy = 10.0f;  // 20 needed
  CHECK(!can_start(s.fighters[0], wave));
  s.fighters[0].stun = 5;
  CHECK(!can_start(s.fighters[0], kLight));
}

static void test_knockout_and_reward() {
  MatchConfig config;
  config.opponent_difficulty = 0.0f;
  float best = -100.0f;
  for (uint64_t seed = 0; seed < 40; ++seed) {
    Match m(config, seed);
    Rng rng(seed + 100);
    StepResult r;
    float sum = 0;
    while (!r.terminated && !r.truncated) {
      r = m.step(rng.below(kActions));
      sum += r.reward;
    }
    const State& s = m.state();
    const float dealt = s.damage_dealt[0] / role_spec(config.opponent).max_health;
    const float taken = s.damage_dealt[1] / role_spec(config.me).max_health;
    const float expected = 5.0f * (dealt - taken) + (s.winner() == 0 ? 5.0f : 0.0f);
    CHECK(std::fabs(sum - expected) < 1e-3f);
    CHECK(std::fabs(sum - m.episode_return()) < 1e-3f);
    CHECK(sum <= 10.0f + 1e-4f);
    CHECK(r.terminated == s.knockout());
    best = std::max(best, sum);
    const State before = s;
    const StepResult after = m.step(kLight);  // a finished match does not move
    CHECK(after.reward == 0.0f && m.state().frame == before.frame);
  }
  CHECK(best > 0.0f);
  // A knockout by hand: the defender at 4 health takes a slash of 5.
  State s = facing(Role::HX, Role::TY, 1.0f);
  s.fighters[1].health = 4.0f;
  run(s, kLight, kIdle, 10);
  CHECK(s.knockout() && s.over() && s.winner() == 0);
  CHECK(s.fighters[1].health == 0.0f && std::fabs(s.damage_dealt[0] - 4.0f) < 1e-4f);
}

static void test_determinism() {
  MatchConfig config;
  config.opponent = Role::SM;
  for (uint64_t seed : {1ULL, 2ULL, 77ULL}) {
    Match a(config, seed), b(config, seed), c(config, seed + 1);
    Rng ra(seed), rb(seed);
    float oa[kObservationSize], ob[kObservationSize], oc[kObservationSize];
    bool differs = false;
    for (int t = 0; t < 300; ++t) {
      const int act = ra.below(kActions);
      CHECK(act == rb.below(kActions));
      const StepResult x = a.step(act), y = b.step(act);
      c.step(act);
      a.observe(oa);
      b.observe(ob);
      c.observe(oc);
      CHECK(std::memcmp(oa, ob, sizeof oa) == 0);
      CHECK(x.reward == y.reward && x.terminated == y.terminated && x.truncated == y.truncated);
      differs = differs || std::memcmp(oa, oc, sizeof oa) != 0;
    }
    CHECK(differs);  // another seed, another match
    a.reset(seed);
    b.reset(seed);
    a.observe(oa);
    b.observe(ob);
    CHECK(std::memcmp(oa, ob, sizeof oa) == 0);
  }
}

static void test_observation_range() {
  static_assert(kObservationSize == 101, "101 numbers");
  std::vector<float> lo(kObservationSize, 1e9f), hi(kObservationSize, -1e9f);
  for (int me = 0; me < kRoles; ++me) {
    for (int opp = 0; opp < kRoles; ++opp) {
      MatchConfig config{static_cast<Role>(me), static_cast<Role>(opp), 10.0f, 4, 0.9f};
      for (uint64_t seed = 0; seed < 6; ++seed) {
        Match m(config, seed);
        Rng rng(seed * 31 + 7);
        float o[kObservationSize];
        for (bool done = false; !done;) {
          const StepResult r = m.step(seed % 2 == 0 ? rng.below(kActions)
                                                    : scripted_action(m.state(), 0, 0.9f, rng));
          done = r.terminated || r.truncated;
          m.observe(o);
          for (int i = 0; i < kObservationSize; ++i) {
            CHECK(std::isfinite(o[i]) && o[i] >= -1.0f && o[i] <= 1.0f);
            lo[i] = std::min(lo[i], o[i]);
            hi[i] = std::max(hi[i], o[i]);
          }
        }
      }
    }
  }
  // Each of the 101 numbers varies somewhere over these matches (none is dead).
  int constant = 0;
  for (int i = 0; i < kObservationSize; ++i) {
    if (lo[i] == hi[i]) {
      std::printf("observation[%d] never changed (%g)\n", i, lo[i]);
      ++constant;
    }
  }
  CHECK(constant == 0);
}

// The matchups are different tasks: the scripted TY keeps its distance, SM closes in.
static void test_matchups_differ() {
  float mean_gap[kRoles] = {};
  for (int opp = 0; opp < kRoles; ++opp) {
    MatchConfig config{Role::HX, static_cast<Role>(opp), 20.0f, 4, 0.9f};
    double sum = 0;
    int n = 0;
    for (uint64_t seed = 0; seed < 10; ++seed) {
      Match m(config, seed);
      Rng rng(seed);
      while (!m.state().over()) {
        m.step(kIdle);
        sum += std::fabs(m.state().fighters[0].x - m.state().fighters[1].x);
        ++n;
      }
    }
    mean_gap[opp] = static_cast<float>(sum / n);
  }
  std::printf("mean distance to a standing HX: HX %.2f TY %.2f SM %.2f\n", mean_gap[0], mean_gap[1],
              mean_gap[2]);
  CHECK(mean_gap[static_cast<int>(Role::TY)] > 2.0f * mean_gap[static_cast<int>(Role::SM)]);
}

// HX's mean damage dealt and win rate over `n` matches at difficulty 0.6, played by the walk-in
// fighter or (`random`) by uniformly random actions.
static void play_out(Role opp, bool random, int n, double* dealt, double* wins) {
  *dealt = *wins = 0;
  for (int ep = 0; ep < n; ++ep) {
    Match m(MatchConfig{Role::HX, opp, 20.0f, 4, 0.6f}, 100 + ep);
    Rng rng(ep);
    while (!m.state().over()) m.step(random ? rng.below(kActions) : walk_in_action(m.state(), 0));
    *dealt += m.state().damage_dealt[0] / n;
    *wins += (m.state().winner() == 0 ? 1.0 : 0.0) / n;
  }
}

// The balance at the default difficulty: TY and SM can be beaten (the two-rule walk-in HX beats
// them), and a random HX, as a policy starts, deals TY some damage, so that learning has a
// signal. With TY's former balance (keeping 8 to 12 away, 14 energy a second) the random HX
// dealt TY 2.3 of its 90 health here and no job learned to approach it.
static void test_balance() {
  for (Role opp : {Role::HX, Role::TY, Role::SM}) {
    double dealt, wins;
    play_out(opp, false, 50, &dealt, &wins);
    std::printf("walk-in HX vs %s: win rate %.2f, damage dealt %.1f\n", role_name(opp), wins, dealt);
    if (opp != Role::HX) CHECK(wins >= 0.9);
  }
  double dealt, wins;
  play_out(Role::TY, true, 100, &dealt, &wins);
  std::printf("random HX vs TY: damage dealt %.1f of 90\n", dealt);
  CHECK(dealt >= 8.0);
}

int main() {
  test_damage_and_block();
  test_projectile();
  test_cooldowns_and_energy();
  test_knockout_and_reward();
  test_determinism();
  test_observation_range();
  test_matchups_differ();
  test_balance();
  if (failures > 0) {
    std::printf("%d checks failed\n", failures);
    return 1;
  }
  std::printf("all duel rule checks passed\n");
  return 0;
}
