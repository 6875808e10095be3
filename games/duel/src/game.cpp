// The duel's rules: one frame at a time, both fighters' actions applied from the same state, hits
// collected and then applied so that neither fighter moves first.
#include <algorithm>
#include <cmath>

#include "duel/game.h"

namespace duel {
namespace {

constexpr float kDt = 1.0f / kFramesPerSecond;
constexpr float kGravity = 30.0f;
constexpr int kDashFrames = 12;
constexpr float kDashEnergy = 5.0f;
constexpr int kDodgeFrames = 18;
constexpr int kDodgeInvulnerable = 12;
constexpr float kDodgeEnergy = 15.0f;
constexpr float kBlockChip = 0.2f;  // a blocked hit deals this fraction of its damage
constexpr int kBlockStun = 8;
constexpr float kBlockEnergy = 5.0f;
constexpr float kMeleeHeight = 1.0f;    // a ground move misses a fighter higher above it
constexpr float kAntiAirHeight = 2.5f;
constexpr float kProjectileHeight = 0.7f;
constexpr float kGrabHeight = 0.1f;
constexpr float kProjectileRadius = 0.3f;

// Cooldown slot of an attack action: light 0, heavy 1, grab 2, skill i 3 + i.
int cooldown_slot(int action) { return action - kLight; }

bool is_attack(int action) { return action >= kLight && action < kActions; }

struct Hit {
  int attacker;
  float damage;
  int hit_stun;
  float knockback;
  bool unblockable;
  int from_direction;  // +1: the hit comes from the defender's right
};

void face_opponent(Fighter& f, const Fighter& other) {
  if (f.move == kNoMove && f.stun == 0) f.facing = other.x >= f.x ? 1 : -1;
}

void start_move(Fighter& f, int action) {
  f.move = action;
  f.move_frame = 0;
  f.move_hit = false;
  f.blocking = false;
}

// Applies a fighter's action for this frame (movement, block, or the start of a move).
void apply_action(Fighter& f, int action) {
  const RoleSpec& spec = role_spec(f.role);
  if (f.stun > 0 || f.move != kNoMove) {
    f.blocking = false;
    return;
  }
  f.blocking = action == kBlock && !f.airborne();
  if (!can_start(f, action)) action = kIdle;
  const float air = f.airborne() ? 0.6f : 1.0f;
  switch (action) {
    case kLeft:
      f.vx = -spec.walk_speed * air;
      break;
    case kRight:
      f.vx = spec.walk_speed * air;
      break;
    case kJump:
      f.vy = spec.jump_speed;
      break;
    case kDashForward:
    case kDashBack:
      start_move(f, action);
      f.energy -= kDashEnergy;
      break;
    case kDodge:
      start_move(f, action);
      f.energy -= kDodgeEnergy;
      f.invulnerable = kDodgeInvulnerable;
      break;
    default:
      if (is_attack(action)) {
        const MoveSpec& m = *move_of(f.role, action);
        start_move(f, action);
        f.energy -= m.energy_cost;
        f.cooldown[cooldown_slot(action)] = m.cooldown;
      } else if (!f.airborne()) {
        f.vx = 0;  // idle or block: stand
      }
  }
}

// The horizontal speed a running move gives its fighter.
void move_velocity(Fighter& f) {
  const RoleSpec& spec = role_spec(f.role);
  if (f.move == kDashForward || f.move == kDashBack) {
    f.vx = (f.move == kDashForward ? 1.0f : -1.0f) * f.facing * spec.dash_speed;
    if (f.move_frame >= kDashFrames - 2) f.vx *= 0.3f;
    return;
  }
  if (f.move == kDodge) {
    f.vx = -3.0f * f.facing;
    return;
  }
  const MoveSpec& m = *move_of(f.role, f.move);
  if (m.kind == MoveKind::kMelee && f.move_frame < m.startup + m.active && m.lunge != 0) {
    f.vx = m.lunge * f.facing;
  } else if (!f.airborne()) {
    f.vx = 0;
  }
}

void physics(Fighter& f) {
  const RoleSpec& spec = role_spec(f.role);
  if (f.stun > 0 && !f.airborne()) f.vx *= 0.88f;
  f.vx = std::clamp(f.vx, -kMaxSpeed, kMaxSpeed);
  f.x += f.vx * kDt;
  if (f.airborne() || f.vy > 0) {
    f.vy = std::max(f.vy - kGravity * kDt, -kMaxVerticalSpeed);
    f.y += f.vy * kDt;
    if (f.y <= 0) {
      f.y = 0;
      f.vy = 0;
    }
  }
  f.x = std::clamp(f.x, spec.width, kArenaWidth - spec.width);
}

// Keeps two grounded bodies from overlapping.
void separate(Fighter& a, Fighter& b) {
  const float wa = role_spec(a.role).width, wb = role_spec(b.role).width;
  const float dx = b.x - a.x;
  if (std::fabs(dx) >= wa + wb || std::fabs(a.y - b.y) > 1.0f) return;
  const float push = 0.5f * (wa + wb - std::fabs(dx));
  const float dir = dx >= 0 ? 1.0f : -1.0f;
  a.x = std::clamp(a.x - dir * push, wa, kArenaWidth - wa);
  b.x = std::clamp(b.x + dir * push, wb, kArenaWidth - wb);
}

bool melee_reaches(const Fighter& a, const Fighter& d, const MoveSpec& m, int action) {
  const float front = a.x + a.facing * role_spec(a.role).width;
  const float far = front + a.facing * m.reach;
  const float lo = std::min(front, far), hi = std::max(front, far);
  const float w = role_spec(d.role).width;
  if (d.x + w < lo || d.x - w > hi) return false;
  const float dy = std::fabs(d.y - a.y);
  if (action == kGrab) return d.y <= kGrabHeight && a.y <= kGrabHeight;
  return dy <= (m.anti_air ? kAntiAirHeight : kMeleeHeight);
}

void spawn_projectile(State& s, int owner, const MoveSpec& m) {
  const Fighter& f = s.fighters[owner];
  for (Projectile& p : s.projectiles) {
    if (p.alive) continue;
    p.alive = true;
    p.owner = owner;
    p.x = f.x + f.facing * (role_spec(f.role).width + m.reach + kProjectileRadius);
    p.x = std::clamp(p.x, 0.0f, kArenaWidth);
    p.y = f.y + 0.5f;
    p.vx = f.facing * m.projectile_speed;
    p.damage = m.damage;
    p.hit_stun = m.hit_stun;
    p.life = m.projectile_life;
    p.unblockable = m.unblockable;
    return;
  }
}

void teleport(Fighter& f, const Fighter& other, const MoveSpec& m) {
  const float w = role_spec(f.role).width;
  if (m.reach > 0) {  // behind the opponent
    const float side = other.x >= f.x ? 1.0f : -1.0f;
    float x = other.x + side * (m.reach + w);
    if (x < w || x > kArenaWidth - w) x = other.x - side * (m.reach + w);
    f.x = std::clamp(x, w, kArenaWidth - w);
  } else {  // away from it
    const float side = other.x >= f.x ? -1.0f : 1.0f;
    f.x = std::clamp(f.x + side * -m.reach, w, kArenaWidth - w);
  }
  f.facing = other.x >= f.x ? 1 : -1;
}

// What fighter `i`'s running move does this frame: a hit into `hits`, a projectile, a teleport.
void run_move(State& s, int i, Hit* hit, bool* has_hit) {
  Fighter& f = s.fighters[i];
  const Fighter& other = s.fighters[1 - i];
  if (!is_attack(f.move)) return;
  const MoveSpec& m = *move_of(f.role, f.move);
  if (f.move_frame == m.startup) {
    if (m.kind == MoveKind::kProjectile) spawn_projectile(s, i, m);
    if (m.kind == MoveKind::kTeleport) teleport(f, other, m);
    if (m.kind == MoveKind::kBuff) {
      f.health = std::min(role_spec(f.role).max_health, f.health + m.projectile_speed);
      f.energy = std::min(kMaxEnergy, f.energy + m.energy_gain);
      f.invulnerable = std::max(f.invulnerable, m.projectile_life);
    }
  }
  const bool active = f.move_frame >= m.startup && f.move_frame < m.startup + m.active;
  if (m.kind != MoveKind::kMelee || !active || f.move_hit) return;
  if (!melee_reaches(f, other, m, f.move) || other.invulnerable > 0) return;
  f.move_hit = true;
  *hit = {i, m.damage, m.hit_stun, m.knockback, m.unblockable, other.x >= f.x ? -1 : 1};
  *has_hit = true;
}

void apply_hit(State& s, const Hit& h) {
  Fighter& d = s.fighters[1 - h.attacker];
  const bool blocked = d.blocking && !h.unblockable && d.facing == h.from_direction;
  float damage = h.damage;
  const float away = -static_cast<float>(h.from_direction);
  if (blocked) {
    damage *= kBlockChip;
    d.stun = std::max(d.stun, kBlockStun);
    d.vx = away * h.knockback * 0.3f;
    d.energy = std::max(0.0f, d.energy - kBlockEnergy);
  } else {
    d.stun = std::min(kMaxStunFrames, std::max(d.stun, h.hit_stun));
    d.move = kNoMove;
    d.blocking = false;
    d.vx = away * h.knockback;
  }
  damage = std::min(damage, d.health);
  d.health -= damage;
  s.damage_dealt[h.attacker] += damage;
}

void move_projectiles(State& s, Hit* hits, int* n) {
  for (Projectile& p : s.projectiles) {
    if (!p.alive) continue;
    p.x += p.vx * kDt;
    if (--p.life <= 0 || p.x < 0 || p.x > kArenaWidth) {
      p.alive = false;
      continue;
    }
    const Fighter& d = s.fighters[1 - p.owner];
    const float w = role_spec(d.role).width;
    if (std::fabs(p.x - d.x) > w + kProjectileRadius) continue;
    if (std::fabs(p.y - (d.y + 0.5f)) > kProjectileHeight || d.invulnerable > 0) continue;
    p.alive = false;
    const int from = p.vx > 0 ? -1 : (p.vx < 0 ? 1 : (p.x >= d.x ? 1 : -1));
    hits[(*n)++] = {p.owner, p.damage, p.hit_stun, 4.0f, p.unblockable, from};
  }
}

void tick_timers(Fighter& f) {
  const RoleSpec& spec = role_spec(f.role);
  if (f.stun > 0) --f.stun;
  if (f.invulnerable > 0) --f.invulnerable;
  for (int& c : f.cooldown) c = c > 0 ? c - 1 : 0;
  const float regen = spec.energy_regen * kDt * (f.blocking ? 0.5f : 1.0f);
  f.energy = std::clamp(f.energy + regen, 0.0f, kMaxEnergy);
  if (f.move == kNoMove) return;
  if (++f.move_frame >= move_length(f.role, f.move)) f.move = kNoMove;
}

}  // namespace

int move_length(Role role, int action) {
  if (action == kDashForward || action == kDashBack) return kDashFrames;
  if (action == kDodge) return kDodgeFrames;
  const MoveSpec* m = move_of(role, action);
  return m == nullptr ? 0 : m->startup + m->active + m->recovery;
}

bool can_start(const Fighter& f, int action) {
  if (f.stun > 0 || f.move != kNoMove) return false;
  if (action == kDashForward || action == kDashBack) return f.energy >= kDashEnergy && !f.airborne();
  if (action == kDodge) return f.energy >= kDodgeEnergy && !f.airborne();
  if (action == kJump) return !f.airborne();
  if (!is_attack(action)) return action >= 0 && action < kActions;
  const MoveSpec& m = *move_of(f.role, action);
  return f.cooldown[cooldown_slot(action)] == 0 && f.energy >= m.energy_cost;
}

bool State::over() const { return knockout() || frame >= time_limit_frames; }

int State::winner() const {
  const float a = fighters[0].health / role_spec(fighters[0].role).max_health;
  const float b = fighters[1].health / role_spec(fighters[1].role).max_health;
  if (!over()) return -1;
  if (knockout()) {
    if (fighters[0].health <= 0 && fighters[1].health <= 0) return -1;
    return fighters[0].health <= 0 ? 1 : 0;
  }
  return a > b ? 0 : (b > a ? 1 : -1);
}

State initial_state(Role a, Role b, float time_limit_seconds, Rng& rng) {
  State s;
  const float gap = 6.0f + 4.0f * rng.uniform();
  const float centre = kArenaWidth / 2 + (rng.uniform() - 0.5f) * 4.0f;
  const bool swap = rng.below(2) == 1;
  s.fighters[0].role = a;
  s.fighters[1].role = b;
  s.fighters[0].x = centre + (swap ? gap : -gap) / 2;
  s.fighters[1].x = centre + (swap ? -gap : gap) / 2;
  for (int i = 0; i < 2; ++i) {
    Fighter& f = s.fighters[i];
    f.health = role_spec(f.role).max_health;
    f.energy = 50.0f;
    f.facing = s.fighters[1 - i].x >= f.x ? 1 : -1;
  }
  s.time_limit_frames = static_cast<int>(std::lround(time_limit_seconds * kFramesPerSecond));
  return s;
}

void advance_frame(State& s, const std::array<int, 2>& actions) {
  if (s.over()) return;
  for (int i = 0; i < 2; ++i) face_opponent(s.fighters[i], s.fighters[1 - i]);
  for (int i = 0; i < 2; ++i) {
    const int a = actions[i] >= 0 && actions[i] < kActions ? actions[i] : kIdle;
    apply_action(s.fighters[i], a);
  }
  for (Fighter& f : s.fighters) {
    if (f.move != kNoMove) move_velocity(f);
    physics(f);
  }
  separate(s.fighters[0], s.fighters[1]);
  Hit hits[2 + kMaxProjectiles];
  int n = 0;
  for (int i = 0; i < 2; ++i) {
    bool has = false;
    run_move(s, i, &hits[n], &has);
    n += has ? 1 : 0;
  }
  move_projectiles(s, hits, &n);
  for (int k = 0; k < n; ++k) apply_hit(s, hits[k]);
  for (Fighter& f : s.fighters) tick_timers(f);
  ++s.frame;
}

}  // namespace duel
