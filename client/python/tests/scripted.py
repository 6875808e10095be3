"""A scripted Gymnasium environment whose every step is known in advance, for the tests.

Instance `index` plays episodes whose lengths and endings come from `schedule(index, episode)`;
its observation is `[index, episode, t, last action]`, its reward `10 * episode + t + action`.
`expected` computes what the protocol must carry for a run of it, independently of the code
under test.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

OBS_SIZE = 4


def schedule(index: int, episode: int) -> tuple[int, str]:
    """Length of the episode and how it ends: `terminated` or `truncated`."""
    length = 1 + (index + 2 * episode) % 4
    return length, "truncated" if (index + episode) % 3 == 0 else "terminated"


class ScriptedEnv(gymnasium.Env[np.ndarray, Any]):
    """One instance following `schedule`; continuous actions when `box` is set."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, index: int, box: bool = False) -> None:
        self.index = index
        self.box = box
        self.observation_space = spaces.Box(-1e6, 1e6, shape=(OBS_SIZE,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32) if box else spaces.Discrete(3)
        self.episode = -1
        self.t = 0

    def _obs(self, action: float) -> np.ndarray:
        return np.array([self.index, self.episode, self.t, action], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        return self._obs(0.0), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = float(np.sum(action)) if self.box else float(action)
        self.t += 1
        length, ending = schedule(self.index, self.episode)
        done = self.t >= length
        reward = 10.0 * self.episode + self.t + a
        return self._obs(a), reward, done and ending == "terminated", done and ending == "truncated", {}


def expected(instances: int, actions: list[list[float]]) -> list[dict[str, np.ndarray]]:
    """Per step: the protocol's observations, rewards, flags and final observations."""
    episode = [0] * instances
    t = [0] * instances
    out = []
    for step_actions in actions:
        obs = np.zeros((instances, OBS_SIZE), np.float32)
        finals = np.zeros((instances, OBS_SIZE), np.float32)
        rewards = np.zeros(instances, np.float32)
        term = np.zeros(instances, bool)
        trunc = np.zeros(instances, bool)
        for i in range(instances):
            a = step_actions[i]
            t[i] += 1
            length, ending = schedule(i, episode[i])
            rewards[i] = 10.0 * episode[i] + t[i] + a
            if t[i] >= length:
                finals[i] = [i, episode[i], t[i], a]
                term[i] = ending == "terminated"
                trunc[i] = ending == "truncated"
                episode[i] += 1
                t[i] = 0
                obs[i] = [i, episode[i], 0, 0]
            else:
                obs[i] = [i, episode[i], t[i], a]
        out.append({"observations": obs, "rewards": rewards, "terminated": term, "truncated": trunc, "finals": finals})
    return out


def make_fns(instances: int, box: bool = False) -> list[Any]:
    """Environment constructors for a vector environment of `instances`."""
    return [lambda i=i: ScriptedEnv(i, box) for i in range(instances)]
