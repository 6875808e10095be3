"""duel-game against a real `prrd serve`: attach trains a job whose version is served, a game
killed mid-job is replaced and the job finishes, and `play` keeps its 60 frames/s while the
daemon is paused (misses counted, no freeze).

Run by games/duel/run-tests.sh: $DUEL_GAME is the game binary, $PRR_PRRD the daemon.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import pytest

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO / "client" / "python" / "tests"))

from daemon import Daemon, wait_until  # noqa: E402
from prr_client._proto.prr.v1 import models_pb2, models_pb2_grpc, training_pb2, training_pb2_grpc  # noqa: E402

GAME = os.environ.get("DUEL_GAME", str(REPO / "games" / "duel" / "build" / "duel-game"))


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    assert os.access(GAME, os.X_OK), f"DUEL_GAME={GAME} is not an executable: build games/duel first"
    d = Daemon(tmp_path_factory.mktemp("prrd-duel"), "--max-concurrent-jobs", "1", copy_models=True)
    try:
        yield d
    finally:
        d.stop()


def _meta(d: Daemon) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Bearer {d.admin_token}"),)


def _training(d: Daemon) -> training_pb2_grpc.TrainingStub:
    return training_pb2_grpc.TrainingStub(grpc.insecure_channel(d.addr))


def _submit(d: Daemon, name: str, task: str, episodes: int) -> str:
    request = training_pb2.SubmitJobRequest(
        kind=training_pb2.PPO_SCRATCH,
        environment=models_pb2.Environment(
            id="remote", params={"name": name, "observation_size": "101", "actions": "19"}
        ),
        task=task,
        episodes=episodes,
        seed=1,
    )
    return str(_training(d).SubmitJob(request, metadata=_meta(d), timeout=30).id)


def _job(d: Daemon, job: str) -> training_pb2.Job:
    return _training(d).GetJob(training_pb2.GetJobRequest(id=job), metadata=_meta(d), timeout=30)


def _game(d: Daemon, *args: str) -> subprocess.Popen[str]:
    token = d.data_dir / "admin.token"
    return subprocess.Popen(
        [GAME, "attach", "--addr", d.addr, "--token-file", str(token), *args],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


def _running(d: Daemon, job: str) -> None:
    wait_until(lambda: _job(d, job).state == training_pb2.RUNNING, 60, f"job {job} to run")


@pytest.fixture(scope="module")
def trained(daemon: Daemon) -> tuple[str, int]:
    """A short PPO_SCRATCH job on remote:duel-hx-ty fed by one duel-game of 8 matches."""
    d = daemon
    job = _submit(d, "duel-hx-ty", "hx-vs-ty", 150)
    _running(d, job)
    game = _game(d, "--env", "duel-hx-ty", "--me", "HX", "--opponent", "TY", "--instances", "8",
                 "--episode-seconds", "8")
    out, _ = game.communicate(timeout=240)
    assert game.returncode == 0, f"duel-game attach exited {game.returncode}:\n{out}"
    assert f"detached: job {job} succeeded" in out, out
    last = _job(d, job)
    assert last.state == training_pb2.SUCCEEDED, f"{training_pb2.JobState.Name(last.state)}: {last.error}"
    assert last.progress.episodes == 150 and last.progress.steps > 150 * 20
    assert last.result_model == "hx-vs-ty-scratch" and last.result_version >= 1
    model = models_pb2_grpc.ModelsStub(grpc.insecure_channel(d.addr)).GetModel(
        models_pb2.GetModelRequest(name=last.result_model, version=last.result_version), timeout=30
    )
    assert model.observation_size == 101
    assert [t.name for t in model.tasks] == ["hx-vs-ty"]
    return last.result_model, last.result_version


def test_attach_trains_and_its_version_is_served(trained: tuple[str, int]) -> None:
    assert trained[1] >= 1


def test_a_game_killed_mid_job_is_replaced_and_the_job_finishes(daemon: Daemon) -> None:
    d = daemon
    episodes = 240
    job = _submit(d, "duel-hx-sm", "hx-vs-sm", episodes)
    _running(d, job)
    first = _game(d, "--env", "duel-hx-sm", "--me", "HX", "--opponent", "SM", "--instances", "8",
                  "--episode-seconds", "8")
    try:
        wait_until(lambda: _job(d, job).progress.episodes >= 40, 120, "40 episodes from the first game")
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(10)
    cut = _job(d, job).progress.episodes
    assert cut < episodes, "the first game fed the whole job before it was killed"
    wait_until(lambda: _job(d, job).progress.attached_instances == 0, 30, "the killed game to be dropped")
    second = _game(d, "--job", job, "--me", "HX", "--opponent", "SM", "--instances", "8",
                   "--episode-seconds", "8")
    out, _ = second.communicate(timeout=240)
    assert second.returncode == 0, f"the second game exited {second.returncode}:\n{out}"
    assert f"detached: job {job} succeeded" in out and "connections 1," in out, out
    last = _job(d, job)
    assert last.state == training_pb2.SUCCEEDED, f"{training_pb2.JobState.Name(last.state)}: {last.error}"
    assert last.progress.episodes == episodes


def _play(d: Daemon, model: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [GAME, "play", "--addr", d.addr, "--model", model, "--task", "hx-vs-ty", "--opponent", "TY",
         "--json", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def test_play_counts_decisions_and_misses_and_never_freezes(daemon: Daemon, trained: tuple[str, int]) -> None:
    d = daemon
    matches, seconds, hz = 4, 4, 15
    game = _play(d, trained[0], "--matches", str(matches), "--seconds", str(seconds), "--decision-hz", str(hz),
                 "--episode-seconds", "1.5")
    # Pause the daemon for 0.6 s in the middle: no answer can come, the game must go on.
    def pause() -> None:
        time.sleep(1.5)
        d.process.send_signal(signal.SIGSTOP)
        time.sleep(0.6)
        d.process.send_signal(signal.SIGCONT)

    pauser = threading.Thread(target=pause)
    started = time.monotonic()
    pauser.start()
    try:
        out, err = game.communicate(timeout=60)
    finally:
        pauser.join()
        d.process.send_signal(signal.SIGCONT)
    took = time.monotonic() - started
    assert game.returncode == 0, f"play exited {game.returncode}: {err}"
    r = json.loads(out.strip().splitlines()[-1])
    print(r)
    frames = seconds * 60
    assert r["frames"] == frames and r["seconds"] < seconds + 0.5 and took < seconds + 8, r
    assert r["decisions"] == matches * frames // (60 // hz), r
    judged = r["on_time"] + r["misses"] + r["skipped"]
    assert r["decisions"] - matches <= judged <= r["decisions"], r
    # Each match's request in flight at the pause is missed, later decisions wait for it.
    assert r["misses"] >= matches and r["skipped"] >= matches * 4, r
    assert r["latency_max_ms"] >= 400, r
    assert r["answers"] >= r["decisions"] // 2 and r["stream_errors"] == 0, r
    assert r["episodes"] >= matches and 0 <= r["wins"] <= r["episodes"], r


def test_play_without_a_pause_answers_within_the_frame(daemon: Daemon, trained: tuple[str, int]) -> None:
    game = _play(daemon, trained[0], "--matches", "2", "--seconds", "2", "--greedy")
    out, err = game.communicate(timeout=60)
    assert game.returncode == 0, err
    r = json.loads(out.strip().splitlines()[-1])
    print(r)
    assert r["decisions"] == 2 * 120 // 4 and r["answers"] >= r["decisions"] - 2, r
    assert r["misses"] + r["skipped"] <= r["decisions"] // 10, r


def test_play_names_an_unknown_model(daemon: Daemon) -> None:
    game = _play(daemon, "no-such-model", "--matches", "1", "--seconds", "0.5")
    _, err = game.communicate(timeout=60)
    assert game.returncode == 1 and "NOT_FOUND" in err, err


def test_attach_refusals_name_the_status(daemon: Daemon, tmp_path: Path) -> None:
    unknown = _game(daemon, "--job", "999999", "--me", "HX", "--opponent", "TY", "--instances", "2")
    out, _ = unknown.communicate(timeout=60)
    assert unknown.returncode == 1 and "NOT_FOUND" in out, out
    wrong = tmp_path / "wrong.token"
    wrong.write_text("not-the-token\n")
    wrong.chmod(0o600)
    game = subprocess.run(
        [GAME, "attach", "--addr", daemon.addr, "--token-file", str(wrong), "--env", "duel-nobody", "--me", "HX",
         "--opponent", "TY"],
        capture_output=True, text=True, timeout=60,
    )
    assert game.returncode == 1 and "UNAUTHENTICATED" in game.stderr, game.stderr
    usage = subprocess.run([GAME, "attach", "--addr", daemon.addr, "--me", "HX"], capture_output=True, text=True)
    assert usage.returncode == 64 and "--token-file is required" in usage.stderr, usage.stderr


def test_the_game_reconnects_after_a_daemon_restart(tmp_path: Path) -> None:
    # A daemon of its own, restarted on the same port with the same data and models.
    d = Daemon(tmp_path, "--job-checkpoint-secs", "1", copy_models=True)
    game: subprocess.Popen[str] | None = None
    try:
        job = _submit(d, "duel-restart", "hx-vs-hx", 200)
        _running(d, job)
        game = _game(d, "--env", "duel-restart", "--me", "HX", "--opponent", "HX", "--instances", "8",
                     "--episode-seconds", "8", "--max-reconnects", "30")
        wait_until(lambda: _job(d, job).progress.episodes >= 30, 120, "30 episodes before the restart")
        assert d.stop() == 0
        d.restart()
        out, _ = game.communicate(timeout=240)
        assert game.returncode == 0, f"the game exited {game.returncode}:\n{out}"
        assert f"detached: job {job} succeeded" in out, out
        assert "connections 2," in out or "connections 3," in out, out
        print(out)
        assert "reconnects 0" not in out, out
        last = _job(d, job)
        assert last.state == training_pb2.SUCCEEDED and last.resumes >= 1, last
    finally:
        if game is not None and game.poll() is None:
            game.kill()
            game.wait(10)
        d.stop()
