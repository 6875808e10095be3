#!/usr/bin/env bash
# The replicas benchmark (`make bench-replicas`): release prrd serving replicas of the shipped
# models on loopback, and `prrctl bench` through client-side balancing over 1, 2 and 3 of them,
# against one prrd reached directly, all in this run:
#   unary GetAction and batched GetActions (PRR_BENCH_BATCH observations, default 256) at
#   concurrency PRR_BENCH_CONCURRENCY (64), PRR_BENCH_SECS (5) seconds of each kind of call.
# Per-replica efficiency = aggregate actions/s / (n x the single prrd's). Client and replicas share
# this machine's cores, so on a small machine the figures show the balancing's overhead, not
# scale. The last lines give the arithmetic for 1M actions/s at the measured single-prrd rates.
# Usage: scripts/bench-replicas.sh [TARGET_DIR]   (default: target; PRR_BENCH_PROFILE=debug runs
# the dev-profile binaries instead of the release ones)
# Each section is a function called at the end: another measurement over the same replicas is
# one more function there.
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${1:-${CARGO_TARGET_DIR:-target}}/${PRR_BENCH_PROFILE:-release}"
concurrency="${PRR_BENCH_CONCURRENCY:-64}"
secs="${PRR_BENCH_SECS:-5}"
batch="${PRR_BENCH_BATCH:-256}"
base_port="${PRR_BENCH_PORT:-50081}"
work="$(mktemp -d)"
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
  rm -rf "$work"
}
trap cleanup EXIT

addrs=()
for i in 1 2 3; do
  addr="127.0.0.1:$((base_port + i - 1))"
  "$bin/prrd" serve --role serve --models models --data-dir "$work/data$i" --listen "$addr" --metrics-listen off \
    --log warn 2>"$work/prrd$i.log" &
  pids+=($!)
  addrs+=("$addr")
done
for addr in "${addrs[@]}"; do
  for _ in $(seq 300); do
    "$bin/prrctl" --addr "$addr" health >/dev/null 2>&1 && break
    sleep 0.1
  done
  "$bin/prrctl" --addr "$addr" health >/dev/null || { cat "$work"/prrd*.log >&2; exit 1; }
done

# prrctl bench --json over ADDR with the extra flags; the JSON goes to $work/NAME.json.
bench() {
  local name=$1 addr=$2
  shift 2
  "$bin/prrctl" --addr "$addr" --json bench --concurrency "$concurrency" --duration "$secs" \
    --model fetch-the-key --task key1 "$@" > "$work/$name.json"
}

throughput() {
  echo "== Aggregate actions/s through client-side balancing over 1, 2, 3 replicas (commit $(git rev-parse --short HEAD 2>/dev/null || echo unknown))"
  bench single-unary "${addrs[0]}"
  bench single-batch "${addrs[0]}" --batch "$batch"
  # One replica through the balanced channel: dns:/// of its IP address resolves to itself.
  local lists=("dns:///${addrs[0]}" "${addrs[0]},${addrs[1]}" "${addrs[0]},${addrs[1]},${addrs[2]}")
  for n in 1 2 3; do
    bench "n$n-unary" "${lists[$((n - 1))]}"
    bench "n$n-batch" "${lists[$((n - 1))]}" --batch "$batch"
  done
  python3 - "$work" "$concurrency" "$batch" "$(nproc)" <<'EOF'
import json, math, sys
work, concurrency, batch, cores = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
def load(name):
    with open(f"{work}/{name}.json") as f:
        return json.load(f)
single = {k: load(f"single-{k}")["load"]["actions_per_sec"] for k in ("unary", "batch")}
print(f"{cores} cores shared by the client and every replica: this shows the balancing's overhead, not scale.")
print(f"concurrency {concurrency}; batch = GetActions of {batch} observations")
print(f"{'prrd(s)':<26} {'unary act/s':>12} {'eff.':>6} {'p99 us':>9} {'batch act/s':>13} {'eff.':>6} {'p99 us':>9} {'retries':>8} {'errors':>7}")
rows = [("1, direct", 1, "single")] + [(f"{n}, balanced", n, f"n{n}") for n in (1, 2, 3)]
for label, n, prefix in rows:
    u, b = load(f"{prefix}-unary"), load(f"{prefix}-batch")
    ua, ba = u["load"]["actions_per_sec"], b["load"]["actions_per_sec"]
    errors = sum(u["load"]["errors"].values()) + sum(b["load"]["errors"].values())
    print(f"{label:<26} {ua:>12,.0f} {ua / (n * single['unary']):>6.2f} {u['load']['p99_us']:>9.0f} "
          f"{ba:>13,.0f} {ba / (n * single['batch']):>6.2f} {b['load']['p99_us']:>9.0f} "
          f"{u['retries'] + b['retries']:>8} {errors:>7}")
print("efficiency = aggregate / (n x the direct single prrd's actions/s)")
for kind, what in (("unary", "unary GetAction"), ("batch", f"GetActions of {batch}")):
    rate = single[kind]
    replicas = math.ceil(1e6 / rate)
    print(f"1M actions/s as {what} at the single-prrd rate {rate:,.0f}/s ({cores} cores, client included): "
          f"{replicas} replicas x {cores} cores = {replicas * cores} cores")
EOF
}

throughput
