"""`Policy` over three serving replicas (real `prrd serve` processes): round_robin balancing,
gRPC's retries across kill -9 of one replica under load, and a session that re-opens on another.

The replicas are told apart by what they serve: replica `a` has version 1 of the model only, `b`
and `c` also version 2, so an answer's version (the latest) says whether `a` gave it."""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from daemon import MODELS, Daemon
from prr_client import Policy, PrrError
from prr_client._grpc import open_channel

MODEL = "fetch-the-key"
OBS = [0.1, 0.1, 0, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]


@pytest.fixture()
def replicas(tmp_path: Path) -> Iterator[list[Daemon]]:
    only_v1 = tmp_path / "models-v1"
    shutil.copytree(MODELS, only_v1)
    shutil.rmtree(only_v1 / MODEL / "2")
    started: list[Daemon] = []
    try:
        for name, models in (("a", only_v1), ("b", MODELS), ("c", MODELS)):
            (tmp_path / name).mkdir()
            started.append(Daemon(tmp_path / name, models=models))
        yield started
    finally:
        for d in started:
            d.stop()


def _addresses(replicas: list[Daemon]) -> str:
    return ",".join(d.addr for d in replicas)


def test_unary_load_survives_kill_9_of_a_replica_with_no_failed_call(
    replicas: list[Daemon], capsys: pytest.CaptureFixture[str]
) -> None:
    policy = Policy(_addresses(replicas))
    before_kill, total = 300, 900
    lock = threading.Lock()
    calls: list[tuple[float, int, bool]] = []  # (latency s, version, started within 1 s of the kill)
    failures: list[str] = []
    killed_at: list[float] = []
    stop = threading.Event()

    def caller() -> None:
        while not stop.is_set():
            started = time.monotonic()
            near = bool(killed_at) and started - killed_at[0] < 1.0
            try:
                r = policy.act(MODEL, "key1", OBS)
            except PrrError as e:
                with lock:
                    failures.append(str(e))
                continue
            with lock:
                calls.append((time.monotonic() - started, r.version, near))

    threads = [threading.Thread(target=caller) for _ in range(3)]
    for t in threads:
        t.start()
    try:
        while len(calls) < before_kill and not failures:
            time.sleep(0.005)
        with lock:
            versions_before = {v for _, v, _ in calls}
        replicas[0].process.kill()
        replicas[0].process.wait(10)
        killed_at.append(time.monotonic())
        at_kill = len(calls)
        while len(calls) < max(total, at_kill + 300) and not failures:
            time.sleep(0.005)
    finally:
        stop.set()
        for t in threads:
            t.join(30)
        policy.close()
    assert not failures, f"{len(failures)} calls failed, e.g. {failures[0]}"
    # Before the kill both kinds of replica answered; after it, only b and c.
    assert versions_before == {1, 2}, versions_before
    after = [v for _, v, _ in calls[at_kill + 50 :]]
    assert after and set(after) == {2}, set(after)
    near = sorted(latency for latency, _, n in calls if n)
    every = sorted(latency for latency, _, _ in calls)
    with capsys.disabled():
        print(
            f"\nfailover (Python): {len(calls)} GetAction calls over 3 replicas (3 threads), kill -9 of one after "
            f"{at_kill}: 0 failed (gRPC's retries are not visible to the caller); p99 {np.quantile(every, 0.99) * 1e3:.1f} ms "
            f"overall, {len(near)} calls in the second after the kill: p99 "
            f"{(np.quantile(near, 0.99) if near else 0) * 1e3:.1f} ms"
        )


def test_a_session_reopens_on_another_replica_when_its_own_is_killed(replicas: list[Daemon]) -> None:
    with Policy(_addresses(replicas)) as policy:
        # round_robin puts successive streams on successive READY replicas; until every
        # subchannel has connected it may skip `a`, so open streams until one is on `a`.
        sessions = []
        for _ in range(30):
            sessions.append(policy.session(MODEL, "key1", greedy=True))
            if sessions[-1].act(OBS).version == 1:
                break
        assert sessions[-1].act(OBS).version == 1, f"none of {len(sessions)} sessions landed on replica a"
        session = sessions[-1]
        replicas[0].process.kill()
        replicas[0].process.wait(10)
        versions = [session.act(OBS).version for _ in range(50)]
        assert set(versions) == {2}, versions
        assert policy.stream_reopens >= 1
        for s in sessions:
            s.close()


def test_address_lists_are_checked() -> None:
    for bad in ("127.0.0.1:1,,127.0.0.1:2", "127.0.0.1:1,127.0.0.1:1", "http://127.0.0.1:1,https://127.0.0.1:2"):
        with pytest.raises(PrrError):
            open_channel(bad)
    open_channel("http://localhost:1, localhost:2").close()
    open_channel("dns:///localhost:1").close()
