#!/usr/bin/env bash
# The jobs benchmark (`make bench-jobs`): a release prrd on a copy of the shipped models, then
#  1. unary GetAction at concurrency 16, idle and with a TRANSFER_RESIDUAL job training, in one
#     `prrctl bench` run (the p99 ratio); 1b. the same with the job on a remote environment
#     whose game (8 FetchTheKeys, `--job-game`) runs in prrctl's process;
#  2. the paper's key=3 transfer: TRANSFER_RESIDUAL on the shipped model with 7000 episodes, timed
#     from submission to the new version being served;
#  3. the served key3 task, greedy, over 100 evaluation episodes (`prrctl eval`).
# Usage: scripts/bench-jobs.sh [TARGET_DIR]   (default: target)
# PRR_BENCH_SEED (0) seeds the transfer; PRR_BENCH_HP adds hyperparameter overrides to it, e.g.
# PRR_BENCH_HP="entropy_coef=0 learning_rate=0.001"; PRR_BENCH_SECS (10) is each bench phase.
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${1:-${CARGO_TARGET_DIR:-target}}/release"
seed="${PRR_BENCH_SEED:-0}"
work="$(mktemp -d)"
port="${PRR_BENCH_PORT:-50071}"
addr="127.0.0.1:$port"
cp -r models "$work/models"
"$bin/prrd" serve --models "$work/models" --data-dir "$work/data" --listen "$addr" --metrics-listen off \
  --log warn &
prrd=$!
trap 'kill $prrd 2>/dev/null || true; wait $prrd 2>/dev/null || true; rm -rf "$work"' EXIT
for _ in $(seq 100); do
  "$bin/prrctl" --addr "$addr" health >/dev/null 2>&1 && break
  sleep 0.1
done
ctl=("$bin/prrctl" --addr "$addr" --token-file "$work/data/admin.token")
hp=()
for kv in ${PRR_BENCH_HP:-}; do hp+=(--hp "$kv"); done

echo "== 1. GetAction p99 at concurrency 16, idle and with a transfer job training"
"${ctl[@]}" bench --concurrency 16 --duration "${PRR_BENCH_SECS:-10}" --model fetch-the-key --task key1 \
  --job-task key3 --job-param keys=3

echo "== 1b. The same with a TRANSFER_RESIDUAL job on a remote environment, fed by a game of 8 FetchTheKeys"
"${ctl[@]}" bench --concurrency 16 --duration "${PRR_BENCH_SECS:-10}" --model fetch-the-key --task key1 \
  --job-task key3 --job-env remote --job-param name=bench-key3 --job-game fetch-the-key --job-game-param keys=3

echo "== 2. TRANSFER_RESIDUAL to fetch-the-key keys=3, 7000 episodes (seed $seed; overrides: ${PRR_BENCH_HP:-none})"
start=$(date +%s%N)
"${ctl[@]}" jobs submit transfer --base fetch-the-key --env fetch-the-key --param keys=3 --task key3 \
  --episodes 7000 --seed "$seed" "${hp[@]}" --watch
end=$(date +%s%N)
ms=$(( (end - start) / 1000000 ))
echo "job wall time: $((ms / 1000)).$(printf %03d $((ms % 1000))) s (submission to the new version served)"

echo "== 3. The served key3 task, greedy, 100 episodes"
"${ctl[@]}" eval --model fetch-the-key --task key3 --env fetch-the-key --param keys=3 \
  --episodes 100 --seed 12345
