"""Starts the real `prrd serve` for the tests, the duel's tests and bench_remote.py: $PRR_PRRD
names the binary (tests), or the caller does (the bench)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
MODELS = REPO / "models"


def binary() -> str:
    """$PRR_PRRD, or a pytest skip saying how to set it."""
    import pytest  # only the tests skip; the bench names its binary

    path = os.environ.get("PRR_PRRD")
    if not path:
        pytest.skip("PRR_PRRD is not set: point it at a built prrd (e.g. target/debug/prrd) to run the daemon tests")
    if not os.access(path, os.X_OK):
        pytest.skip(f"PRR_PRRD={path} is not an executable file: build it first (cargo build -p prr-server)")
    return path


class Daemon:
    """`prrd serve` on a free loopback port (127.0.0.1:0, read from its log) with its own data
    folder under `tmp`, serving `models` (a copy of it with `copy_models`); `restart` serves again
    on the same port with the same data and models."""

    def __init__(
        self, tmp: Path, *args: str, copy_models: bool = False, prrd: str | None = None, models: Path = MODELS
    ) -> None:
        self.data_dir = tmp / "data"
        self.models = models
        if copy_models:  # jobs write new versions into the models root
            self.models = tmp / "models"
            shutil.copytree(models, self.models)
        self.binary = prrd or binary()
        self.args = args
        self.log_lines: list[str] = []
        self.addr = ""
        self._start("127.0.0.1:0")

    def _start(self, listen: str) -> None:
        command = [
            self.binary, "serve",
            "--models", str(self.models),
            "--listen", listen,
            "--metrics-listen", "off",
            "--data-dir", str(self.data_dir),
            "--log-format", "json",
            *self.args,
        ]
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        ready = threading.Event()
        addr: list[str] = []

        def read() -> None:  # also keeps the pipe from filling for the daemon's whole life
            assert self.process.stdout is not None
            for line in self.process.stdout:
                self.log_lines.append(line)
                try:
                    fields = json.loads(line).get("fields", {})
                except ValueError:
                    continue
                if fields.get("message") == "prrd serving":
                    addr.append(fields["listen"])
                    ready.set()
            ready.set()

        threading.Thread(target=read, daemon=True).start()
        if not ready.wait(60) or not addr:
            self.stop()
            raise AssertionError("prrd did not report its address within 60 s:\n" + "".join(self.log_lines[-20:]))
        self.addr = addr[0]

    @property
    def admin_token(self) -> str:
        """The admin token prrd wrote into its data folder."""
        return (self.data_dir / "admin.token").read_text().strip()

    def stop(self) -> int | None:
        """SIGTERM, then SIGKILL after 15 s; the exit status (None when it had to be killed)."""
        if self.process.poll() is not None:
            return self.process.returncode
        self.process.terminate()
        try:
            return self.process.wait(15)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(5)
            return None

    def restart(self) -> None:
        """Stops the daemon (if it runs) and serves again on the same address."""
        self.stop()
        self._start(self.addr)


def wait_until(predicate: object, timeout: float, what: str) -> None:
    """Polls `predicate()` every 50 ms; AssertionError naming `what` after `timeout` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
