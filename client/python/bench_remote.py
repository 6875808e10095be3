#!/usr/bin/env python3
"""Benchmark of remote environments: Gymnasium CartPole-v1 feeding a prrd job from Python.

Shapes (default `1x8,4x8`): C connections of N instances each, every connection in its own
process, each shape run with each `--gym` mode (default both: `sync`, one Python CartPoleEnv per
instance as any Gymnasium environment runs; `vector`, Gymnasium's numpy CartPoleVectorEnv), all feeding one PPO_SCRATCH job on `remote:NAME` that this script submits (and cancels
after the shape) unless `--job` names one. Prints, per shape, the whole-loop environment steps/s
(instance steps over the measured wall time, summed over connections) and where a Python game's
time goes per batch: inside `env.step` (its own stepping), the client's work (conversion,
protobuf, grpc), waiting for round trips, and waiting for the daemon's PPO updates (the waits
for ActionBatches whose policy_version grew). Needs a prrd with prr.v1.Environments:

    python bench_remote.py --prrd target/debug/prrd            # the whole table (below)
    python bench_remote.py --addr 127.0.0.1:50051 --token-file ~/.local/state/prrd/admin.token

With `--prrd` it starts a daemon of its own (its job thread at nice 0, as the in-process
training runs), first runs `prrctl bench remote --json` against it (the engine's in-process
CartPole and Rust games of the same shapes; `--prrctl`, by default the prrctl beside `--prrd`,
built with the feature `builtin-envs`), then the Python games, and prints one table: in-process,
Rust game and Python game steps/s with their ratios to in-process.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "client" / "python" / "tests"))

from daemon import Daemon  # noqa: E402


#: `--gym` modes: how the game process holds its CartPole-v1 instances.
GYM_MODES = {
    # One Python CartPole per instance (gymnasium's SyncVectorEnv): how any Gymnasium
    # environment runs, and the benchmark's reference shape.
    "sync": "one CartPoleEnv per instance (SyncVectorEnv)",
    # Gymnasium's own numpy CartPoleVectorEnv, what `gymnasium.make_vec("CartPole-v1", n)`
    # gives by default: all instances in one array step.
    "vector": "gymnasium's CartPoleVectorEnv (make_vec's default for CartPole-v1)",
}


def worker(addr: str, job: str, token: str | None, instances: int, seconds: float, gym: str, out: Any) -> None:
    """One game process: CartPole-v1 x `instances` (held as `gym` says) attached for `seconds`;
    its stats to `out`."""
    import gymnasium

    from prr_client import attach

    if gym == "vector":
        env = gymnasium.make_vec("CartPole-v1", num_envs=instances, vectorization_mode="vector_entry_point")
    else:
        env = gymnasium.make_vec(
            "CartPole-v1",
            num_envs=instances,
            vectorization_mode="sync",
            vector_kwargs={"autoreset_mode": gymnasium.vector.AutoresetMode.SAME_STEP},
        )
    try:
        before = resource.getrusage(resource.RUSAGE_SELF)
        stats = attach(addr, env, job=job, token=token, max_seconds=seconds, client_name="bench_remote", max_reconnects=2)
        after = resource.getrusage(resource.RUSAGE_SELF)
        out.put(
            {
                "steps": stats.steps,
                "batches": stats.batches,
                "episodes": stats.episodes,
                "env_seconds": stats.env_seconds,
                "wait_seconds": stats.wait_seconds,
                # getattr: the same benchmark measures older clients, which did not count them.
                "update_wait_seconds": getattr(stats, "update_wait_seconds", 0.0),
                "updates_waited": getattr(stats, "updates_waited", 0),
                "total_seconds": stats.total_seconds,
                "detached": stats.detached_reason,
                "cpu_seconds": after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime,
                "context_switches": after.ru_nvcsw + after.ru_nivcsw - before.ru_nvcsw - before.ru_nivcsw,
            }
        )
    except Exception as e:  # noqa: BLE001 - reported by the parent
        out.put({"error": repr(e)})
    finally:
        env.close()


def cpu_seconds(pid: int | None) -> float | None:
    """CPU seconds (user and system) of process `pid` so far (Linux /proc; None elsewhere)."""
    if pid is None:
        return None
    try:
        rest = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(rest[11]) + int(rest[12])) / os.sysconf("SC_CLK_TCK")


def run_shape(
    addr: str,
    job: str,
    token: str | None,
    shape: tuple[int, int, str],
    seconds: float,
    daemon_pid: int | None,
) -> dict[str, Any]:
    """Runs one shape (connections, instances, gym mode); the aggregated figures (the daemon's
    CPU time too, given its pid)."""
    connections, instances, gym = shape
    ctx = mp.get_context("spawn")
    daemon_cpu = cpu_seconds(daemon_pid)
    out = ctx.Queue()
    started = time.perf_counter()
    procs = [ctx.Process(target=worker, args=(addr, job, token, instances, seconds, gym, out)) for _ in range(connections)]
    for p in procs:
        p.start()
    results = [out.get(timeout=seconds + 120) for _ in procs]
    for p in procs:
        p.join(30)
    wall = time.perf_counter() - started
    daemon_cpu_after = cpu_seconds(daemon_pid)
    errors = [r["error"] for r in results if "error" in r]
    if errors:
        raise SystemExit(f"shape {connections}x{instances}: {errors}")
    steps = sum(r["steps"] for r in results)
    env_s = sum(r["env_seconds"] for r in results)
    wait_s = sum(r["wait_seconds"] for r in results)
    total_s = sum(r["total_seconds"] for r in results)
    batches = sum(r["batches"] for r in results)
    update_s = sum(r["update_wait_seconds"] for r in results)
    updates = sum(r["updates_waited"] for r in results)
    # Steps/s over each connection's own attach time, summed: the processes run side by side.
    rate = sum(r["steps"] / r["total_seconds"] for r in results if r["total_seconds"] > 0)
    return {
        "shape": f"{connections}x{instances}",
        "gym": gym,
        "steps": steps,
        "batches": batches,
        "episodes": sum(r["episodes"] for r in results),
        "steps_per_second": rate,
        "wall_seconds": wall,
        "env_share": env_s / total_s if total_s else 0.0,
        "wait_share": wait_s / total_s if total_s else 0.0,
        "other_share": max(0.0, 1 - (env_s + wait_s) / total_s) if total_s else 0.0,
        "env_us_per_step": 1e6 * env_s / steps if steps else 0.0,
        "env_step_only_steps_per_second": steps / env_s if env_s else 0.0,
        "wait_us_per_batch": 1e6 * wait_s / batches if batches else 0.0,
        # Per batch of one connection: where its time goes (the four add up to its loop time).
        "per_batch_us": {
            "env_step": 1e6 * env_s / batches if batches else 0.0,
            "client": 1e6 * max(0.0, total_s - env_s - wait_s) / batches if batches else 0.0,
            "round_trip_wait": 1e6 * (wait_s - update_s) / batches if batches else 0.0,
            "update_wait": 1e6 * update_s / batches if batches else 0.0,
        },
        "round_trip_us": 1e6 * (wait_s - update_s) / (batches - updates) if batches > updates else 0.0,
        "update_ms": 1e3 * update_s / updates if updates else 0.0,
        "detached": sorted({r["detached"] for r in results}),
        # CPU per instance step: the Python games' (gym, client, grpc's threads) and the daemon's
        # (which also ran the setup and teardown of the shape, a few ms). Load-independent,
        # unlike the rates, on a machine whose other work slows wall time.
        "python_cpu_us_per_step": 1e6 * sum(r["cpu_seconds"] for r in results) / steps if steps else 0.0,
        "python_context_switches_per_batch": sum(r["context_switches"] for r in results) / batches if batches else 0.0,
        "daemon_cpu_us_per_step": (
            1e6 * (daemon_cpu_after - daemon_cpu) / steps
            if steps and daemon_cpu is not None and daemon_cpu_after is not None else None
        ),
    }


def own_daemon(prrd: str, tmp: Path) -> Daemon:
    """A `prrd serve` of the bench's own (the tests' fixture): a models copy, its job thread at nice 0."""
    return Daemon(tmp, "--job-nice", "0", "--log", "warn,prr_server::cli=info", copy_models=True, prrd=prrd)


def submit(addr: str, token: str | None, name: str) -> str:
    """A PPO_SCRATCH job on remote:NAME (CartPole's spaces) with the largest episode budget."""
    import grpc
    from google.protobuf import struct_pb2

    from prr_client._proto.prr.v1 import models_pb2, training_pb2, training_pb2_grpc

    hp = struct_pb2.Struct()  # the engine's PPO defaults; the batch is the instances attached
    meta = (("authorization", f"Bearer {token}"),) if token else ()
    with grpc.insecure_channel(addr) as channel:
        response = training_pb2_grpc.TrainingStub(channel).SubmitJob(
            training_pb2.SubmitJobRequest(
                kind=training_pb2.PPO_SCRATCH,
                environment=models_pb2.Environment(
                    id="remote", params={"name": name, "observation_size": "4", "actions": "2"}
                ),
                task=name,
                episodes=1_000_000,
                seed=1,
                hyperparameters=hp,
            ),
            metadata=meta,
            timeout=30,
        )
        job = str(response.id)
        # A queued job refuses games: wait until the pool runs it.
        stub = training_pb2_grpc.TrainingStub(channel)
        deadline = time.monotonic() + 60
        while stub.GetJob(training_pb2.GetJobRequest(id=job), metadata=meta, timeout=30).state == training_pb2.QUEUED:
            if time.monotonic() > deadline:
                raise SystemExit(f"job {job} still QUEUED after 60 s")
            time.sleep(0.1)
    return job


def cancel(addr: str, token: str | None, job: str) -> None:
    """Cancels the job (it would otherwise wait for games)."""
    import grpc

    from prr_client._proto.prr.v1 import training_pb2, training_pb2_grpc

    with grpc.insecure_channel(addr) as channel:
        training_pb2_grpc.TrainingStub(channel).CancelJob(
            training_pb2.CancelJobRequest(id=job),
            metadata=(("authorization", f"Bearer {token}"),) if token else (),
            timeout=30,
        )


def rust_figures(
    prrctl: str, addr: str, token: str | None, episodes: int, steps: int
) -> dict[tuple[int, int], dict[str, Any]]:
    """`prrctl bench remote --json` against the daemon at `addr`: in-process and Rust-game figures
    per (connections, instances)."""
    env = dict(os.environ, PRRCTL_TOKEN=token) if token else None
    done = subprocess.run(
        [prrctl, "--addr", addr, "bench", "remote", "--json", "--episodes", str(episodes), "--steps", str(steps)],
        capture_output=True, text=True, check=False, env=env,
    )
    if done.returncode != 0:
        raise SystemExit(f"{prrctl} bench remote failed ({done.returncode}): {done.stderr.strip()[-2000:]}")
    figures = {}
    for line in done.stdout.splitlines():
        if line.startswith("{"):
            row = json.loads(line)
            figures[(int(row["connections"]), int(row["instances"]))] = row
    return figures


def print_table(rows: list[dict[str, Any]], rust: dict[tuple[int, int], dict[str, Any]]) -> None:
    """One table: in-process, Rust and Python games with ratios; then where a Python
    game's batch goes (wall time) and the CPU each side spends per instance step."""
    print(f"{'shape':>5} {'gym':>6} {'in-process':>10} {'Rust game':>16} {'Python game':>16} {'Python env.step alone':>22}")
    for f in rows:
        key = (f["connections"], f["instances"])
        local = rust.get(key, {}).get("in_process_steps_per_second", 0.0)

        def rate(x: float) -> str:
            return f"{x:,.0f} ({x / local:.2f})" if local and x else (f"{x:,.0f}" if x else "-")

        remote = rust.get(key, {}).get("remote_steps_per_second", 0.0)
        print(
            f"{f['shape']:>5} {f['gym']:>6} {local:>10,.0f} {rate(remote):>16} {rate(f['steps_per_second']):>16} "
            f"{f['env_step_only_steps_per_second']:>16,.0f} st/s",
            flush=True,
        )
    print(
        f"\n{'shape':>5} {'gym':>6} | Python game, us per batch: {'env.step':>8} {'client':>6} {'round trips':>11} "
        f"{'updates':>7} | CPU us per step: {'in-process':>10} {'daemon':>6} {'Python':>6} | ctx switches/batch"
    )
    for f in rows:
        b = f["per_batch_us"]
        local_cpu = rust.get((f["connections"], f["instances"]), {}).get("in_process_cpu_us_per_step")
        daemon_cpu = f.get("daemon_cpu_us_per_step")
        print(
            f"{f['shape']:>5} {f['gym']:>6} | {'':>26} {b['env_step']:>8.0f} {b['client']:>6.0f} {b['round_trip_wait']:>11.0f} "
            f"{b['update_wait']:>7.0f} | {'':>16} {local_cpu or 0:>10.1f} {daemon_cpu or 0:>6.1f} "
            f"{f['python_cpu_us_per_step']:>6.1f} | {f['python_context_switches_per_batch']:>6.1f}",
            flush=True,
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument("--addr", help="a running daemon")
    target.add_argument("--prrd", help="start this prrd on a temporary data folder")
    parser.add_argument("--prrctl", help="run `prrctl bench remote` (feature builtin-envs) first; default: beside --prrd")
    parser.add_argument("--token-file", help="the admin (or environment) token; --prrd uses its own")
    parser.add_argument("--job", help="attach to this job instead of submitting one per shape")
    parser.add_argument("--shapes", default="1x8,4x8", help="CONNECTIONSxINSTANCES, comma-separated (default 1x8,4x8)")
    parser.add_argument(
        "--gym",
        default="sync,vector",
        help="how a game holds its CartPoles, comma-separated: "
        + "; ".join(f"{k}: {v}" for k, v in GYM_MODES.items())
        + " (default sync,vector)",
    )
    parser.add_argument("--seconds", type=float, default=20.0, help="measured seconds per shape (default 20)")
    parser.add_argument("--rust-episodes", type=int, default=1000, help="--episodes of `prrctl bench remote` (1000)")
    parser.add_argument("--rust-steps", type=int, default=100_000, help="--steps of `prrctl bench remote` (100000)")
    parser.add_argument("--no-rust", action="store_true", help="skip `prrctl bench remote` (no in-process figures)")
    parser.add_argument("--json", action="store_true", help="print one JSON object per shape")
    args = parser.parse_args(argv)
    shapes = []
    for shape in args.shapes.split(","):
        c, _, n = shape.partition("x")
        if not (c.isdigit() and n.isdigit() and int(c) > 0 and int(n) > 0):
            parser.error(f"--shapes: {shape!r} is not CONNECTIONSxINSTANCES")
        for gym in args.gym.split(","):
            if gym not in GYM_MODES:
                parser.error(f"--gym: {gym!r} is not one of {', '.join(GYM_MODES)}")
            shapes.append((int(c), int(n), gym))
    prrctl = args.prrctl or (str(Path(args.prrd).with_name("prrctl")) if args.prrd else None)
    tmp = Path(tempfile.mkdtemp(prefix="prr-bench-remote-"))
    daemon = own_daemon(args.prrd, tmp) if args.prrd else None
    rows = []
    rust: dict[tuple[int, int], dict[str, Any]] = {}
    try:
        addr = daemon.addr if daemon else args.addr
        token = daemon.admin_token if daemon else (Path(args.token_file).read_text().strip() if args.token_file else None)
        if prrctl and not args.no_rust:
            rust = rust_figures(prrctl, addr, token, args.rust_episodes, args.rust_steps)
        for k, (connections, instances, gym) in enumerate(shapes):
            job = args.job or submit(addr, token, f"bench-cartpole-{os.getpid()}-{k}")
            try:
                pid = daemon.process.pid if daemon else None
                figures = run_shape(addr, job, token, (connections, instances, gym), args.seconds, pid)
            finally:
                if not args.job:
                    cancel(addr, token, job)
            figures.update(rust.get((connections, instances), {}))
            figures.update(connections=connections, instances=instances)
            rows.append(figures)
            if args.json:
                print(json.dumps(figures), flush=True)
    finally:
        if daemon:
            daemon.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    if not args.json:
        print_table(rows, rust)
    return 0


if __name__ == "__main__":
    sys.exit(main())
