"""Ships one seed's PRR stack of games/duel/experiment.py as models/duel/<version>: the version
its TRANSFER_RESIDUAL job wrote (tasks hx-vs-ty, hx-vs-sm, hx-vs-hx), copied with the manifest's
version set to the new folder's and a note of where it came from. Refuses to overwrite a version.

    $PRR_CACHE/venv/bin/python games/duel/ship.py runs/duel/seed-3 --models models --version 1
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import tempfile
from pathlib import Path

TASKS = {"hx-vs-ty", "hx-vs-sm", "hx-vs-hx"}


def prr_version(run: Path) -> Path:
    """The folder of the PRR job's model: `duel`'s version whose tasks are exactly TASKS (the
    weights-only transfer adds `hx-vs-hx-weights-only`, the ACQUIRE lacks `hx-vs-hx`)."""
    root = run / "daemon" / "models" / "duel"
    found = []
    for folder in sorted(p for p in root.iterdir() if p.name.isdigit()):
        tasks = {t["name"] for t in json.loads((folder / "prr.json").read_text())["tasks"]}
        if tasks == TASKS:
            found.append(folder)
    if len(found) != 1:
        raise SystemExit(f"{root}: expected one version with tasks {sorted(TASKS)}, found {[p.name for p in found]}")
    return found[0]


def last_returns(run: Path, method: str, window: int) -> float:
    with open(run / "returns.csv") as f:
        rs = [float(r["return"]) for r in csv.DictReader(f) if r["method"] == method and r["task"] == "hx-vs-hx"]
    return sum(rs[-window:]) / len(rs[-window:])


def main() -> None:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("run", help="a seed's --out folder of experiment.py")
    p.add_argument("--models", default="models")
    p.add_argument("--version", type=int, default=1)
    args = p.parse_args()
    run = Path(args.run)
    source = prr_version(run)
    target = Path(args.models) / "duel" / str(args.version)
    if target.exists():
        raise SystemExit(f"{target} exists: ship another --version or remove it first")
    config = json.loads((run / "config.json").read_text())
    manifest = json.loads((source / "prr.json").read_text())
    manifest["version"] = args.version
    prov = manifest["provenance"]
    prov["notes"] = (f"{prov.get('notes', '')}; shipped from games/duel/experiment.py seed {config['seed']} "
                     f"(duel v{source.name} of that run; last 200 HX vs HX episodes' mean return "
                     f"{last_returns(run, 'prr', 200):.2f})")
    target.parent.mkdir(parents=True, exist_ok=True)
    # Into a temporary sibling, then one rename: a version folder is complete or absent.
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{args.version}-", dir=target.parent))
    tmp.chmod(0o755)  # mkdtemp makes it 0700
    for f in source.iterdir():
        if f.is_file() and f.name != "prr.json":
            shutil.copyfile(f, tmp / f.name)
    (tmp / "prr.json").write_text(json.dumps(manifest, indent=2) + "\n")
    for f in tmp.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())
    os.rename(tmp, target)
    print(f"shipped {source} as {target}: {manifest['provenance']['notes']}")


if __name__ == "__main__":
    main()
