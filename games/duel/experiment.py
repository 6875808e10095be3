"""The paper's duel protocol (section 4.3) end to end, at a small budget: a `prrd serve`, one
`duel-game attach` per task, ACQUIRE of L0 (mask [1,1]: HX vs TY and HX vs SM), L1.1 ([1,0]) and
L1.2 ([0,1]), then HX vs HX with PRR (TRANSFER_RESIDUAL), weights only (TRANSFER_WEIGHTS) and PPO
from scratch, each with the same episode budget. Writes returns.csv (method, task, episode,
return, win), config.json (the arguments), weights.csv (method, episodes, module, weight: each job's weight vector of its task
as GetJob reported it about once a second) and summary.md into --out.

    $PRR_CACHE/venv/bin/python games/duel/experiment.py --prrd target/debug/prrd --out runs/duel
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import cast

import grpc
from google.protobuf import struct_pb2

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO / "client" / "python" / "tests"))

import daemon  # noqa: E402
from daemon import Daemon  # noqa: E402
from prr_client._proto.prr.v1 import models_pb2, models_pb2_grpc, training_pb2, training_pb2_grpc  # noqa: E402

def remote(name: str) -> models_pb2.Environment:
    return models_pb2.Environment(id="remote", params={"name": name, "observation_size": "101", "actions": "19"})


class Run:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.json").write_text(json.dumps(vars(args), indent=1, sort_keys=True) + "\n")
        # The daemon serves a copy of models/ without the shipped `duel` (its tasks are not the
        # ACQUIRE's, which would then be refused), so that the run writes `duel` v1, v2, v3 anew.
        source = self.out / "models-source"
        shutil.rmtree(source, ignore_errors=True)
        shutil.copytree(daemon.MODELS, source, ignore=lambda d, names: ["duel"] if Path(d) == daemon.MODELS else [])
        self.daemon = Daemon(
            self.out / "daemon", "--max-concurrent-jobs", "1", copy_models=True, prrd=args.prrd, models=source
        )
        self.meta = (("authorization", f"Bearer {self.daemon.admin_token}"),)
        channel = grpc.insecure_channel(self.daemon.addr)
        # The generated service stubs carry no annotations (client/python/pyproject.toml).
        self.training = training_pb2_grpc.TrainingStub(channel)  # type: ignore[no-untyped-call]
        self.models = models_pb2_grpc.ModelsStub(channel)  # type: ignore[no-untyped-call]
        # (method, episodes, module index, weight) for weights.csv.
        self.weights: list[tuple[str, int, int, float]] = []

    def game(self, env: str, task: str, csv_name: str, opponent: str) -> subprocess.Popen[bytes]:
        a = self.args
        command = [
            a.game, "attach", "--addr", self.daemon.addr, "--token-file", str(self.daemon.data_dir / "admin.token"),
            "--env", env, "--task", task, "--me", "HX", "--opponent", opponent, "--instances", str(a.instances),
            "--seed", str(a.seed), "--difficulty", str(a.difficulty), "--returns-csv", str(self.out / csv_name),
        ]
        log = open(self.out / (csv_name + ".log"), "w")
        return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)

    def wait(self, method: str, job: str, games: list[subprocess.Popen[bytes]]) -> training_pb2.Job:
        start = time.monotonic()
        last_print = 0.0
        while True:
            j = cast(training_pb2.Job,
                     self.training.GetJob(training_pb2.GetJobRequest(id=job), metadata=self.meta, timeout=30))
            self.weights += [(method, j.progress.episodes, k, w) for k, w in enumerate(j.progress.weights)]
            if time.monotonic() - last_print > 10:
                last_print = time.monotonic()
                p = j.progress
                print(f"  job {job} {training_pb2.JobState.Name(j.state)} phase {p.phase}/{p.phases} "
                      f"episodes {p.episodes}/{p.total_episodes} return {p.recent_return:.2f} "
                      f"weights {[round(w, 3) for w in p.weights]} ({time.monotonic() - start:.0f} s)", flush=True)
            if j.state in (training_pb2.SUCCEEDED, training_pb2.FAILED, training_pb2.CANCELLED):
                break
            time.sleep(1)
        for g in games:
            try:
                g.wait(60)
            except subprocess.TimeoutExpired:
                g.kill()
        if j.state != training_pb2.SUCCEEDED:
            raise SystemExit(f"job {job} ended {training_pb2.JobState.Name(j.state)}: {j.error}")
        print(f"  job {job} succeeded: {j.result_model} v{j.result_version}, final return {j.final_return:.2f}, "
              f"{time.monotonic() - start:.0f} s", flush=True)
        return j

    def acquire(self) -> training_pb2.Job:
        a = self.args
        request = training_pb2.SubmitJobRequest(
            kind=training_pb2.ACQUIRE, model="duel", seed=a.seed, hyperparameters=overrides(a.hp + a.acquire_hp),
            tasks=[training_pb2.TaskSpec(name=t, environment=remote("duel-" + t[:2] + "-" + t[-2:]))
                   for t in ("hx-vs-ty", "hx-vs-sm")],
            masks=[
                training_pb2.MaskSpec(level=0, tasks=["hx-vs-ty", "hx-vs-sm"], episodes=a.l0),
                training_pb2.MaskSpec(level=1, tasks=["hx-vs-ty"], episodes=a.l11),
                training_pb2.MaskSpec(level=1, tasks=["hx-vs-sm"], episodes=a.l12),
            ],
        )
        job = self.training.SubmitJob(request, metadata=self.meta, timeout=30).id
        print(f"ACQUIRE job {job}: L0 {a.l0}, L1.1 {a.l11}, L1.2 {a.l12} episodes", flush=True)
        games = [self.game("duel-hx-ty", "hx-vs-ty", "acquire-hx-vs-ty.csv", "TY"),
                 self.game("duel-hx-sm", "hx-vs-sm", "acquire-hx-vs-sm.csv", "SM")]
        return self.wait("acquire", job, games)

    def transfer(self, method: str, kind: training_pb2.JobKind, task: str, base_version: int) -> training_pb2.Job:
        """A job on HX vs HX; the transfers build on the acquired version (`base_version`), each
        under its own task name, since a model holds a task once."""
        a = self.args
        env = f"duel-hx-hx-{method}"
        request = training_pb2.SubmitJobRequest(kind=kind, environment=remote(env), task=task,
                                                episodes=a.transfer, seed=a.seed)
        request.hyperparameters.CopyFrom(overrides(a.hp))
        if kind != training_pb2.PPO_SCRATCH:
            request.base_model = "duel"
            request.base_version = base_version
            # e.g. weight_lr_scale=10: PPO overrides for the PRR transfers only
            request.hyperparameters.CopyFrom(overrides(a.hp + a.transfer_hp))
        job = self.training.SubmitJob(request, metadata=self.meta, timeout=30).id
        print(f"{method} job {job}: {a.transfer} episodes of HX vs HX (task {task})", flush=True)
        return self.wait(method, job, [self.game(env, task, f"{method}-hx-vs-hx.csv", "HX")])


def overrides(pairs: list[str]) -> struct_pb2.Struct:
    """PPO hyperparameter overrides from NAME=VALUE pairs."""
    hp = struct_pb2.Struct()
    for pair in pairs:
        name, value = pair.split("=", 1)
        hp.update({name: float(value)})
    return hp


def returns(path: Path) -> list[tuple[float, int]]:
    with open(path) as f:
        return [(float(r["return"]), int(r["win"])) for r in csv.DictReader(f)]


def summary(run: Run, jobs: dict[str, training_pb2.Job]) -> None:
    a = run.args
    out = run.out
    n = a.window
    rows = []
    with open(out / "returns.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "task", "episode", "return", "win"])
        for name in sorted(p.name for p in out.glob("*.csv") if p.name != "returns.csv"):
            method, task = name[:-4].split("-", 1)
            for k, (ret, win) in enumerate(returns(out / name)):
                w.writerow([method, task, k, ret, win])
            rs = returns(out / name)
            first, last = rs[:n], rs[-n:]
            rows.append((method, task, len(rs), statistics.mean(r for r, _ in first),
                         statistics.mean(r for r, _ in last), statistics.mean(x for _, x in last)))
    with open(out / "weights.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "episodes", "module", "weight"])
        w.writerows(run.weights)
    lines = [
        f"# Duel: one seed ({a.seed}), opponents' difficulty {a.difficulty}, ACQUIRE overrides {a.acquire_hp}, "
        f"transfer overrides {a.transfer_hp}, budgets L0 {a.l0}, L1.1 {a.l11}, L1.2 {a.l12}, hx-vs-hx {a.transfer} episodes",
        "",
        f"Episodes as the games counted them (all instances, in the order they ended); first and last {n}.",
        "",
        f"| method | task | episodes | first {n} mean return | last {n} mean return | last {n} win rate |",
        "|---|---|---|---|---|---|",
    ]
    lines += [f"| {m} | {t} | {e} | {f:.2f} | {l:.2f} | {wr:.2f} |" for m, t, e, f, l, wr in rows]
    lines += ["", "Final weight vectors (normalised, module order):", ""]
    for method, job in jobs.items():
        model = cast(models_pb2.GetModelResponse, run.models.GetModel(
            models_pb2.GetModelRequest(name=job.result_model, version=job.result_version), timeout=30))
        for t in model.tasks:
            lines.append(f"- {method} `{job.result_model}` v{job.result_version} task `{t.name}`: "
                         f"{[round(x, 3) for x in t.normalised_weights]} over {list(model.module_order)}")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--prrd", required=True)
    p.add_argument("--game", default=str(HERE / "build" / "duel-game"))
    p.add_argument("--out", default=str(REPO / "runs" / "duel"))
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--instances", type=int, default=16)
    p.add_argument("--l0", type=int, default=2000)
    p.add_argument("--l11", type=int, default=1000)
    p.add_argument("--l12", type=int, default=1000)
    p.add_argument("--transfer", type=int, default=2000)
    p.add_argument("--window", type=int, default=200)
    p.add_argument("--difficulty", type=float, default=0.6, help="the scripted opponents' difficulty")
    p.add_argument("--hp", action="append", default=[], metavar="NAME=VALUE",
                   help="a PPO hyperparameter of every job (the method's own --*-hp come after it)")
    p.add_argument("--acquire-hp", action="append", default=[], metavar="NAME=VALUE",
                   help="a PPO hyperparameter of the ACQUIRE")
    p.add_argument("--transfer-hp", action="append", default=[], metavar="NAME=VALUE",
                   help="a PPO hyperparameter of the two transfers (not of PPO from scratch)")
    args = p.parse_args()
    run = Run(args)
    try:
        jobs = {"acquire": run.acquire()}
        base = jobs["acquire"].result_version
        jobs["prr"] = run.transfer("prr", training_pb2.TRANSFER_RESIDUAL, "hx-vs-hx", base)
        jobs["weights"] = run.transfer("weights", training_pb2.TRANSFER_WEIGHTS, "hx-vs-hx-weights-only", base)
        jobs["scratch"] = run.transfer("scratch", training_pb2.PPO_SCRATCH, "hx-vs-hx", base)
        summary(run, jobs)
    finally:
        run.daemon.stop()


if __name__ == "__main__":
    main()
