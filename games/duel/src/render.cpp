// The ASCII picture of a state.
#include "duel/render.h"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdio>
#include <vector>

namespace duel {
namespace {

constexpr int kCols = 60;
constexpr int kRows = 8;

int col_of(float x) { return std::clamp(static_cast<int>(x / kArenaWidth * kCols), 0, kCols - 1); }
int row_of(float y) { return std::clamp(kRows - 1 - static_cast<int>(y / 0.5f), 0, kRows - 1); }

std::string bar(float fraction, int width) {
  const int n = std::clamp(static_cast<int>(std::lround(fraction * width)), 0, width);
  return std::string(n, '#') + std::string(width - n, '.');
}

std::string status(const Fighter& f, int who) {
  const RoleSpec& spec = role_spec(f.role);
  const MoveSpec* m = move_of(f.role, f.move);
  const char* move = f.move == kNoMove ? "-" : (m ? m->name : (f.move == kDodge ? "dodge" : "dash"));
  char line[200];
  std::snprintf(line, sizeof line, "%d %s hp [%s] %5.1f/%-5.1f en [%s] %3.0f move %-13s stun %2d%s%s",
                who, spec.name, bar(f.health / spec.max_health, 20).c_str(), f.health,
                spec.max_health, bar(f.energy / kMaxEnergy, 10).c_str(), f.energy, move, f.stun,
                f.blocking ? " block" : "", f.invulnerable > 0 ? " invulnerable" : "");
  return line;
}

}  // namespace

std::string render(const State& s) {
  std::vector<std::string> rows(kRows, std::string(kCols, ' '));
  for (const Projectile& p : s.projectiles) {
    if (p.alive) rows[row_of(p.y)][col_of(p.x)] = p.vx == 0 ? '^' : 'o';
  }
  for (int i = 0; i < 2; ++i) {
    const Fighter& f = s.fighters[i];
    char letter = role_name(f.role)[0];
    if (i == 1) letter = static_cast<char>(std::tolower(static_cast<unsigned char>(letter)));
    const int c = col_of(f.x), r = row_of(f.y);
    rows[r][c] = letter;
    if (r > 0) rows[r - 1][c] = 'O';
    const int side = std::clamp(c + f.facing, 0, kCols - 1);
    rows[r][side] = f.facing > 0 ? '>' : '<';
  }
  std::string out = "+" + std::string(kCols, '-') + "+\n";
  for (const std::string& row : rows) out += "|" + row + "|\n";
  out += "+" + std::string(kCols, '=') + "+\n";
  char clock[80];
  std::snprintf(clock, sizeof clock, "frame %d of %d (%.2f s left)\n", s.frame, s.time_limit_frames,
                static_cast<float>(s.time_limit_frames - s.frame) / kFramesPerSecond);
  out += clock;
  out += status(s.fighters[0], 0) + "\n" + status(s.fighters[1], 1) + "\n";
  return out;
}

}  // namespace duel
