#!/usr/bin/env bash
# SwimmerGather's environment speed against a baseline in one sitting: Debian's MuJoCo 2.2.2
# (libmujoco-dev) stepping the same MJCF in a plain C loop (scripts/mujoco222_swimmer.c: the
# physics alone), then prr's whole environment on MuJoCo 3.17 (the engine's ignored test
# `swimmer_gather::tests::speed`: physics, catches and sensors, random torques, 18/5).
# Runs alternate (baseline, prr, baseline, prr, ...) so that drift of the machine hits both alike;
# prints every run, the medians and the ratio prr / baseline, all per second of CPU time.
# Usage: scripts/swimmer-speed.sh [ROUNDS]   (needs libmujoco-dev: apt-get install libmujoco-dev,
# and the native libraries of scripts/setup.sh in the environment, as `make test` sets them)
set -euo pipefail
cd "$(dirname "$0")/.."
rounds="${1:-3}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
gcc -O2 -o "$work/mujoco222" scripts/mujoco222_swimmer.c -lmujoco
cargo test -q -p prr-engine --lib --no-run 2>/dev/null
base=() ours=()
for r in $(seq "$rounds"); do
  b=$("$work/mujoco222" engine/src/env/swimmer.xml 40000 | tee /dev/stderr | awk '{print $(NF-3)}')
  o=$(cargo test -q -p prr-engine --lib swimmer_gather::tests::speed -- --ignored --nocapture 2>/dev/null \
    | grep 'env steps' | tee /dev/stderr | awk '{print $(NF-3)}')
  base+=("$b") ours+=("$o")
done
median() { printf '%s\n' "$@" | sort -n | awk '{a[NR]=$1} END {print (NR % 2) ? a[(NR + 1) / 2] : (a[NR / 2] + a[NR / 2 + 1]) / 2}'; }
mb=$(median "${base[@]}") mo=$(median "${ours[@]}")
echo "median env steps per CPU second over $rounds rounds: MuJoCo 2.2.2 plain C loop $mb, prr (MuJoCo 3.17, whole env) $mo; ratio prr/baseline $(awk -v o="$mo" -v b="$mb" 'BEGIN {printf "%.2f", o / b}')"
