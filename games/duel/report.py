"""The duel experiment's report over seeds: reads the runs of games/duel/experiment.py (one
folder per seed, each with returns.csv, weights.csv and config.json), and writes into --out
duel-results.md (the tables, mean ± standard deviation over seeds), duel-results.csv (one line per
seed, method and task), duel-curves.csv, duel-acquire-curves.csv and duel-weights.csv (the points
of the charts, as `prrd plot` reads them) and the PNGs duel-hx-vs-hx.png, duel-acquire.png and
duel-weights.png (drawn by `prrd plot`, the engine's plot module).

    $PRR_CACHE/venv/bin/python games/duel/report.py --prrd target/debug/prrd --out docs/results runs/duel/seed-*
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
from collections import defaultdict
from pathlib import Path

# (method, task) of the HX vs HX comparison, in report order, with the names the report gives them.
TRANSFERS = [("prr", "prr (residual)"), ("weights", "prr-weights-only"), ("scratch", "ppo-scratch")]
ACQUIRED = ["hx-vs-ty", "hx-vs-sm"]
MODULES = ["L0", "L1.1", "L1.2", "L1.3"]

Curve = list[tuple[float, int]]  # (return, win) per episode, in the order the episodes ended


def mean_sd(values: list[float]) -> tuple[float, float]:
    return statistics.mean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def fmt(values: list[float], digits: int = 2) -> str:
    m, s = mean_sd(values)
    return f"{m:.{digits}f} ± {s:.{digits}f}"


class Seed:
    """One seed's run: its episodes per (method, task) and its weight vectors over time."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.config: dict[str, object] = json.loads((folder / "config.json").read_text())
        self.curves: dict[tuple[str, str], Curve] = defaultdict(list)
        with open(folder / "returns.csv") as f:
            for r in csv.DictReader(f):
                self.curves[(r["method"], r["task"])].append((float(r["return"]), int(r["win"])))
        # method -> episodes -> weights by module index
        self.weights: dict[str, dict[int, dict[int, float]]] = defaultdict(lambda: defaultdict(dict))
        with open(folder / "weights.csv") as f:
            for r in csv.DictReader(f):
                self.weights[r["method"]][int(r["episodes"])][int(r["module"])] = float(r["weight"])

    def curve(self, method: str, task: str) -> Curve:
        c = self.curves.get((method, task))
        if not c:
            raise SystemExit(f"{self.folder}: no episodes of {method} on {task} in returns.csv")
        return c


def binned(curves: list[Curve], width: int) -> list[tuple[float, list[float]]]:
    """(bin centre, each seed's mean return in the bin) for the bins every seed filled."""
    n = min(len(c) for c in curves) // width
    return [((k + 0.5) * width, [statistics.mean(r for r, _ in c[k * width:(k + 1) * width]) for c in curves])
            for k in range(n)]


def first_reaching(curve: Curve, level: float, window: int) -> int | None:
    """The first episode count after which the mean return of the last `window` episodes is at
    least `level`, or None."""
    total = sum(r for r, _ in curve[:window])
    if len(curve) >= window and total / window >= level:
        return window
    for k in range(window, len(curve)):
        total += curve[k][0] - curve[k - window][0]
        if total / window >= level:
            return k + 1
    return None


def weights_at(points: dict[int, dict[int, float]], episodes: float) -> dict[int, float]:
    """The weight vector last reported at or before `episodes` (the first one before any)."""
    keys = sorted(points)
    best = keys[0]
    for k in keys:
        if k <= episodes:
            best = k
    return points[best]


def write_points(path: Path, rows: list[tuple[str, float, float, float]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["series", "x", "mean", "spread"])
        w.writerows((s, f"{x:g}", f"{m:.4f}", f"{sd:.4f}") for s, x, m, sd in rows)


def plot(prrd: str, points: Path, title: str, y_label: str, x_label: str = "episodes") -> None:
    png = points.with_suffix(".png")
    subprocess.run([prrd, "plot", "--csv", str(points), "--out", str(png), "--title", title,
                    "--x-label", x_label, "--y-label", y_label], check=True, stdout=subprocess.DEVNULL)


def curve_rows(seeds: list[Seed], series: list[tuple[str, str, str]], width: int) -> list[tuple[str, float, float, float]]:
    rows = []
    for method, task, name in series:
        for x, values in binned([s.curve(method, task) for s in seeds], width):
            rows.append((name, x, *mean_sd(values)))
    return rows


def weight_rows(seeds: list[Seed], budget: int, step: int) -> list[tuple[str, float, float, float]]:
    """Each transfer's weight of each module over its episodes; a module whose mean weight stays
    below 0.005 throughout is left out of the chart (the report's text gives every final one)."""
    rows = []
    for method, label in (("prr", "prr"), ("weights", "weights-only")):
        for k, module in enumerate(MODULES):
            line = []
            for x in range(0, budget + 1, step):
                values = [weights_at(s.weights[method], x).get(k, 0.0) for s in seeds]
                line.append((f"{label} {module}", float(x), *mean_sd(values)))
            if max(m for _, _, m, _ in line) >= 0.005:
                rows += line
    return rows


def tables(seeds: list[Seed], window: int, width: int, level: float) -> list[str]:
    """The report's three tables; `width` episodes per row of the last."""
    n = len(seeds)
    lines = [f"| method on HX vs HX | first {window} episodes | last {window} episodes | last {window} win rate "
             f"| episodes until the {window}-episode mean reaches {level:g} |", "|---|---|---|---|---|"]
    for method, name in TRANSFERS:
        cs = [s.curve(method, "hx-vs-hx") for s in seeds]
        reach = [first_reaching(c, level, window) for c in cs]
        reached = [r for r in reach if r is not None]
        reach_text = (f"{fmt([float(r) for r in reached], 0)} ({len(reached)} of {n} seeds)" if reached
                      else f"not reached (0 of {n})")
        lines.append(f"| {name} | {fmt([statistics.mean(r for r, _ in c[:window]) for c in cs])} "
                     f"| {fmt([statistics.mean(r for r, _ in c[-window:]) for c in cs])} "
                     f"| {fmt([statistics.mean(w for _, w in c[-window:]) for c in cs])} | {reach_text} |")
    lines += ["", f"The ACQUIRE (both tasks' episodes over the L0 phase and their level-1 phase):", "",
              f"| task | episodes | first {window} episodes | last {window} episodes | last {window} win rate |",
              "|---|---|---|---|---|"]
    for task in ACQUIRED:
        cs = [s.curve("acquire", task) for s in seeds]
        lines.append(f"| {task} | {fmt([float(len(c)) for c in cs], 0)} "
                     f"| {fmt([statistics.mean(r for r, _ in c[:window]) for c in cs])} "
                     f"| {fmt([statistics.mean(r for r, _ in c[-window:]) for c in cs])} "
                     f"| {fmt([statistics.mean(w for _, w in c[-window:]) for c in cs])} |")
    bins = {name: binned([s.curve(m, "hx-vs-hx") for s in seeds], width) for m, name in TRANSFERS}
    count = min(len(b) for b in bins.values())
    lines += ["", f"Mean return on HX vs HX per {width} episodes (mean ± standard deviation over seeds):", "",
              "| episodes | " + " | ".join(name for _, name in TRANSFERS) + " |",
              "|---|" + "---|" * len(TRANSFERS)]
    for k in range(count):
        lines.append(f"| {k * width + 1}-{(k + 1) * width} | " +
                     " | ".join(fmt(bins[name][k][1]) for _, name in TRANSFERS) + " |")
    return lines


def final_weights(seeds: list[Seed]) -> list[str]:
    lines = []
    for method, label in (("prr", "prr (residual)"), ("weights", "prr-weights-only")):
        finals = [s.weights[method][max(s.weights[method])] for s in seeds]
        parts = [f"{module} {fmt([f.get(k, 0.0) for f in finals])}" for k, module in enumerate(MODULES)]
        lines.append(f"- {label}: " + ", ".join(parts))
    return lines


def per_seed_csv(path: Path, seeds: list[Seed], window: int) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seed", "method", "task", "episodes", f"first_{window}_return", f"last_{window}_return",
                    f"last_{window}_win_rate"])
        for s in seeds:
            for (method, task), c in sorted(s.curves.items()):
                w.writerow([s.config["seed"], method, task, len(c),
                            f"{statistics.mean(r for r, _ in c[:window]):.4f}",
                            f"{statistics.mean(r for r, _ in c[-window:]):.4f}",
                            f"{statistics.mean(x for _, x in c[-window:]):.4f}"])


def main() -> None:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("runs", nargs="+", help="the seeds' --out folders of experiment.py")
    p.add_argument("--prrd", required=True, help="a prrd binary (for `prrd plot`)")
    p.add_argument("--out", default="docs/results")
    p.add_argument("--window", type=int, default=200)
    p.add_argument("--bin", type=int, default=100, help="episodes per point of the learning curves")
    p.add_argument("--table-bin", type=int, default=500, help="episodes per row of the curves' table")
    p.add_argument("--level", type=float, default=5.0, help="the return level the episodes-until column uses")
    args = p.parse_args()
    seeds = [Seed(Path(r)) for r in args.runs]
    settings = {k: v for k, v in seeds[0].config.items() if k not in ("seed", "out", "prrd", "game")}
    for s in seeds[1:]:
        if {k: v for k, v in s.config.items() if k not in ("seed", "out", "prrd", "game")} != settings:
            raise SystemExit(f"{s.folder}: its settings differ from {seeds[0].folder}'s")
    out = Path(args.out)
    transfer = int(str(settings["transfer"]))
    series = [(m, "hx-vs-hx", name) for m, name in TRANSFERS]
    write_points(out / "duel-hx-vs-hx.csv", curve_rows(seeds, series, args.bin))
    write_points(out / "duel-acquire.csv", curve_rows(seeds, [("acquire", t, t) for t in ACQUIRED], args.bin))
    write_points(out / "duel-weights.csv", weight_rows(seeds, transfer, max(1, transfer // 40)))
    n = len(seeds)
    plot(args.prrd, out / "duel-hx-vs-hx.csv", f"Duel, HX vs HX: mean return per {args.bin} episodes ({n} seeds, ± sd)",
         "episode return")
    plot(args.prrd, out / "duel-acquire.csv", f"Duel, ACQUIRE: mean return per {args.bin} episodes ({n} seeds, ± sd)",
         "episode return")
    plot(args.prrd, out / "duel-weights.csv", f"Duel, HX vs HX: normalised weight of each module ({n} seeds, ± sd)",
         "weight")
    per_seed_csv(out / "duel-results.csv", seeds, args.window)
    lines = [f"# Duel: {n} seeds ({', '.join(str(s.config['seed']) for s in seeds)})", "",
             "Settings: " + ", ".join(f"{k} {v}" for k, v in sorted(settings.items())), "",
             "Episodes as the games counted them (all instances, in the order they ended), sampled actions; "
             "mean ± standard deviation over seeds.", ""]
    lines += tables(seeds, args.window, args.table_bin, args.level)
    lines += ["", "Final normalised weight vectors of task `hx-vs-hx` (GetJob's progress at the job's end):", ""]
    lines += final_weights(seeds)
    lines += ["", "![HX vs HX](duel-hx-vs-hx.png)", "", "![ACQUIRE](duel-acquire.png)", "",
              "![weights](duel-weights.png)", ""]
    (out / "duel-results.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
