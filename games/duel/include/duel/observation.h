// The agent's observation: exactly 101 numbers, each in [-1, 1], seen from the agent (fighter
// 0, "own") against its opponent ("opp"). The README's table repeats this list.
//
// Fighter block (40 numbers), own at offset 0, opponent at offset 40:
//   +0  x / 20                         position in the arena, 0..1
//   +1  y / 4                          height above the ground, 0..1
//   +2  vx / 16                        horizontal speed, -1..1
//   +3  vy / 12                        vertical speed, -1..1
//   +4  facing                         -1 (left) or +1 (right)
//   +5  health / role's max health     0..1
//   +6  energy / 100                   0..1
//   +7  stun frames / 60               0..1 (1 = 60 or more frames)
//   +8  blocking                       0/1
//   +9  airborne                       0/1
//   +10 invulnerable                   0/1 (dodging, vanished)
//   +11 move progress                  frames into the move / the move's length, 0..1
//   +12 in startup                     0/1
//   +13 in active frames               0/1
//   +14 in recovery                    0/1
//   +15 .. +28 current move one-hot (14): dash forward, dash back, dodge, light, heavy, grab,
//                                      skills 0..7 (all 0 when no move runs)
//   +29 .. +36 skill cooldowns (8)     frames left / the skill's cooldown, 0..1
//   +37 .. +39 role one-hot (3)        HX, TY, SM
// Relative (offset 80, 10 numbers):
//   80 (opp.x - own.x) / 20            -1..1
//   81 (opp.y - own.y) / 4             -1..1
//   82 |opp.x - own.x| / 20            0..1
//   83 opponent in front of me         0/1
//   84 I am in front of the opponent   0/1
//   85 opponent within my light reach  0/1
//   86 opponent within my heavy reach  0/1
//   87 opponent within my grab reach   0/1
//   88 I am within the opponent's light reach  0/1
//   89 I am within the opponent's heavy reach  0/1
// Projectiles (offset 90, 8 numbers):
//   90 an opponent's projectile flies  0/1 (the nearest one, for 91..95)
//   91 its (x - own.x) / 20            -1..1 (0 when none)
//   92 its (y - own.y) / 4             -1..1
//   93 its vx / 16                     -1..1
//   94 frames until it reaches me / 60 0..1 (1 when none, moving away, or 60 or more)
//   95 its damage / 30                 0..1
//   96 one of my projectiles flies     0/1
//   97 its (x - own.x) / 20            -1..1 (the nearest one to the opponent; 0 when none)
// Match (offset 98, 3 numbers):
//   98  time left / time limit         0..1
//   99  own health fraction - opp's    -1..1
//   100 (own energy - opp's) / 100     -1..1
#pragma once

#include "duel/game.h"

namespace duel {

constexpr int kFighterBlock = 40;
constexpr int kOwnOffset = 0;
constexpr int kOppOffset = kFighterBlock;
constexpr int kRelativeOffset = 2 * kFighterBlock;  // 80
constexpr int kProjectileOffset = kRelativeOffset + 10;  // 90
constexpr int kMatchOffset = kProjectileOffset + 8;  // 98
constexpr int kObservationSize = kMatchOffset + 3;
static_assert(kObservationSize == 101, "the paper's duel observes 101 numbers");

// Writes fighter `me`'s view of `state` into out[0..101).
void observe(const State& state, int me, float* out);

}  // namespace duel
