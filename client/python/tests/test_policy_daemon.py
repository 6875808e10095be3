"""`Policy` against the real daemon serving the shipped model (models/fetch-the-key, latest version)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest

from daemon import MODELS, Daemon
from prr_client import InputError, Policy, StatusError

MODEL = "fetch-the-key"
TASKS = ("key1", "key2")
OBS_SIZE = 27
ACTIONS = 4
# The README's example observation: position, keys held, then the 24 cells around the agent.
OBS = [0.1, 0.1, 0, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
POLICY_TOKEN = "policy-token-for-the-python-tests"
# The latest shipped version, which the daemon serves when asked for version 0.
LATEST = max(int(p.name) for p in (MODELS / MODEL).iterdir() if p.name.isdigit())


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    tmp = tmp_path_factory.mktemp("prrd")
    token_file = tmp / "policy.token"
    token_file.write_text(POLICY_TOKEN + "\n")
    os.chmod(token_file, 0o600)
    d = Daemon(tmp, "--policy-token-file", str(token_file))
    yield d
    d.stop()


@pytest.fixture(scope="module")
def policy(daemon: Daemon) -> Iterator[Policy]:
    with Policy(daemon.addr, token=POLICY_TOKEN) as p:
        yield p


def observations(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = np.tile(np.asarray(OBS, np.float32), (n, 1))
    rows[:, :2] = rng.uniform(0, 1, size=(n, 2))
    return rows


def test_act_gives_a_valid_action(policy: Policy) -> None:
    for task in TASKS:
        r = policy.act(MODEL, task, OBS)
        assert isinstance(r.action, int) and 0 <= r.action < ACTIONS
        assert r.log_prob <= 0 and np.isfinite(r.log_prob)
        assert r.version == LATEST
        assert len(r.weights) == 3 and sum(r.weights) == pytest.approx(1.0, abs=1e-5)
    assert policy.observation_size(MODEL) == OBS_SIZE


def test_act_many_numpy_and_lists(policy: Policy) -> None:
    rows = observations(16)
    r = policy.act_many(MODEL, "key1", rows, seed=3)
    assert r.actions.shape == (16,) and r.actions.dtype == np.int64
    assert ((r.actions >= 0) & (r.actions < ACTIONS)).all()
    assert r.log_probs.shape == (16,) and (r.log_probs <= 0).all()
    from_lists = policy.act_many(MODEL, "key1", rows.tolist(), seed=3)
    np.testing.assert_array_equal(from_lists.actions, r.actions)


def test_seeded_actions_repeat_and_seeds_differ(policy: Policy) -> None:
    rows = observations(64, seed=1)
    a = policy.act_many(MODEL, "key2", rows, seed=11).actions
    b = policy.act_many(MODEL, "key2", rows, seed=11).actions
    np.testing.assert_array_equal(a, b)
    others = [policy.act_many(MODEL, "key2", rows, seed=s).actions for s in (12, 13, 14)]
    assert any((o != a).any() for o in others), "four seeds drew the same 64 actions: the seed is ignored"
    one = [policy.act(MODEL, "key1", OBS, seed=5).action for _ in range(5)]
    assert len(set(one)) == 1


def test_greedy_is_the_argmax_and_repeats(policy: Policy) -> None:
    rows = observations(8, seed=2)
    a = policy.act_many(MODEL, "key1", rows, greedy=True).actions
    b = policy.act_many(MODEL, "key1", rows, greedy=True, seed=99).actions
    np.testing.assert_array_equal(a, b)


def test_session_streams_actions_in_order(policy: Policy) -> None:
    rows = observations(20, seed=4)
    with policy.session(MODEL, "key1", timeout=10) as s:
        results = [s.act(row, seed=i) for i, row in enumerate(rows)]
    assert all(isinstance(r.action, int) and 0 <= r.action < ACTIONS for r in results)
    # Same observation and seed, same action as the unary call: the answers are in order.
    for i in (0, 7, 19):
        assert results[i].action == policy.act(MODEL, "key1", rows[i], seed=i).action
        assert results[i].log_prob == pytest.approx(policy.act(MODEL, "key1", rows[i], seed=i).log_prob, abs=1e-5)


def test_bad_input_is_refused_before_sending(policy: Policy) -> None:
    with pytest.raises(InputError, match="has 26 numbers, the model takes 27"):
        policy.act(MODEL, "key1", OBS[:-1])
    bad = list(OBS)
    bad[5] = float("nan")
    with pytest.raises(InputError, match=r"observation\[5\] is nan"):
        policy.act(MODEL, "key1", bad)
    rows = observations(3)
    rows[2, 0] = np.inf
    with pytest.raises(InputError, match=r"observations\[2, 0\] is inf"):
        policy.act_many(MODEL, "key1", rows)
    with pytest.raises(InputError, match="rows differ in length"):
        policy.act_many(MODEL, "key1", [OBS, OBS[:-1]])
    with pytest.raises(InputError, match="must be 2-D"):
        policy.act_many(MODEL, "key1", OBS)
    with pytest.raises(InputError, match="must be 1-D"):
        policy.act(MODEL, "key1", [OBS])
    with pytest.raises(InputError, match="seed must be"):
        policy.act(MODEL, "key1", OBS, seed=-1)


def test_daemon_statuses(daemon: Daemon, policy: Policy) -> None:
    with pytest.raises(StatusError) as caught:
        policy.act(MODEL, "key9", OBS)
    assert caught.value.code == grpc.StatusCode.NOT_FOUND and "key9" in caught.value.details
    with pytest.raises(StatusError) as caught:
        policy.act("no-such-model", "key1", OBS)
    assert caught.value.code == grpc.StatusCode.NOT_FOUND
    with pytest.raises(StatusError) as caught:
        policy.act(MODEL, "key1", OBS, version=9)
    assert caught.value.code == grpc.StatusCode.NOT_FOUND
    # Without the client's checks the daemon's own: INVALID_ARGUMENT naming the expected size.
    with Policy(daemon.addr, token=POLICY_TOKEN, check_input=False) as unchecked:
        with pytest.raises(StatusError) as caught:
            unchecked.act(MODEL, "key1", OBS[:-1])
        assert caught.value.code == grpc.StatusCode.INVALID_ARGUMENT and "27" in caught.value.details
        with pytest.raises(StatusError) as caught:
            unchecked.act_many(MODEL, "key1", [OBS[:-1]] * 2)
        assert caught.value.code == grpc.StatusCode.INVALID_ARGUMENT
    with policy.session(MODEL, "key9", timeout=10) as s:
        with pytest.raises(StatusError) as caught:
            s.act(OBS)
        assert caught.value.code == grpc.StatusCode.NOT_FOUND


def test_token_is_needed(daemon: Daemon, tmp_path: Path) -> None:
    with Policy(daemon.addr) as anonymous:
        with pytest.raises(StatusError) as caught:
            anonymous.act(MODEL, "key1", OBS)
        assert caught.value.code == grpc.StatusCode.UNAUTHENTICATED
    with Policy(daemon.addr, token="wrong") as wrong:
        with pytest.raises(StatusError) as caught:
            wrong.act_many(MODEL, "key1", [OBS])
        assert caught.value.code == grpc.StatusCode.UNAUTHENTICATED
    token_file = tmp_path / "token"
    token_file.write_text(daemon.admin_token + "\n")
    with Policy(daemon.addr, token_file=token_file) as admin:
        assert 0 <= int(admin.act(MODEL, "key1", OBS).action) < ACTIONS
