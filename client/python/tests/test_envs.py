"""The conversion of Gymnasium's autoreset modes to the protocol's InstanceStep form."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv

from prr_client.envs import ContinuousActions, DiscreteActions, Stepper
from prr_client.errors import InputError
from scripted import OBS_SIZE, ScriptedEnv, expected, make_fns

N = 3
STEPS = 14


def _actions(step: int) -> list[int]:
    return [(step + i) % 3 for i in range(N)]


def _run_and_compare(stepper: Stepper, instances: int) -> None:
    first = stepper.reset(seed=1)
    assert first.shape == (instances, OBS_SIZE) and first.dtype == np.float32
    np.testing.assert_array_equal(first, [[i, 0, 0, 0] for i in range(instances)])
    plan = [[float((s + i) % 3) for i in range(instances)] for s in range(STEPS)]
    want = expected(instances, plan)
    ends = truncations = 0
    for s in range(STEPS):
        got = stepper.step([int(a) for a in plan[s]])
        w = want[s]
        np.testing.assert_array_equal(got.observations, w["observations"], err_msg=f"step {s}")
        np.testing.assert_array_equal(got.rewards, w["rewards"], err_msg=f"step {s}")
        np.testing.assert_array_equal(got.terminated, w["terminated"], err_msg=f"step {s}")
        np.testing.assert_array_equal(got.truncated, w["truncated"], err_msg=f"step {s}")
        ended = w["terminated"] | w["truncated"]
        np.testing.assert_array_equal(got.final_observations[ended], w["finals"][ended], err_msg=f"step {s}")
        ends += int(ended.sum())
        truncations += int(w["truncated"].sum())
    # The script must have exercised both endings, several times, on every instance.
    assert ends >= 2 * instances and truncations >= 2


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED])
def test_sync_vector_modes_convert_to_protocol_form(mode: AutoresetMode) -> None:
    env = SyncVectorEnv(make_fns(N), autoreset_mode=mode)
    stepper = Stepper(env)
    assert stepper.mode == {"NextStep": "next-step", "SameStep": "same-step", "Disabled": "disabled"}[mode.value]
    assert stepper.instances == N and stepper.observation_size == OBS_SIZE
    assert stepper.actions == DiscreteActions(n=3, start=0)
    _run_and_compare(stepper, N)


def test_default_mode_is_next_step_and_detected() -> None:
    env = SyncVectorEnv(make_fns(N))
    assert Stepper(env).mode == "next-step"
    env = SyncVectorEnv(make_fns(N), autoreset_mode=AutoresetMode.SAME_STEP)
    assert Stepper(env).mode == "same-step"


def test_next_step_env_never_sees_the_dead_step() -> None:
    # In NEXT_STEP mode Gymnasium would spend the step after an end on the reset (reward 0, the
    # action ignored); the conversion resets at once, so every action reaches a live episode.
    env = SyncVectorEnv(make_fns(N), autoreset_mode=AutoresetMode.NEXT_STEP)
    stepper = Stepper(env)
    stepper.reset(seed=0)
    for s in range(STEPS):
        got = stepper.step(_actions(s))
        assert (got.rewards != 0).all(), f"step {s}: a zero reward means a dead autoreset step"


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_async_vector_env(mode: AutoresetMode) -> None:
    env = AsyncVectorEnv(make_fns(2), context="fork", autoreset_mode=mode)
    try:
        _run_and_compare(Stepper(env), 2)
    finally:
        env.close()


def test_single_env_is_one_instance() -> None:
    stepper = Stepper(ScriptedEnv(0))
    assert stepper.instances == 1 and not stepper.vector
    _run_and_compare(stepper, 1)


def test_box_actions_are_clipped_and_shaped() -> None:
    env = SyncVectorEnv(make_fns(2, box=True))
    stepper = Stepper(env)
    spec = stepper.actions
    assert isinstance(spec, ContinuousActions) and spec.dim == 2
    stepper.reset(seed=0)
    got = stepper.step(np.array([[0.25, 5.0], [-3.0, -0.5]], np.float32))
    # The first reward is 1 + the sum of the (clipped) action vector: 0.25 + 1.0, -1.0 - 0.5.
    np.testing.assert_allclose(got.rewards, [2.25, -0.5])
    unclipped = Stepper(SyncVectorEnv(make_fns(2, box=True)), clip_actions=False)
    unclipped.reset(seed=0)
    got = unclipped.step(np.array([[0.25, 5.0], [-3.0, -0.5]], np.float32))
    np.testing.assert_allclose(got.rewards, [6.25, -2.5])


def test_env_seconds_counts_stepping() -> None:
    stepper = Stepper(SyncVectorEnv(make_fns(N)))
    stepper.reset(seed=0)
    before = stepper.env_seconds
    for s in range(5):
        stepper.step(_actions(s))
    assert stepper.env_seconds > before > 0


def test_unsupported_spaces_are_refused() -> None:
    from gymnasium import spaces

    env = ScriptedEnv(0)
    env.action_space = spaces.MultiDiscrete([2, 2])
    with pytest.raises(InputError, match="neither Discrete nor Box"):
        Stepper(env)
    with pytest.raises(InputError, match="autoreset_mode must be one of"):
        Stepper(SyncVectorEnv(make_fns(1)), autoreset_mode="sometimes")
