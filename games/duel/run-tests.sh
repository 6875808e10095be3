#!/usr/bin/env bash
# Builds the duel game (CMake, Debian's gRPC), runs its rule tests (ctest), mypy --strict on the
# experiment's scripts, then its tests against
# a real prrd (tests/test_duel_prrd.py, with the Python client's venv): $PRRD or
# $CARGO_TARGET_DIR/debug/prrd or target/debug/prrd. DUEL_BUILD_DIR chooses the build folder.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
build="${DUEL_BUILD_DIR:-$here/build}"
cmake -S "$here" -B "$build" -DCMAKE_BUILD_TYPE=Release > /dev/null
cmake --build "$build" -j "$(nproc)"
(cd "$build" && ctest --output-on-failure)
"$build/duel-game" bench --seconds 1
prrd="${PRRD:-${CARGO_TARGET_DIR:-$repo/target}/debug/prrd}"
if [ ! -x "$prrd" ]; then
  echo "run-tests: no prrd at $prrd: build it (cargo build -p prr-server --bin prrd) or set PRRD" >&2
  exit 1
fi
python="${PRR_CACHE:-$HOME/.cache/prr}/venv/bin/python"
if [ ! -x "$python" ]; then
  echo "run-tests: no venv at $python: run client/python/run-tests.sh first (it makes the venv)" >&2
  exit 1
fi
# The experiment's scripts, typed (mypy comes with the venv of client/python/run-tests.sh).
MYPYPATH="$repo/client/python/tests" "$python" -m mypy --strict --cache-dir "$build/mypy-cache" \
  "$here/experiment.py" "$here/report.py" "$here/ship.py"
DUEL_GAME="$build/duel-game" PRR_PRRD="$prrd" "$python" -m pytest -q -p no:cacheprovider "$here/tests/test_duel_prrd.py" "$@"
