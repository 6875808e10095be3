// The 101 observation numbers (layout in observation.h).
#include "duel/observation.h"

#include <algorithm>
#include <cmath>

namespace duel {
namespace {

float clamp1(float v) { return std::clamp(v, -1.0f, 1.0f); }

// Index of a move in the one-hot block, or -1.
int move_slot(int move) {
  if (move == kDashForward) return 0;
  if (move == kDashBack) return 1;
  if (move == kDodge) return 2;
  if (move >= kLight && move < kActions) return 3 + (move - kLight);
  return -1;
}

void fighter_block(const Fighter& f, float* o) {
  const RoleSpec& spec = role_spec(f.role);
  o[0] = f.x / kArenaWidth;
  o[1] = std::min(f.y / kMaxHeight, 1.0f);
  o[2] = clamp1(f.vx / kMaxSpeed);
  o[3] = clamp1(f.vy / kMaxVerticalSpeed);
  o[4] = static_cast<float>(f.facing);
  o[5] = std::max(f.health, 0.0f) / spec.max_health;
  o[6] = f.energy / kMaxEnergy;
  o[7] = std::min(static_cast<float>(f.stun) / kMaxStunFrames, 1.0f);
  o[8] = f.blocking ? 1.0f : 0.0f;
  o[9] = f.airborne() ? 1.0f : 0.0f;
  o[10] = f.invulnerable > 0 ? 1.0f : 0.0f;
  std::fill(o + 11, o + 29, 0.0f);
  if (f.move != kNoMove) {
    o[11] = static_cast<float>(f.move_frame) / static_cast<float>(move_length(f.role, f.move));
    const MoveSpec* m = move_of(f.role, f.move);
    const int startup = m ? m->startup : 0, active = m ? m->active : move_length(f.role, f.move);
    const int phase = f.move_frame < startup ? 12 : (f.move_frame < startup + active ? 13 : 14);
    o[phase] = 1.0f;
    o[15 + move_slot(f.move)] = 1.0f;
  }
  for (int k = 0; k < kSkills; ++k) {
    const int cd = spec.skills[k].cooldown;
    o[29 + k] = cd > 0 ? static_cast<float>(f.cooldown[3 + k]) / static_cast<float>(cd) : 0.0f;
  }
  for (int r = 0; r < kRoles; ++r) o[37 + r] = static_cast<int>(f.role) == r ? 1.0f : 0.0f;
}

// Whether `b` is within `reach` of `a`'s front edge (and in front of it).
bool within(const Fighter& a, const Fighter& b, float reach) {
  const float gap = std::fabs(b.x - a.x) - role_spec(a.role).width - role_spec(b.role).width;
  const bool in_front = (b.x - a.x) * static_cast<float>(a.facing) >= 0;
  return in_front && gap <= reach;
}

void relative_block(const Fighter& me, const Fighter& opp, float* o) {
  const float dx = opp.x - me.x;
  o[0] = clamp1(dx / kArenaWidth);
  o[1] = clamp1((opp.y - me.y) / kMaxHeight);
  o[2] = std::fabs(dx) / kArenaWidth;
  o[3] = dx * static_cast<float>(me.facing) >= 0 ? 1.0f : 0.0f;
  o[4] = -dx * static_cast<float>(opp.facing) >= 0 ? 1.0f : 0.0f;
  const RoleSpec& mine = role_spec(me.role);
  const RoleSpec& theirs = role_spec(opp.role);
  o[5] = within(me, opp, mine.light.reach) ? 1.0f : 0.0f;
  o[6] = within(me, opp, mine.heavy.reach) ? 1.0f : 0.0f;
  o[7] = within(me, opp, mine.grab.reach) ? 1.0f : 0.0f;
  o[8] = within(opp, me, theirs.light.reach) ? 1.0f : 0.0f;
  o[9] = within(opp, me, theirs.heavy.reach) ? 1.0f : 0.0f;
}

void projectile_block(const State& s, int me, float* o) {
  const Fighter& f = s.fighters[me];
  const Fighter& opp = s.fighters[1 - me];
  const Projectile* incoming = nullptr;
  const Projectile* mine = nullptr;
  for (const Projectile& p : s.projectiles) {
    if (!p.alive) continue;
    if (p.owner == me) {
      if (!mine || std::fabs(p.x - opp.x) < std::fabs(mine->x - opp.x)) mine = &p;
    } else if (!incoming || std::fabs(p.x - f.x) < std::fabs(incoming->x - f.x)) {
      incoming = &p;
    }
  }
  std::fill(o, o + 8, 0.0f);
  o[4] = 1.0f;
  if (incoming) {
    const float dx = incoming->x - f.x;
    o[0] = 1.0f;
    o[1] = clamp1(dx / kArenaWidth);
    o[2] = clamp1((incoming->y - f.y) / kMaxHeight);
    o[3] = clamp1(incoming->vx / kMaxSpeed);
    if (incoming->vx != 0 && dx * incoming->vx < 0) {
      const float frames = std::fabs(dx / incoming->vx) * kFramesPerSecond;
      o[4] = std::min(frames / 60.0f, 1.0f);
    } else if (incoming->vx == 0 && std::fabs(dx) < 1.0f) {
      o[4] = 0.0f;  // standing on a mine
    }
    o[5] = std::min(incoming->damage / 30.0f, 1.0f);
  }
  if (mine) {
    o[6] = 1.0f;
    o[7] = clamp1((mine->x - f.x) / kArenaWidth);
  }
}

}  // namespace

void observe(const State& s, int me, float* out) {
  const Fighter& f = s.fighters[me];
  const Fighter& opp = s.fighters[1 - me];
  fighter_block(f, out + kOwnOffset);
  fighter_block(opp, out + kOppOffset);
  relative_block(f, opp, out + kRelativeOffset);
  projectile_block(s, me, out + kProjectileOffset);
  float* m = out + kMatchOffset;
  const float left = static_cast<float>(s.time_limit_frames - s.frame);
  m[0] = std::clamp(left / static_cast<float>(std::max(s.time_limit_frames, 1)), 0.0f, 1.0f);
  m[1] = clamp1(out[kOwnOffset + 5] - out[kOppOffset + 5]);
  m[2] = clamp1((f.energy - opp.energy) / kMaxEnergy);
}

}  // namespace duel
