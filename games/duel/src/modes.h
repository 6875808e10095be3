// The modes of `duel-game`; each returns the process's exit code.
#pragma once

#include "cli.h"

namespace duel {

int run_attach(int argc, char** argv);
int run_play(int argc, char** argv);
int run_render(int argc, char** argv);
int run_bench(int argc, char** argv);

}  // namespace duel
