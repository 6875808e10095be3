"""Gymnasium environments in the protocol's form (environments.proto, `InstanceStep`).

The protocol wants, after every step of every instance: the next observation (when the episode
ended, the first observation of the instance's next episode), the reward, `terminated` and
`truncated`, and the observation the episode ended at. Gymnasium 1.x vector environments report
an episode's end in one of three autoreset modes:

- SAME_STEP: the step that ends an episode returns the next episode's first observation and puts
  the last one in `info["final_obs"]` (masked by `info["_final_obs"]`): already the protocol's form.
- NEXT_STEP (the default of SyncVectorEnv and AsyncVectorEnv): the ending step returns the last
  observation; the *next* `step` resets the instance, ignores its action and returns reward 0.
  That extra step is no step of the game: right after the ending step the ended instances are
  reset at once with `reset(options={"reset_mask": ended})`, which also clears the pending
  autoreset, so the next `step` steps every instance.
- DISABLED: the caller resets; done as for NEXT_STEP.

A single `gymnasium.Env` is one instance, reset by hand when it ends.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from .errors import InputError

FloatArray = npt.NDArray[np.float32]
BoolArray = npt.NDArray[np.bool_]

SAME_STEP = "same-step"
NEXT_STEP = "next-step"
DISABLED = "disabled"


@dataclass(frozen=True)
class DiscreteActions:
    """`n` discrete actions, the environment's numbered from `start`."""

    n: int
    start: int = 0


@dataclass(frozen=True)
class ContinuousActions:
    """A real action vector of `dim` numbers (a Box of that many entries), bounds for clipping."""

    dim: int
    shape: tuple[int, ...]
    low: FloatArray
    high: FloatArray


ActionSpec = DiscreteActions | ContinuousActions


@dataclass
class Steps:
    """One step of every instance in the protocol's form (rows are instances)."""

    observations: FloatArray
    rewards: FloatArray
    terminated: BoolArray
    truncated: BoolArray
    final_observations: FloatArray
    """Row i is the observation instance i's episode ended at; meaningful where it ended."""


def _flat_size(space: Any) -> int:
    from gymnasium.spaces import utils

    return int(utils.flatdim(space))


def _action_spec(space: Any) -> ActionSpec:
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return DiscreteActions(n=int(space.n), start=int(space.start))
    if isinstance(space, spaces.Box):
        dim = int(np.prod(space.shape))
        if dim == 0:
            raise InputError(f"the action space {space} has no entries")
        low = np.asarray(space.low, dtype=np.float32).reshape(-1)
        high = np.asarray(space.high, dtype=np.float32).reshape(-1)
        return ContinuousActions(dim=dim, shape=tuple(int(s) for s in space.shape), low=low, high=high)
    raise InputError(
        f"the action space {space} is neither Discrete nor Box: prr serves discrete and continuous actions only"
    )


def _mode_name(mode: Any) -> str | None:
    """`same-step`, `next-step` or `disabled` for an AutoresetMode or its spellings, else None."""
    key = "".join(c for c in str(getattr(mode, "value", mode)).lower() if c.isalpha())
    return {"samestep": SAME_STEP, "nextstep": NEXT_STEP, "disabled": DISABLED}.get(key)


def _autoreset_mode(env: Any, given: Any) -> str:
    if given is not None:
        name = _mode_name(given)
        if name is None:
            raise InputError(f"autoreset_mode must be one of {SAME_STEP}, {NEXT_STEP}, {DISABLED}; got {given!r}")
        return name
    mode = getattr(env, "metadata", {}).get("autoreset_mode")
    if mode is None:
        # Gymnasium 1.x vector environments state it; NEXT_STEP is their default.
        return NEXT_STEP
    name = _mode_name(mode)
    if name is None:
        raise InputError(f"unknown autoreset mode {mode!r} of {type(env).__name__}")
    return name


class Stepper:
    """Steps a Gymnasium environment (vector or single) and answers in the protocol's form.

    Times its own calls into the environment (`env_seconds`, resets included).
    """

    def __init__(self, env: Any, autoreset_mode: Any = None, clip_actions: bool = True) -> None:
        self.env = env
        self.vector = hasattr(env, "num_envs") and hasattr(env, "single_observation_space")
        if self.vector:
            self.instances = int(env.num_envs)
            observation_space = env.single_observation_space
            action_space = env.single_action_space
            self.mode = _autoreset_mode(env, autoreset_mode)
        else:
            if not hasattr(env, "step") or not hasattr(env, "observation_space"):
                raise InputError(f"{type(env).__name__} is neither a gymnasium.Env nor a gymnasium.vector.VectorEnv")
            self.instances = 1
            observation_space = env.observation_space
            action_space = env.action_space
            self.mode = DISABLED
        if self.instances < 1:
            raise InputError(f"the environment has {self.instances} instances")
        self.observation_space = observation_space
        self.observation_size = _flat_size(observation_space)
        self.actions = _action_spec(action_space)
        self.clip_actions = clip_actions
        self.env_seconds = 0.0
        from gymnasium import spaces

        self._box_observations = isinstance(observation_space, spaces.Box)

    def _flatten_one(self, observation: Any) -> FloatArray:
        from gymnasium.spaces import utils

        return np.asarray(utils.flatten(self.observation_space, observation), dtype=np.float32).reshape(-1)

    def _flatten(self, observations: Any) -> FloatArray:
        """A batch of observations (vector form, or one observation) as (instances, size) float32."""
        if not self.vector:
            return self._flatten_one(observations).reshape(1, self.observation_size)
        if self._box_observations:
            return np.asarray(observations, dtype=np.float32).reshape(self.instances, self.observation_size)
        from gymnasium.vector.utils import iterate

        return np.stack([self._flatten_one(o) for o in iterate(self.env.observation_space, observations)])

    def reset(self, seed: int | None = None) -> FloatArray:
        """Resets every instance; their first observations."""
        start = time.perf_counter()
        observations, _ = self.env.reset(seed=seed)
        self.env_seconds += time.perf_counter() - start
        return self._flatten(observations)

    def env_actions(self, actions: list[int] | FloatArray) -> Any:
        """The daemon's actions (ints or an (instances, dim) array) in the environment's form."""
        spec = self.actions
        if isinstance(spec, DiscreteActions):
            batch = np.asarray(actions, dtype=np.int64) + spec.start
            return batch if self.vector else int(batch[0])
        values = np.asarray(actions, dtype=np.float32).reshape(self.instances, spec.dim)
        if self.clip_actions:
            values = np.clip(values, spec.low, spec.high)
        shaped = values.reshape((self.instances, *spec.shape))
        return shaped if self.vector else shaped[0]

    def step(self, actions: list[int] | FloatArray) -> Steps:
        """Steps every instance with the daemon's actions; the result in the protocol's form."""
        env_actions = self.env_actions(actions)
        start = time.perf_counter()
        try:
            if not self.vector:
                return self._step_single(env_actions)
            observations, rewards, terminated, truncated, info = self.env.step(env_actions)
            terminated = np.asarray(terminated, dtype=np.bool_).reshape(self.instances)
            truncated = np.asarray(truncated, dtype=np.bool_).reshape(self.instances)
            ended = terminated | truncated
            flat = self._flatten(observations)
            finals = flat.copy()
            if ended.any():
                if self.mode == SAME_STEP:
                    finals = self._final_observations(info, ended, finals)
                else:
                    # NEXT_STEP / DISABLED: `observations` holds the last ones; reset the ended now.
                    reset_observations, _ = self.env.reset(options={"reset_mask": ended.copy()})
                    flat = self._flatten(reset_observations)
            return Steps(
                observations=flat,
                rewards=np.asarray(rewards, dtype=np.float32).reshape(self.instances),
                terminated=terminated,
                truncated=truncated,
                final_observations=finals,
            )
        finally:
            self.env_seconds += time.perf_counter() - start

    def _final_observations(self, info: dict[str, Any], ended: BoolArray, finals: FloatArray) -> FloatArray:
        if "final_obs" not in info:
            raise InputError(
                "a SAME_STEP vector environment ended an episode without info['final_obs'] "
                "(is autoreset_mode right?)"
            )
        final_obs = info["final_obs"]
        mask = np.asarray(info.get("_final_obs", ended), dtype=np.bool_)
        for i in np.flatnonzero(ended):
            if not mask[i]:
                raise InputError(f"instance {i} ended but info['_final_obs'][{i}] is False")
            finals[i] = self._flatten_one(final_obs[i])
        return finals

    def _step_single(self, action: Any) -> Steps:
        observation, reward, terminated, truncated, _ = self.env.step(action)
        final = self._flatten_one(observation).reshape(1, self.observation_size)
        flat = final
        if terminated or truncated:
            reset_observation, _ = self.env.reset()
            flat = self._flatten_one(reset_observation).reshape(1, self.observation_size)
        return Steps(
            observations=flat,
            rewards=np.asarray([reward], dtype=np.float32),
            terminated=np.asarray([bool(terminated)]),
            truncated=np.asarray([bool(truncated)]),
            final_observations=final,
        )
