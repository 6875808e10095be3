// The duel: a side-view one-on-one fighting game, a stand-in for the paper's NiShuiHan duel
// (Zhou et al., IJCAI 2019, section 4.3). Fixed time step (60 frames a second), deterministic
// for a seed: the same seed and the same actions give the same match, bit for bit.
#pragma once

#include <array>
#include <cstdint>
#include <string>

namespace duel {

constexpr int kFramesPerSecond = 60;
constexpr float kArenaWidth = 20.0f;   // x in [0, kArenaWidth]
constexpr float kMaxHeight = 4.0f;     // jump apex is below this
constexpr float kMaxSpeed = 16.0f;     // |vx| never exceeds this (dashes, knockback)
constexpr float kMaxVerticalSpeed = 12.0f;
constexpr float kMaxEnergy = 100.0f;
constexpr int kMaxStunFrames = 60;
constexpr int kSkills = 8;
constexpr int kMaxProjectiles = 8;

// The 19 actions, the same for every role.
enum Action : int {
  kIdle = 0,
  kLeft,
  kRight,
  kJump,
  kDashForward,
  kDashBack,
  kBlock,
  kDodge,
  kLight,
  kHeavy,
  kGrab,
  kSkill0,  // kSkill0 + i is role skill i, i in [0, 8)
  kActions = kSkill0 + kSkills,
};
static_assert(kActions == 19, "the paper's duel has 19 actions");

enum class Role : int { HX = 0, TY = 1, SM = 2 };
constexpr int kRoles = 3;

// What a move does once its startup is over.
enum class MoveKind : int {
  kMelee,       // a hitbox in front of the fighter, while active
  kProjectile,  // spawns a projectile at the end of startup
  kTeleport,    // moves the fighter (behind the opponent or away from it)
  kBuff,        // restores energy or health, or makes the fighter invulnerable
};

// One attack or skill of a role. Frames are at 60 frames a second.
struct MoveSpec {
  const char* name;
  MoveKind kind;
  int startup, active, recovery;  // frames
  float reach;                    // melee: hitbox from the fighter's front edge; teleport: distance
  float damage;                   // health points on a clean hit
  int hit_stun;                   // frames the defender cannot act after a clean hit
  float knockback;                // defender's vx after a hit (away from the attacker)
  float lunge;                    // attacker's vx while the move runs (forward)
  float energy_cost;
  int cooldown;                   // frames before the move can be used again
  bool unblockable;               // grabs and a few skills go through a block
  bool anti_air;                  // hits fighters in the air (ground moves miss them otherwise)
  float projectile_speed;         // projectile: units per second; buff: health restored
  int projectile_life;            // projectile: frames it flies; buff: invulnerable frames
  float energy_gain;              // buff: energy restored
};

// A role: the body and the move set.
struct RoleSpec {
  const char* name;
  float max_health;
  float walk_speed, dash_speed, jump_speed;
  float energy_regen;  // per second
  float width;         // half width of the body
  MoveSpec light, heavy, grab;
  std::array<MoveSpec, kSkills> skills;
};

const RoleSpec& role_spec(Role role);
const char* role_name(Role role);
// Parses "HX", "TY" or "SM" (any case); false for anything else.
bool parse_role(const std::string& text, Role* out);

// `Fighter::move` when no move runs (otherwise the action that started the move).
constexpr int kNoMove = -1;

struct Fighter {
  Role role = Role::HX;
  float x = 0, y = 0, vx = 0, vy = 0;
  int facing = 1;  // +1 looks right, -1 left
  float health = 0, energy = 0;
  int stun = 0;          // frames left unable to act
  bool blocking = false;
  int invulnerable = 0;  // frames left in which hits miss
  int move = kNoMove;    // the action whose move runs (kDashForward ... kSkill0 + 7), or kNoMove
  int move_frame = 0;    // frames since the move started
  bool move_hit = false; // the move already hit (a move hits once)
  std::array<int, kSkills + 3> cooldown{};  // frames left: light, heavy, grab, skills 0..7
  bool airborne() const { return y > 0.0f; }
};

struct Projectile {
  bool alive = false;
  int owner = 0;
  float x = 0, y = 0, vx = 0;
  float damage = 0;
  int hit_stun = 0;
  int life = 0;  // frames left
  bool unblockable = false;
};

// The whole state of a match.
struct State {
  std::array<Fighter, 2> fighters;
  std::array<Projectile, kMaxProjectiles> projectiles;
  int frame = 0;
  int time_limit_frames = 0;
  // Damage dealt by each fighter over the match (after blocks).
  std::array<float, 2> damage_dealt{};
  bool over() const;
  // 0 or 1 for the winner, -1 while the match runs or for a draw (equal health at the time limit).
  int winner() const;
  bool knockout() const { return fighters[0].health <= 0 || fighters[1].health <= 0; }
};

// The configuration of one match.
struct MatchConfig {
  Role me = Role::HX;
  Role opponent = Role::TY;
  float time_limit_seconds = 20.0f;
  int frames_per_step = 4;       // frames per environment step (the agent decides at 15 Hz)
  float opponent_difficulty = 0.6f;  // the scripted AI's difficulty in [0, 1] (scripted.h)
};

// A small, fast, seedable generator (splitmix64).
class Rng {
 public:
  explicit Rng(uint64_t seed = 0) : state_(seed) {}
  uint64_t next() {
    uint64_t z = (state_ += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
  }
  float uniform() { return static_cast<float>(next() >> 40) * (1.0f / 16777216.0f); }
  int below(int n) { return static_cast<int>((next() >> 33) % static_cast<uint64_t>(n)); }

 private:
  uint64_t state_;
};

// The first state of a match: fighters apart at random distance, facing each other.
State initial_state(Role a, Role b, float time_limit_seconds, Rng& rng);
// Advances the match by one frame with each fighter's action (held for that frame).
void advance_frame(State& state, const std::array<int, 2>& actions);
// True when `fighter` can start `action` now (not stunned, not in a move, cooldown and energy).
bool can_start(const Fighter& fighter, int action);
// The move spec for an attack action (kLight ... kSkill0 + 7), or nullptr.
const MoveSpec* move_of(Role role, int action);
// Frames a move takes in all (startup + active + recovery); dash and dodge included.
int move_length(Role role, int action);

// The environment the agent trains in: fighter 0 is the agent, fighter 1 the scripted AI.
struct StepResult {
  float reward = 0;
  bool terminated = false;  // knockout
  bool truncated = false;   // time limit
};

class Match {
 public:
  Match(const MatchConfig& config, uint64_t seed);
  void reset(uint64_t seed);
  // `frames_per_step` frames with the agent's action; the scripted AI decides every 4 frames.
  StepResult step(int action);
  // One frame with the agent's action (the play mode's real-time loop).
  StepResult frame(int action);
  // The agent's 101 observation numbers (observation.h).
  void observe(float* out) const;
  const State& state() const { return state_; }
  const MatchConfig& config() const { return config_; }
  // The return so far of the current episode.
  float episode_return() const { return return_; }

 private:
  MatchConfig config_;
  State state_;
  Rng rng_;
  int opponent_action_ = kIdle;
  float return_ = 0;
};

// Reward scale: damage dealt minus damage taken, each as a fraction of the victim's health, plus
// the win bonus, times these: the best episode (a knockout without taking damage) returns 10.
constexpr float kDamageRewardScale = 5.0f;
constexpr float kWinBonus = 5.0f;

}  // namespace duel
