// The game's built-in AI: a few rules per role, as a game's scripted opponent would have.
//
// Difficulty d in [0, 1]: at each decision the AI follows its rules with probability d; otherwise
// it hesitates (idles with probability 0.6, else a uniformly random action). It also notices an
// incoming projectile (and jumps or blocks) only with probability d. Levels used in this repo:
// 0.3 easy, 0.6 normal (the default of MatchConfig), 0.9 hard.
//
// The rules, by role (distance = |dx| between the fighters):
//   HX  projectile coming within 20 frames: jump (or block when out of energy to dodge);
//       opponent in its active frames within reach: block; distance < light reach: light, or
//       throw when the opponent blocks, heavy when it recovers; distance < 3: thrust when ready;
//       opponent in the air and close: rising slash; distance > 6: sword wave when ready, else
//       walk in.
//   TY  keeps its distance (4 to 12): closer than 2.5: repel, else blink away when ready, else dash
//       back; within 12: fire bolt, heavy orb, ice spike, mine, meteor when ready and energy
//       allows; out of energy: meditate when ready; farther than 12: walk in.
//   SM  farther than 5: shadow step when ready, else dash in; close: opponent attacking: dodge
//       (or vanish); opponent blocking: choke or sweep; else triple stab, lunge, execute when the
//       opponent is below 30% health, light.
#pragma once

#include "duel/game.h"

namespace duel {

// The scripted AI's action for fighter `me` in `state`.
int scripted_action(const State& state, int me, float difficulty, Rng& rng);

// A two-rule fighter, the game's measure of a matchup's balance: walk toward the opponent, light
// attack when it is within reach (idle while the attack cools down).
int walk_in_action(const State& state, int me);

}  // namespace duel
