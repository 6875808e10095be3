#!/usr/bin/env python3
"""Runs the README's tour, so that it cannot drift from the code.

The blocks the tour marks with `<!-- tour: serve -->` (one) and `<!-- tour -->` (the others,
```sh or ```python) are taken from README.md in order. The serve block runs in the background,
the others one after another in bash (`python` blocks in the venv's Python), each of which must
exit 0; a few outputs are checked (an action came back, the transfer SUCCEEDED, the game
attached and the duel played episodes).

The tour's reader types `prrd`, `prrctl`, `grpcurl`, `python` and `duel-game`: shims for the
binaries given come first in PATH. It runs in a temporary folder holding a copy of the shipped
`models/`, with a temporary HOME (so the daemon's default data folder and admin token,
`~/.local/state/prrd`, are fresh), on a free loopback port: `127.0.0.1:50051` in the blocks is
replaced by it, and `PRRD_LISTEN`, `PRRCTL_ADDR` name it. Standard library only.

    python3 scripts/tour-test.py --prrd BIN --prrctl BIN --grpcurl BIN --python BIN --duel-game BIN
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
DEFAULT_ADDR = "127.0.0.1:50051"
MARK = re.compile(r"^<!--\s*tour(?::\s*(serve))?\s*-->\s*$")
FENCE = re.compile(r"^```(\w*)\s*$")
BLOCK_SECONDS = 120
# What a block's output must show, for the blocks whose code holds the key.
CHECKS = [
    ("prr.v1.Policy/GetAction", r'"action"', "grpcurl's GetAction answered an action"),
    ("prrctl act --model fetch-the-key --task key1", r"action \d+  log_prob", "prrctl act printed an action"),
    ("from prr_client import Policy", r"action \d+ version \d+", "the Python client got an action"),
    ("jobs submit transfer", r"job \d+: succeeded", "the transfer job succeeded"),
    ("prr_client attach", r'"episodes": [1-9]', "the Gymnasium game played episodes of the job"),
    ("duel-game play", r"episodes [1-9]", "the duel played matches to their end"),
]


@dataclass
class Block:
    """A marked code block of the README."""

    line: int
    lang: str
    code: str
    serve: bool


def blocks(text: str) -> list[Block]:
    """The marked blocks, in order: a marker line, then (after blank lines) a fenced block."""
    lines = text.splitlines()
    found: list[Block] = []
    i = 0
    while i < len(lines):
        m = MARK.match(lines[i])
        i += 1
        if not m:
            continue
        while i < len(lines) and not lines[i].strip():
            i += 1
        f = FENCE.match(lines[i]) if i < len(lines) else None
        if not f or f.group(1) not in ("sh", "python"):
            sys.exit(f"README.md:{i + 1}: a tour marker must be followed by a ```sh or ```python block")
        start = i + 1
        end = start
        while end < len(lines) and not lines[end].startswith("```"):
            end += 1
        found.append(Block(start + 1, f.group(1), "\n".join(lines[start:end]) + "\n", m.group(1) == "serve"))
        i = end + 1
    return found


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def shims(bin_dir: Path, tools: dict[str, str]) -> None:
    """A script per command of the tour that runs the binary given."""
    bin_dir.mkdir()
    for name, target in tools.items():
        # Not resolved: a venv's python is a symlink that must keep its own path.
        path = Path(os.path.abspath(shutil.which(target) or target))
        if not os.access(path, os.X_OK):
            sys.exit(f"tour-test: --{name} {target} is not an executable file")
        shim = bin_dir / name
        shim.write_text(f'#!/bin/sh\nexec "{path}" "$@"\n')
        shim.chmod(0o755)


def environment(tmp: Path, addr: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PRRD_", "PRRCTL_", "XDG_")) and k != "PRR_TOKEN"}
    home = tmp / "home"
    home.mkdir()
    env.update(
        HOME=str(home),
        PATH=f"{tmp / 'bin'}{os.pathsep}{env.get('PATH', '')}",
        PRRD_LISTEN=addr,
        PRRD_METRICS_LISTEN="off",
        PRRCTL_ADDR=addr,
        PYTHONUNBUFFERED="1",
    )
    return env


def command(block: Block) -> list[str]:
    if block.lang == "python":
        return ["python", "-c", block.code]
    return ["bash", "-euo", "pipefail", "-c", block.code]


def wait_healthy(serve: subprocess.Popen[bytes], env: dict[str, str], cwd: Path, log: Path) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if serve.poll() is not None:
            sys.exit(f"tour-test: the serve block exited with {serve.returncode}:\n{log.read_text()}")
        probe = subprocess.run(["prrctl", "health"], env=env, cwd=cwd, capture_output=True)
        if probe.returncode == 0:
            return
        time.sleep(0.3)
    sys.exit(f"tour-test: the daemon was not healthy within 60 s:\n{log.read_text()}")


def stop(serve: subprocess.Popen[bytes]) -> None:
    if serve.poll() is None:
        os.killpg(serve.pid, signal.SIGTERM)
        try:
            serve.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(serve.pid, signal.SIGKILL)
            serve.wait()


def run(tools: dict[str, str]) -> int:
    tour = blocks(README.read_text(encoding="utf-8"))
    serve_blocks = [b for b in tour if b.serve]
    steps = [b for b in tour if not b.serve]
    if len(serve_blocks) != 1 or not steps:
        sys.exit(f"tour-test: README.md needs one `<!-- tour: serve -->` block and tour blocks, found {len(serve_blocks)} and {len(steps)}")
    for key, _, what in CHECKS:
        if not any(key in b.code for b in steps):
            sys.exit(f"tour-test: no tour block holds `{key}` ({what})")
    addr = f"127.0.0.1:{free_port()}"
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="prr-tour-") as name:
        tmp = Path(name)
        shims(tmp / "bin", tools)
        env = environment(tmp, addr)
        work = tmp / "work"
        work.mkdir()
        shutil.copytree(REPO / "models", work / "models")
        log = tmp / "serve.log"
        serve_block = serve_blocks[0]
        serve_block.code = serve_block.code.replace(DEFAULT_ADDR, addr)
        with log.open("wb") as out:
            serve = subprocess.Popen(command(serve_block), env=env, cwd=work, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            wait_healthy(serve, env, work, log)
            print(f"tour-test: README.md:{serve_block.line}: serving on {addr}")
            for b in steps:
                b.code = b.code.replace(DEFAULT_ADDR, addr)
                t0 = time.monotonic()
                try:
                    done = subprocess.run(command(b), env=env, cwd=work, capture_output=True, text=True, timeout=BLOCK_SECONDS)
                except subprocess.TimeoutExpired:
                    sys.exit(f"tour-test: README.md:{b.line}: the block did not end within {BLOCK_SECONDS} s")
                output = done.stdout + done.stderr
                print(f"tour-test: README.md:{b.line}: exit {done.returncode} in {time.monotonic() - t0:.1f} s")
                print("".join(f"    {line}\n" for line in output.splitlines()[-12:]), end="")
                if done.returncode != 0:
                    sys.exit(f"tour-test: README.md:{b.line}: the block exited with {done.returncode}\n{output}")
                for key, pattern, what in CHECKS:
                    if key in b.code and not re.search(pattern, output):
                        sys.exit(f"tour-test: README.md:{b.line}: expected {what} (/{pattern}/ in its output)")
        finally:
            stop(serve)
    print(f"tour-test: {len(steps)} tour blocks ran against the shipped models in {time.monotonic() - started:.0f} s")
    return 0


def main() -> int:
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    cache = Path(os.environ.get("PRR_CACHE", Path.home() / ".cache" / "prr"))
    duel = Path(os.environ.get("DUEL_BUILD_DIR", REPO / "games" / "duel" / "build"))
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--prrd", default=str(target / "debug" / "prrd"))
    p.add_argument("--prrctl", default=str(target / "debug" / "prrctl"))
    p.add_argument("--grpcurl", default=os.environ.get("PRR_GRPCURL", "grpcurl"))
    p.add_argument("--python", default=str(cache / "venv" / "bin" / "python"))
    p.add_argument("--duel-game", default=str(duel / "duel-game"))
    a = p.parse_args()
    return run({"prrd": a.prrd, "prrctl": a.prrctl, "grpcurl": a.grpcurl, "python": a.python, "duel-game": a.duel_game})


if __name__ == "__main__":
    sys.exit(main())
