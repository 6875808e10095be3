// duel-game: the duel as a game that uses prrd. Modes: attach (training), play (real time),
// render (an ASCII picture), bench (in-game speed). `duel-game MODE --help` is not needed: an
// unknown option names itself, and the README lists every option.
#include <cstdio>
#include <cstring>
#include <exception>
#include <string>

#include "modes.h"

namespace {

const char* kUsage =
    "usage: duel-game MODE [options]\n"
    "  attach --addr HOST:PORT --token-file F (--job ID | --env NAME) [--task T] --me HX\n"
    "         --opponent TY [--instances N] [--seed S] [--difficulty D] [--episode-seconds S]\n"
    "         [--max-reconnects K] [--returns-csv FILE]\n"
    "  play   --addr HOST:PORT --model M --task T [--token-file F] [--version V] [--greedy]\n"
    "         [--matches K] [--seconds S] [--decision-hz H] [--opponent TY] [--seed S]\n"
    "         [--difficulty D] [--episode-seconds S] [--matches-per-connection C] [--json]\n"
    "  render [--seed S] [--frames F] [--me HX] [--opponent TY]\n"
    "  bench  [--seconds S] [--instances N] [--me HX] [--opponent TY] [--agent random|idle|scripted]\n"
    "         [--difficulty D]\n";

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2 || std::strcmp(argv[1], "--help") == 0 || std::strcmp(argv[1], "help") == 0) {
    std::fputs(kUsage, argc < 2 ? stderr : stdout);
    return argc < 2 ? 64 : 0;
  }
  const std::string mode = argv[1];
  try {
    if (mode == "attach") return duel::run_attach(argc, argv);
    if (mode == "play") return duel::run_play(argc, argv);
    if (mode == "render") return duel::run_render(argc, argv);
    if (mode == "bench") return duel::run_bench(argc, argv);
    std::fprintf(stderr, "duel-game: unknown mode `%s`\n%s", mode.c_str(), kUsage);
    return 64;
  } catch (const duel::UsageError& e) {
    std::fprintf(stderr, "duel-game %s: %s\n", mode.c_str(), e.what());
    return 64;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "duel-game %s: %s\n", mode.c_str(), e.what());
    return 1;
  }
}
