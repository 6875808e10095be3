#!/usr/bin/env bash
# Compares two builds of prr on the figures a refactor must keep, in one sitting on one machine:
#  - `prrd bench train`: CartPole PPO throughput at CleanRL's shape (4 envs x 128 steps, 4 epochs x
#    4 minibatches), the first line of its output;
#  - `prrctl bench --concurrency 64` unary GetAction on the shipped model (each build's prrctl
#    against its own prrd).
# Runs alternate (old, new, old, new, ...) so that drift of the machine hits both alike, and it
# prints every run, the medians (and means) and the ratio new/old.
# Usage: scripts/bench-compare.sh OLD_BIN_DIR NEW_BIN_DIR [ROUNDS]   (dirs holding prrd and prrctl)
# PRR_BENCH_STEPS (100000) sets the training runs' steps, PRR_BENCH_SECS (5) each serving run.
set -euo pipefail
cd "$(dirname "$0")/.."
old="$1" new="$2" rounds="${3:-3}"
steps="${PRR_BENCH_STEPS:-100000}" secs="${PRR_BENCH_SECS:-5}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

train() { # bin dir -> env steps/s at CleanRL's shape
  "$1/prrd" bench train --steps "$steps" 2>/dev/null | awk '/ 4 envs x 128 steps/ {print $(NF-7)}'
}
serve() { # bin dir -> unary GetAction actions/s at concurrency 64
  local port=50093 data="$work/data-$RANDOM"
  "$1/prrd" serve --models models --data-dir "$data" --listen "127.0.0.1:$port" --metrics-listen off \
    --log warn &
  local pid=$!
  for _ in $(seq 100); do
    "$1/prrctl" --addr "127.0.0.1:$port" health >/dev/null 2>&1 && break
    sleep 0.1
  done
  "$1/prrctl" --addr "127.0.0.1:$port" --json bench --concurrency 64 --duration "$secs" \
    --model fetch-the-key --task key1 >"$work/bench.json" 2>/dev/null || true
  kill "$pid"; wait "$pid" 2>/dev/null || true
  python3 -c 'import json,sys; print(round(json.load(open(sys.argv[1]))["load"]["actions_per_sec"]))' "$work/bench.json"
}

declare -A runs
for r in $(seq "$rounds"); do
  for which in old new; do
    dir="${!which}"
    t="$(train "$dir")"; s="$(serve "$dir")"
    echo "round $r $which: bench train cleanrl-shape $t env steps/s; prrctl bench c=64 unary $s actions/s"
    runs[$which-train]+=" ${t%.*}"
    runs[$which-serve]+=" $s"
  done
done
# Medians: one disturbed run on a shared machine moves a mean, hardly a median.
for f in train serve; do
  python3 - "$f" "${runs[old-$f]}" "${runs[new-$f]}" <<'PY'
import statistics, sys
f, old, new = sys.argv[1], [float(x) for x in sys.argv[2].split()], [float(x) for x in sys.argv[3].split()]
mo, mn = statistics.median(old), statistics.median(new)
print(f"median {f}: old {mo:.0f}, new {mn:.0f}, new/old {mn / mo:.3f} (means {statistics.mean(old):.0f} / {statistics.mean(new):.0f})")
PY
done
