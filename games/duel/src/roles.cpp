// The three roles. HX: a balanced sword fighter at medium range. TY: a slow long-range caster
// (projectiles, a mine that zones, a blink away, a push). SM: a fast short-range assassin with low
// health (teleport behind, unblockable sweep, invulnerable vanish). All share the basics: walk,
// jump, dash, block, dodge, light, heavy, grab.
#include <cctype>

#include "duel/game.h"

namespace duel {
namespace {

constexpr MoveKind M = MoveKind::kMelee;
constexpr MoveKind P = MoveKind::kProjectile;
constexpr MoveKind T = MoveKind::kTeleport;
constexpr MoveKind B = MoveKind::kBuff;

// Columns: name, kind, startup, active, recovery, reach, damage, hit_stun, knockback, lunge,
// energy_cost, cooldown, unblockable, anti_air, projectile_speed (buff: health), projectile_life
// (buff: invulnerable frames), energy_gain.
const RoleSpec kHX = {
    "HX", 100.0f, 4.0f, 12.0f, 9.0f, 8.0f, 0.40f,
    {"slash", M, 4, 3, 8, 1.4f, 5, 12, 3, 0, 0, 8, false, false, 0, 0, 0},
    {"heavy slash", M, 10, 4, 16, 1.8f, 12, 24, 7, 2, 0, 30, false, false, 0, 0, 0},
    {"throw", M, 6, 2, 20, 0.8f, 10, 40, 5, 0, 0, 60, true, false, 0, 0, 0},
    {{
        {"thrust", M, 8, 4, 14, 2.8f, 10, 20, 6, 6, 15, 90, false, false, 0, 0, 0},
        {"rising slash", M, 5, 5, 18, 1.5f, 9, 22, 3, 0, 10, 120, false, true, 0, 0, 0},
        {"sword wave", P, 10, 1, 16, 0, 7, 14, 3, 0, 20, 150, false, false, 10, 40, 0},
        {"cleave", M, 12, 5, 20, 2.0f, 15, 30, 8, 1, 25, 240, false, false, 0, 0, 0},
        {"parry", B, 2, 10, 10, 0, 0, 0, 0, 0, 10, 120, false, false, 0, 12, 0},
        {"charge", M, 6, 10, 12, 1.2f, 8, 16, 6, 12, 15, 150, false, false, 0, 0, 0},
        {"focus", B, 20, 1, 10, 0, 0, 0, 0, 0, 0, 600, false, false, 0, 0, 40},
        {"finisher", M, 16, 4, 24, 1.6f, 25, 40, 10, 1, 50, 600, false, false, 0, 0, 0},
    }},
};

const RoleSpec kTY = {
    "TY", 90.0f, 2.6f, 8.0f, 7.0f, 8.0f, 0.45f,
    {"staff", M, 6, 3, 10, 1.2f, 4, 10, 3, 0, 0, 10, false, false, 0, 0, 0},
    {"staff sweep", M, 14, 4, 18, 1.6f, 10, 20, 8, 0, 0, 40, false, false, 0, 0, 0},
    {"seal", M, 8, 2, 22, 0.8f, 6, 30, 5, 0, 0, 60, true, false, 0, 0, 0},
    {{
        {"fire bolt", P, 8, 1, 14, 0, 7, 12, 3, 0, 12, 45, false, false, 14, 70, 0},
        {"heavy orb", P, 20, 1, 20, 0, 16, 30, 6, 0, 25, 180, false, false, 6, 140, 0},
        {"ice spike", P, 12, 1, 12, 0, 5, 40, 2, 0, 18, 240, false, false, 18, 50, 0},
        {"repel", M, 4, 6, 16, 2.2f, 4, 10, 14, 0, 15, 180, false, true, 0, 0, 0},
        {"blink", T, 6, 1, 10, -7.0f, 0, 0, 0, 0, 20, 240, false, false, 0, 0, 0},
        {"mine", P, 10, 1, 12, 4.0f, 10, 30, 4, 0, 20, 300, false, false, 0, 240, 0},
        {"meditate", B, 30, 1, 10, 0, 0, 0, 0, 0, 0, 600, false, false, 5, 0, 50},
        {"meteor", P, 30, 1, 24, 0, 28, 40, 8, 0, 60, 720, true, false, 9, 120, 0},
    }},
};

const RoleSpec kSM = {
    "SM", 70.0f, 5.5f, 16.0f, 10.0f, 10.0f, 0.35f,
    {"stab", M, 3, 2, 6, 1.0f, 4, 10, 2, 0, 0, 6, false, false, 0, 0, 0},
    {"heavy stab", M, 7, 3, 12, 1.2f, 9, 20, 5, 1, 0, 30, false, false, 0, 0, 0},
    {"choke", M, 4, 2, 16, 0.8f, 9, 36, 3, 0, 0, 50, true, false, 0, 0, 0},
    {{
        {"shadow step", T, 4, 1, 6, 0.9f, 0, 0, 0, 0, 20, 180, false, false, 0, 0, 0},
        {"triple stab", M, 4, 9, 10, 1.1f, 10, 18, 2, 0, 15, 120, false, false, 0, 0, 0},
        {"poison dart", P, 6, 1, 10, 0, 4, 8, 1, 0, 8, 60, false, false, 20, 40, 0},
        {"backflip kick", M, 5, 4, 14, 1.3f, 7, 16, 8, -6, 10, 120, false, true, 0, 0, 0},
        {"vanish", B, 1, 1, 4, 0, 0, 0, 0, 0, 25, 300, false, false, 0, 30, 0},
        {"lunge", M, 5, 6, 12, 1.0f, 8, 16, 4, 14, 12, 120, false, false, 0, 0, 0},
        {"sweep", M, 6, 3, 16, 1.6f, 6, 40, 3, 0, 15, 180, true, false, 0, 0, 0},
        {"execute", M, 10, 3, 20, 1.0f, 22, 30, 6, 1, 45, 600, false, false, 0, 0, 0},
    }},
};

}  // namespace

const RoleSpec& role_spec(Role role) {
  switch (role) {
    case Role::HX:
      return kHX;
    case Role::TY:
      return kTY;
    case Role::SM:
      return kSM;
  }
  return kHX;
}

const char* role_name(Role role) { return role_spec(role).name; }

bool parse_role(const std::string& text, Role* out) {
  std::string up;
  for (char c : text) up.push_back(static_cast<char>(std::toupper(static_cast<unsigned char>(c))));
  for (int r = 0; r < kRoles; ++r) {
    if (up == role_name(static_cast<Role>(r))) {
      *out = static_cast<Role>(r);
      return true;
    }
  }
  return false;
}

const MoveSpec* move_of(Role role, int action) {
  const RoleSpec& spec = role_spec(role);
  if (action == kLight) return &spec.light;
  if (action == kHeavy) return &spec.heavy;
  if (action == kGrab) return &spec.grab;
  if (action >= kSkill0 && action < kActions) return &spec.skills[action - kSkill0];
  return nullptr;
}

}  // namespace duel
