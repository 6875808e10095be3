"""Starts the real `prrd serve` for the tests: $PRR_PRRD names the binary."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]
MODELS = REPO / "models"


def binary() -> str:
    """$PRR_PRRD, or a skip saying how to set it."""
    path = os.environ.get("PRR_PRRD")
    if not path:
        pytest.skip("PRR_PRRD is not set: point it at a built prrd (e.g. target/debug/prrd) to run the daemon tests")
    if not os.access(path, os.X_OK):
        pytest.skip(f"PRR_PRRD={path} is not an executable file: build it first (cargo build -p prr-server)")
    return path


class Daemon:
    """`prrd serve` on 127.0.0.1:0 with its own data folder; the port read from its log."""

    def __init__(self, tmp: Path, *args: str, copy_models: bool = False) -> None:
        self.data_dir = tmp / "data"
        self.models = MODELS
        if copy_models:  # jobs write new versions into the models root
            self.models = tmp / "models"
            shutil.copytree(MODELS, self.models)
        self.log_lines: list[str] = []
        self.binary = binary()
        command = [
            self.binary, "serve",
            "--models", str(self.models),
            "--listen", "127.0.0.1:0",
            "--metrics-listen", "off",
            "--data-dir", str(self.data_dir),
            "--log-format", "json",
            *args,
        ]
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.addr = ""
        ready = threading.Event()

        def read() -> None:
            assert self.process.stdout is not None
            for line in self.process.stdout:
                self.log_lines.append(line)
                try:
                    fields = json.loads(line).get("fields", {})
                except ValueError:
                    continue
                if fields.get("message") == "prrd serving":
                    self.addr = fields["listen"]
                    ready.set()
            ready.set()

        threading.Thread(target=read, daemon=True).start()
        if not ready.wait(60) or not self.addr:
            self.stop()
            raise AssertionError("prrd did not report its address within 60 s:\n" + "".join(self.log_lines[-20:]))

    @property
    def admin_token(self) -> str:
        """The admin token prrd wrote into its data folder."""
        return (self.data_dir / "admin.token").read_text().strip()

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after 15 s."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)


def wait_until(predicate: object, timeout: float, what: str) -> None:
    """Polls `predicate()` every 50 ms; AssertionError naming `what` after `timeout` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
