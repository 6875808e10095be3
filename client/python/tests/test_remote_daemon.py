"""`attach` against the real daemon's prr.v1.Environments: Gymnasium CartPole-v1 trains a job.

Needs $PRR_PRRD (tests/daemon.py).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import gymnasium
import grpc
import pytest
from google.protobuf import struct_pb2

from daemon import Daemon
from prr_client import AttachStats, StatusError, attach
from prr_client._proto.prr.v1 import models_pb2, training_pb2, training_pb2_grpc

TARGET_RETURN = 475.0
STEP_BUDGET = 300_000
INSTANCES = 8


@pytest.fixture(scope="module")
def remote_daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    d = Daemon(tmp_path_factory.mktemp("prrd-remote"), "--max-concurrent-jobs", "1", copy_models=True)
    try:
        probe = gymnasium.make("CartPole-v1")
        try:
            attach(d.addr, probe, job="999999", token=d.admin_token, max_reconnects=0, handshake_timeout=10)
        except StatusError as e:
            assert e.code == grpc.StatusCode.NOT_FOUND, f"an unknown job must be NOT_FOUND, got {e}"
        else:
            raise AssertionError("attaching to an unknown job was accepted")
        finally:
            probe.close()
        yield d
    finally:
        d.stop()


def _submit(d: Daemon, stub: training_pb2_grpc.TrainingStub, meta: tuple[tuple[str, str], ...]) -> str:
    # The engine's PPO defaults but rollouts of 64 steps: 8 instances x 64 = 512 rows per update,
    # the batch of the engine's own CartPole figure (CleanRL's 4 envs x 128). With the default
    # 128 steps (1024 rows, half the updates) seed 1 was at 420 after 300k steps. Measured with
    # these settings (the learning rate anneals over the 2000 episodes): seeds 1, 2, 4 reached
    # 475 at 236k, 244k, 269k steps; seed 3 peaked at 462 (259k) and was at 320 at 300k.
    hp = struct_pb2.Struct()
    hp.update({"num_steps": 64})
    extra = os.environ.get("PRR_REMOTE_HP")  # e.g. learning_rate=0.0005,num_steps=128
    if extra:
        for pair in extra.split(","):
            name, value = pair.split("=")
            hp.update({name: float(value)})
    request = training_pb2.SubmitJobRequest(
        kind=training_pb2.PPO_SCRATCH,
        environment=models_pb2.Environment(
            id="remote", params={"name": "cartpole", "observation_size": "4", "actions": "2"}
        ),
        task="cartpole",
        episodes=int(os.environ.get("PRR_REMOTE_EPISODES", "2000")),
        seed=int(os.environ.get("PRR_REMOTE_SEED", "1")),
        hyperparameters=hp,
    )
    return str(stub.SubmitJob(request, metadata=meta, timeout=30).id)


def test_remote_cartpole_learns(remote_daemon: Daemon, tmp_path: Path) -> None:
    d = remote_daemon
    meta = (("authorization", f"Bearer {d.admin_token}"),)
    channel = grpc.insecure_channel(d.addr)
    stub = training_pb2_grpc.TrainingStub(channel)
    job = _submit(d, stub, meta)
    # A queued job refuses games (FAILED_PRECONDITION): attach once the pool runs it.
    deadline = time.monotonic() + 60
    while stub.GetJob(training_pb2.GetJobRequest(id=job), metadata=meta, timeout=30).state == training_pb2.QUEUED:
        assert time.monotonic() < deadline, f"job {job} still QUEUED after 60 s"
        time.sleep(0.1)
    env = gymnasium.make_vec("CartPole-v1", num_envs=INSTANCES, vectorization_mode="sync")
    result: list[AttachStats | BaseException] = []

    def game() -> None:
        try:
            result.append(attach(d.addr, env, job=job, token=d.admin_token, seed=1, max_reconnects=3))
        except BaseException as e:  # noqa: BLE001 - reported below
            result.append(e)

    thread = threading.Thread(target=game, daemon=True)
    thread.start()
    reached_at = None
    last = None
    trajectory: list[tuple[int, float]] = []  # (steps, 100-episode mean), for the failure message
    deadline = time.monotonic() + float(os.environ.get("PRR_REMOTE_TIMEOUT_SECS", "1500"))
    try:
        while time.monotonic() < deadline:
            last = stub.GetJob(training_pb2.GetJobRequest(id=job), metadata=meta, timeout=30)
            progress = last.progress
            if not trajectory or progress.steps >= trajectory[-1][0] + 20_000:
                trajectory.append((int(progress.steps), round(float(progress.recent_return), 1)))
            if last.state in (training_pb2.FAILED, training_pb2.CANCELLED):
                raise AssertionError(f"job {job} ended {training_pb2.JobState.Name(last.state)}: {last.error}")
            if progress.episodes >= 100 and progress.recent_return >= TARGET_RETURN:
                reached_at = int(progress.steps)
                break
            if progress.steps > STEP_BUDGET:
                break
            if result and isinstance(result[0], BaseException):
                raise AssertionError(f"attach failed: {result[0]!r}")
            time.sleep(0.5)
    finally:
        stub.CancelJob(training_pb2.CancelJobRequest(id=job), metadata=meta, timeout=30)
        thread.join(60)
        env.close()
        channel.close()
    assert last is not None
    assert not thread.is_alive(), "attach did not end after the job was cancelled"
    stats = result[0]
    assert isinstance(stats, AttachStats), f"attach raised {stats!r}"
    print(
        f"job {job}: 100-episode mean {last.progress.recent_return:.1f} at {last.progress.steps} steps; "
        f"client: {stats.steps} steps, {stats.episodes} episodes, env {stats.env_seconds:.1f} s, "
        f"waiting {stats.wait_seconds:.1f} s of {stats.total_seconds:.1f} s; detached: {stats.detached_reason!r}"
    )
    assert reached_at is not None, (
        f"the 100-episode mean was {last.progress.recent_return:.1f} after {last.progress.steps} steps "
        f"(target {TARGET_RETURN} within {STEP_BUDGET}); (steps, mean) on the way: {trajectory}"
    )
    assert reached_at <= STEP_BUDGET
    assert stats.connections >= 1 and stats.steps >= reached_at * 0.9
    assert stats.detached_reason, "the daemon ended the stream without a Detached reason"



def test_daemon_refusals(remote_daemon: Daemon) -> None:
    d = remote_daemon
    meta = (("authorization", f"Bearer {d.admin_token}"),)
    with grpc.insecure_channel(d.addr) as channel:
        stub = training_pb2_grpc.TrainingStub(channel)
        job = _submit(d, stub, meta)
        try:
            cartpole = gymnasium.make_vec("CartPole-v1", num_envs=2, vectorization_mode="sync")
            with pytest.raises(StatusError) as caught:
                attach(d.addr, cartpole, job=job, max_reconnects=0)
            assert caught.value.code == grpc.StatusCode.UNAUTHENTICATED
            with pytest.raises(StatusError) as caught:
                attach(d.addr, cartpole, job=job, token="not-the-token", max_reconnects=0)
            assert caught.value.code == grpc.StatusCode.UNAUTHENTICATED
            cartpole.close()
            pendulum = gymnasium.make("Pendulum-v1")  # 3 numbers, a continuous action
            with pytest.raises(StatusError) as caught:
                attach(d.addr, pendulum, job=job, token=d.admin_token, max_reconnects=0)
            pendulum.close()
            assert caught.value.code == grpc.StatusCode.FAILED_PRECONDITION
            assert "4" in caught.value.details and "3" in caught.value.details, caught.value.details
            with pytest.raises(StatusError) as caught:
                attach(d.addr, gymnasium.make("CartPole-v1"), environment="no-such-env", token=d.admin_token)
            assert caught.value.code == grpc.StatusCode.NOT_FOUND
        finally:
            stub.CancelJob(training_pb2.CancelJobRequest(id=job), metadata=meta, timeout=30)


def test_continuous_actions_and_truncations_reach_the_job(remote_daemon: Daemon) -> None:
    # Pendulum-v1: 3 numbers, a Box(-2, 2) action; every episode is truncated at 200 steps.
    d = remote_daemon
    meta = (("authorization", f"Bearer {d.admin_token}"),)
    with grpc.insecure_channel(d.addr) as channel:
        stub = training_pb2_grpc.TrainingStub(channel)
        job = str(
            stub.SubmitJob(
                training_pb2.SubmitJobRequest(
                    kind=training_pb2.PPO_SCRATCH,
                    environment=models_pb2.Environment(
                        id="remote", params={"name": "pendulum", "observation_size": "3", "action_dim": "1"}
                    ),
                    task="pendulum",
                    episodes=1000,
                    seed=1,
                ),
                metadata=meta,
                timeout=30,
            ).id
        )
        env = gymnasium.make_vec("Pendulum-v1", num_envs=4, vectorization_mode="sync")
        try:
            deadline = time.monotonic() + 60
            while stub.GetJob(training_pb2.GetJobRequest(id=job), metadata=meta, timeout=30).state == training_pb2.QUEUED:
                assert time.monotonic() < deadline, f"job {job} still QUEUED after 60 s"
                time.sleep(0.1)
            returns: list[float] = []
            stats = attach(
                d.addr, env, job=job, token=d.admin_token, seed=2, max_steps=4 * 560,
                on_episode=lambda i, r, e: returns.append(r),
            )
            # Two whole rollouts of 1024 rows and 48 steps more: a rollout that the last game cuts by
            # leaving is collected again when a game comes, so only whole rollouts are counted.
            assert stats.steps == 4 * 560 and stats.episodes == 4 * 2  # 2 truncations per instance
            assert all(-200 * 16.3 <= r <= 0 for r in returns), returns  # Pendulum's reward range
            # The job counted them: its progress reports at least those episodes, soon.
            deadline = time.monotonic() + 30
            while True:
                progress = stub.GetJob(training_pb2.GetJobRequest(id=job), metadata=meta, timeout=30).progress
                if progress.episodes >= 8 or time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            assert progress.episodes >= 8, f"the job counted {progress.episodes} episodes of the 8 truncated"
            assert progress.recent_return < 0
        finally:
            env.close()
            stub.CancelJob(training_pb2.CancelJobRequest(id=job), metadata=meta, timeout=30)
