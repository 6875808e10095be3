// The scripted AI of each role (rules documented in scripted.h).
#include "duel/scripted.h"

#include <cmath>

namespace duel {
namespace {

struct View {
  const Fighter& me;
  const Fighter& opp;
  float dist;           // gap between the bodies
  int toward;           // kLeft or kRight, toward the opponent
  int away;             // the other
  bool opp_attacking;   // the opponent's move is in its startup or active frames
  int projectile_eta;   // frames until an opponent's projectile reaches me, or 999
};

bool ready(const Fighter& f, int action) { return can_start(f, action); }

int eta_of_projectiles(const State& s, int me) {
  const Fighter& f = s.fighters[me];
  int best = 999;
  for (const Projectile& p : s.projectiles) {
    if (!p.alive || p.owner == me) continue;
    const float dx = f.x - p.x;
    if (p.vx == 0) {
      if (std::fabs(dx) < 1.0f) best = 0;
      continue;
    }
    if (dx * p.vx <= 0) continue;
    const int eta = static_cast<int>(std::fabs(dx / p.vx) * kFramesPerSecond);
    if (eta < best) best = eta;
  }
  return best;
}

View view_of(const State& s, int me) {
  const Fighter& f = s.fighters[me];
  const Fighter& o = s.fighters[1 - me];
  const float gap = std::fabs(o.x - f.x) - role_spec(f.role).width - role_spec(o.role).width;
  bool attacking = false;
  if (const MoveSpec* m = move_of(o.role, o.move)) {
    attacking = o.move_frame < m->startup + m->active && m->kind == MoveKind::kMelee;
  }
  return {f, o, gap, o.x >= f.x ? kRight : kLeft, o.x >= f.x ? kLeft : kRight, attacking,
          eta_of_projectiles(s, me)};
}

int first_ready(const Fighter& f, std::initializer_list<int> actions) {
  for (int a : actions) {
    if (ready(f, a)) return a;
  }
  return kIdle;
}

int hx_rules(const View& v) {
  const RoleSpec& r = role_spec(Role::HX);
  if (v.opp_attacking && v.dist < 2.0f) return kBlock;
  if (v.opp.airborne() && v.dist < 1.5f && ready(v.me, kSkill0 + 1)) return kSkill0 + 1;
  if (v.dist < r.light.reach) {
    if (v.opp.blocking && ready(v.me, kGrab)) return kGrab;
    const Fighter& o = v.opp;
    const bool recovering = o.move != kNoMove && !v.opp_attacking;
    if (recovering && ready(v.me, kHeavy)) return kHeavy;
    return ready(v.me, kLight) ? kLight : kBlock;
  }
  if (v.dist < 2.8f && ready(v.me, kSkill0)) return kSkill0;
  if (v.dist > 6.0f && ready(v.me, kSkill0 + 2)) return kSkill0 + 2;
  return v.toward;
}

int ty_rules(const View& v) {
  if (v.dist < 2.5f) {
    const int a = first_ready(v.me, {kSkill0 + 3, kSkill0 + 4, kDashBack});
    return a == kIdle ? (v.opp_attacking ? kBlock : kLight) : a;
  }
  if (v.me.energy < 20.0f && ready(v.me, kSkill0 + 6) && v.dist > 6.0f) return kSkill0 + 6;
  if (v.dist < 12.0f) {
    const int a = first_ready(v.me, {kSkill0 + 7, kSkill0 + 1, kSkill0 + 2, kSkill0 + 5, kSkill0});
    if (a != kIdle) return a;
    return v.dist < 4.0f ? v.away : kIdle;
  }
  return v.toward;
}

int sm_rules(const View& v) {
  if (v.dist > 5.0f) return first_ready(v.me, {kSkill0, kDashForward, v.toward});
  if (v.opp_attacking && v.dist < 2.0f) {
    const int a = first_ready(v.me, {kDodge, kSkill0 + 4});
    if (a != kIdle) return a;
  }
  if (v.dist < 1.6f && v.opp.blocking) {
    const int a = first_ready(v.me, {kGrab, kSkill0 + 6});
    if (a != kIdle) return a;
  }
  if (v.dist < 1.1f) {
    const float opp_health = v.opp.health / role_spec(v.opp.role).max_health;
    if (opp_health < 0.3f && ready(v.me, kSkill0 + 7)) return kSkill0 + 7;
    return first_ready(v.me, {kSkill0 + 1, kLight, kHeavy});
  }
  return first_ready(v.me, {kSkill0 + 5, kSkill0 + 2, v.toward});
}

}  // namespace

int walk_in_action(const State& state, int me) {
  const View v = view_of(state, me);
  if (v.dist < role_spec(v.me.role).light.reach) return ready(v.me, kLight) ? kLight : kIdle;
  return v.toward;
}

int scripted_action(const State& state, int me, float difficulty, Rng& rng) {
  if (rng.uniform() >= difficulty) return rng.uniform() < 0.6f ? kIdle : rng.below(kActions);
  const View v = view_of(state, me);
  if (v.projectile_eta < 20 && rng.uniform() < difficulty) {
    if (ready(v.me, kJump) && v.projectile_eta > 4) return kJump;
    return kBlock;
  }
  switch (v.me.role) {
    case Role::HX:
      return hx_rules(v);
    case Role::TY:
      return ty_rules(v);
    case Role::SM:
      return sm_rules(v);
  }
  return kIdle;
}

}  // namespace duel
