// An ASCII picture of a match state (the `render` mode, and the README's figure).
#pragma once

#include <string>

#include "duel/game.h"

namespace duel {

// 60 columns of arena (3 per unit), 8 rows of height; fighter 0 in capitals, fighter 1 in lower
// case, `>`/`<` its facing, `o` a projectile, `^` a mine; then a status line per fighter.
std::string render(const State& state);

}  // namespace duel
