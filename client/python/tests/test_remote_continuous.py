"""Continuous actions through the remote path: Gymnasium's Pendulum-v1, attached from Python,
trains a Gaussian PPO_SCRATCH job to a measured threshold, and the model it writes serves
`continuous` actions (the mean when greedy, samples with the task's log-std otherwise).

The daemon is $PRR_PRRD.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import gymnasium
import numpy as np
import pytest
from google.protobuf import struct_pb2

from daemon import Daemon
from prr_client import AttachStats, Policy, StatusError, attach
from prr_client._proto.prr.v1 import models_pb2, policy_pb2, policy_pb2_grpc, training_pb2, training_pb2_grpc

INSTANCES = 4
# 500 episodes of 200 steps: 100k steps. The engine's own Pendulum with these hyperparameters
# (`ppo_learns_pendulum_within_100k_steps`) ends at last-100 means of -215 and -242 (seeds 1,
# 2) and, without observation normalisation and reward scaling, at -1,078; a random policy
# scores about -1,200 and a solved one about -200. -400 is well clear of both sides.
EPISODES = 500
TARGET_RETURN = -400.0
# rl-zoo's PPO shape for Pendulum-v1: 4 x 512 = 2048 rows per update, 10 epochs of 8
# minibatches, learning rate 1e-3, gamma 0.9 (the continuous defaults' gamma 0.99 and 3e-4 need
# about 200k steps, more than a two-minute test affords).
HYPERPARAMETERS = {"num_steps": 512, "minibatches": 8, "epochs": 10, "learning_rate": 1e-3, "gamma": 0.9}


@pytest.fixture(scope="module")
def remote_daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    d = Daemon(tmp_path_factory.mktemp("prrd-continuous"), "--max-concurrent-jobs", "1", copy_models=True)
    try:
        probe = gymnasium.make("Pendulum-v1")
        try:
            attach(d.addr, probe, job="999999", token=d.admin_token, max_reconnects=0, handshake_timeout=10)
        except StatusError as e:
            assert e.code == grpc.StatusCode.NOT_FOUND, f"an unknown job must be NOT_FOUND, got {e}"
        finally:
            probe.close()
        yield d
    finally:
        d.stop()


class ActionRecorder(gymnasium.Wrapper[Any, Any, Any, Any]):
    """Keeps every action the client hands the environment (dtype, shape, values)."""

    def __init__(self, env: gymnasium.Env[Any, Any], seen: list[np.ndarray]) -> None:
        super().__init__(env)
        self.seen = seen

    def step(self, action: Any) -> Any:
        self.seen.append(np.array(action, copy=True))
        return self.env.step(action)


def _wait_running(stub: training_pb2_grpc.TrainingStub, job: str, meta: Any) -> None:
    deadline = time.monotonic() + 60
    while stub.GetJob(training_pb2.GetJobRequest(id=job), metadata=meta, timeout=30).state == training_pb2.QUEUED:
        assert time.monotonic() < deadline, f"job {job} still QUEUED after 60 s"
        time.sleep(0.1)


def _train(d: Daemon, stub: training_pb2_grpc.TrainingStub, meta: Any, seen: list[np.ndarray]) -> training_pb2.Job:
    hp = struct_pb2.Struct()
    hp.update(HYPERPARAMETERS)
    request = training_pb2.SubmitJobRequest(
        kind=training_pb2.PPO_SCRATCH,
        environment=models_pb2.Environment(
            id="remote", params={"name": "pendulum", "observation_size": "3", "action_dim": "1"}
        ),
        task="pendulum",
        episodes=EPISODES,
        seed=1,
        hyperparameters=hp,
    )
    job = str(stub.SubmitJob(request, metadata=meta, timeout=30).id)
    _wait_running(stub, job, meta)
    env = gymnasium.vector.SyncVectorEnv(
        [lambda: ActionRecorder(gymnasium.make("Pendulum-v1"), seen) for _ in range(INSTANCES)]
    )
    result: list[AttachStats | BaseException] = []

    def game() -> None:
        try:
            result.append(attach(d.addr, env, job=job, token=d.admin_token, seed=1, max_reconnects=3))
        except BaseException as e:  # noqa: BLE001 - reported below
            result.append(e)

    thread = threading.Thread(target=game, daemon=True)
    thread.start()
    deadline = time.monotonic() + 300
    try:
        while True:
            last = stub.GetJob(training_pb2.GetJobRequest(id=job), metadata=meta, timeout=30)
            if last.state not in (training_pb2.QUEUED, training_pb2.RUNNING):
                break
            assert time.monotonic() < deadline, f"job {job} not finished after 300 s: {last.progress}"
            if result and isinstance(result[0], BaseException):
                raise AssertionError(f"attach failed: {result[0]!r}")
            time.sleep(0.5)
    finally:
        if thread.is_alive():
            stub.CancelJob(training_pb2.CancelJobRequest(id=job), metadata=meta, timeout=30)
        thread.join(60)
        env.close()
    assert last.state == training_pb2.SUCCEEDED, f"job {job} ended {training_pb2.JobState.Name(last.state)}: {last.error}"
    return last


def test_remote_pendulum_learns_and_serves_continuous_actions(remote_daemon: Daemon, tmp_path: Path) -> None:
    d = remote_daemon
    meta = (("authorization", f"Bearer {d.admin_token}"),)
    seen: list[np.ndarray] = []
    with grpc.insecure_channel(d.addr) as channel:
        stub = training_pb2_grpc.TrainingStub(channel)
        job = _train(d, stub, meta, seen)
        final = job.progress.recent_return
        print(f"job {job.id}: last-100 mean {final:.1f} after {job.progress.steps} steps, model {job.result_model}")
        assert job.progress.episodes >= EPISODES
        assert final >= TARGET_RETURN, f"last-100-episode mean {final:.1f} (target {TARGET_RETURN})"

        # The Box actions reached the environment as float32 vectors of 1, clipped to [-2, 2]:
        # the Gaussian samples beyond the bounds (its std starts at 1) arrive as exactly +-2.
        assert len(seen) >= EPISODES * 200
        assert all(a.dtype == np.float32 and a.shape == (1,) for a in seen[:1000])
        values = np.concatenate(seen[:20_000])
        assert values.min() >= -2.0 and values.max() <= 2.0
        assert (np.abs(values) == 2.0).sum() > 100, "no action reached the bounds: were they clipped?"

        # The written model serves continuous actions: the mean when greedy...
        model, version = job.result_model, job.result_version
        obs = np.array([[np.cos(a), np.sin(a), 0.5 * a] for a in np.linspace(-3, 3, 16)], dtype=np.float32)
        raw = policy_pb2_grpc.PolicyStub(channel)
        response = raw.GetActions(
            policy_pb2.GetActionsRequest(
                model=model, version=version, task="pendulum", observations=obs.ravel().tolist(),
                include_distribution=True, greedy=True,
            ),
            metadata=meta, timeout=30,
        )
        means = np.array([list(dist.gaussian.mean) for dist in response.distributions], dtype=np.float32)
        log_std = np.array(response.distributions[0].gaussian.log_std, dtype=np.float32)
        assert means.shape == (16, 1) and log_std.shape == (1,)
    with Policy(d.addr, token=d.admin_token) as policy:
        greedy = policy.act_many(model, "pendulum", obs, greedy=True, version=version)
        assert greedy.actions.dtype == np.float32 and greedy.actions.shape == (16, 1)
        np.testing.assert_allclose(greedy.actions, means, atol=1e-6)
        one = policy.act(model, "pendulum", obs[3], greedy=True, version=version)
        assert isinstance(one.action, np.ndarray)
        np.testing.assert_allclose(one.action, means[3], atol=1e-6)
        # ... and samples with the task's std otherwise.
        same = np.repeat(obs[5:6], 2000, axis=0)
        sampled = policy.act_many(model, "pendulum", same, seed=7, version=version).actions[:, 0]
        std = float(np.exp(log_std[0]))
        assert abs(sampled.mean() - means[5, 0]) < 4 * std / np.sqrt(2000)
        assert abs(sampled.std() / std - 1.0) < 0.1, f"sample std {sampled.std():.4f}, the task's {std:.4f}"
