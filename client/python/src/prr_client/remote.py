"""`attach`: a Gymnasium environment as the remote environment of a job (prr.v1.Environments)."""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import os
import random
import time
from collections import deque
from collections.abc import Callable, Collection, Coroutine
from dataclasses import dataclass, field
from typing import Any, TypeVar

import grpc
import numpy as np

from . import __version__
from ._grpc import AioBidiStream, StreamEnded, StreamTimeout, TlsOption, metadata, open_aio_channel, read_token
from ._proto.prr.v1 import common_pb2, environments_pb2, environments_pb2_grpc
from .envs import ContinuousActions, DiscreteActions, Stepper, Steps
from .errors import InputError, PrrError, ProtocolError, StatusError

PROTOCOL_VERSION = 1
"""The protocol version this client speaks (environments.proto)."""

log = logging.getLogger("prr_client.remote")

_Stream = AioBidiStream[environments_pb2.GameMessage, environments_pb2.TrainerMessage]
T = TypeVar("T")


@dataclass
class AttachStats:
    """What one `attach` did, over all its connections."""

    steps: int = 0
    """Instance steps answered (one per instance per batch)."""
    batches: int = 0
    """ActionBatches answered."""
    episodes: int = 0
    """Episodes that ended (terminated or truncated) and were reported."""
    env_seconds: float = 0.0
    """Seconds inside the environment's step and reset calls."""
    wait_seconds: float = 0.0
    """Seconds waiting for the daemon (from sending Reset/StepBatch to its next message)."""
    update_wait_seconds: float = 0.0
    """The part of `wait_seconds` spent on ActionBatches that came after a PPO update (their
    `policy_version` grew): the daemon's training time, as opposed to round trips."""
    updates_waited: int = 0
    """ActionBatches whose wait held a PPO update."""
    total_seconds: float = 0.0
    """Wall time of the whole attach."""
    connections: int = 0
    """Streams that were attached (1 plus the reconnects that succeeded)."""
    reconnects: int = 0
    """Attempts made after a lost connection or an UNAVAILABLE."""
    detached_reason: str = ""
    """The daemon's `Detached.reason`, when it ended the stream."""
    policy_version: int = 0
    """The policy version of the last ActionBatch."""
    recent_returns: deque[float] = field(default_factory=lambda: deque(maxlen=100))
    """Returns of the last 100 episodes that ended."""

    @property
    def mean_return(self) -> float:
        """Mean of `recent_returns` (NaN before any episode ended)."""
        return float(np.mean(self.recent_returns)) if self.recent_returns else float("nan")


class _Retry(Exception):
    """The connection was lost; attach again."""


def attach(
    addr: str,
    env: Any,
    job: str | None = None,
    environment: str | None = None,
    task: str | None = None,
    token: str | None = None,
    *,
    token_file: str | os.PathLike[str] | None = None,
    tls: TlsOption = False,
    tls_domain: str | None = None,
    seed: int | None = None,
    client_name: str = "prr-client-python",
    client_version: str = __version__,
    max_reconnects: int = 10,
    backoff_initial: float = 0.5,
    backoff_max: float = 10.0,
    retry_codes: Collection[grpc.StatusCode] = (grpc.StatusCode.UNAVAILABLE,),
    handshake_timeout: float = 30.0,
    action_timeout: float = 600.0,
    autoreset_mode: Any = None,
    clip_actions: bool = True,
    max_steps: int | None = None,
    max_seconds: float | None = None,
    on_episode: Callable[[int, float, int], None] | None = None,
) -> AttachStats:
    """Runs `env` as the remote environment of a job until the daemon detaches it.

    `env` is a Gymnasium vector environment (its instances are the stream's instances) or a
    single `gymnasium.Env` (one instance). Give the job by id (`job`) or the remote environment
    a job waits for (`environment`, the NAME of `remote:NAME`); `task` when the job has several.

    Follows environments.proto: AttachRequest, Attached, Reset, then ActionBatch/StepBatch in
    lock-step. Returns when the daemon sends `Detached` (reason in the stats) or after
    `max_steps` instance steps or `max_seconds` (checked after each batch). A lost connection
    or a status in `retry_codes` (UNAVAILABLE: also a daemon shutting down) reattaches after
    an exponential backoff (`backoff_initial` doubling to `backoff_max`, with jitter), at most
    `max_reconnects` times in a row; episodes cut by it are not counted (the daemon discards
    them too) and every instance starts a new one. A refusal raises StatusError with the
    daemon's code and message (NOT_FOUND, FAILED_PRECONDITION, UNAUTHENTICATED, ...).
    `on_episode(instance, return, episode_id)` is called for every episode that ends.

    The stream runs on grpc.aio in an event loop of its own (in a helper thread when the caller's
    thread already runs one); `env` is stepped on that loop, between two messages.
    """
    if (job is None) == (environment is None):
        raise InputError("give exactly one of job (a job id) and environment (a remote environment's name)")
    if max_reconnects < 0:
        raise InputError(f"max_reconnects must be 0 or more, got {max_reconnects}")
    stepper = env if isinstance(env, Stepper) else Stepper(env, autoreset_mode, clip_actions)
    session = _Attachment(
        stepper=stepper,
        request=_attach_request(stepper, job, environment, task, client_name, client_version),
        meta=metadata(read_token(token, token_file)),
        handshake_timeout=handshake_timeout,
        action_timeout=action_timeout,
        max_steps=max_steps,
        deadline=None if max_seconds is None else time.monotonic() + max_seconds,
        on_episode=on_episode,
        seed=seed,
        retry_codes=frozenset(retry_codes),
    )
    start = time.perf_counter()
    try:
        _run_on_a_loop(session.attach(addr, tls, tls_domain, max_reconnects, (backoff_initial, backoff_max)))
    finally:
        session.stats.env_seconds = stepper.env_seconds
        session.stats.total_seconds = time.perf_counter() - start
    return session.stats


def _run_on_a_loop(coroutine: Coroutine[Any, Any, T]) -> T:
    """Runs `coroutine` to its end on a new event loop (in a helper thread if this one has a loop)."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coroutine)
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="prr-attach") as pool:
        return pool.submit(asyncio.run, coroutine).result()



def _attach_request(
    stepper: Stepper,
    job: str | None,
    environment: str | None,
    task: str | None,
    client_name: str,
    client_version: str,
) -> environments_pb2.AttachRequest:
    if isinstance(stepper.actions, DiscreteActions):
        space = common_pb2.ActionSpace(discrete=common_pb2.DiscreteSpace(n=stepper.actions.n))
    else:
        space = common_pb2.ActionSpace(continuous=common_pb2.ContinuousSpace(dim=stepper.actions.dim))
    return environments_pb2.AttachRequest(
        protocol_version=PROTOCOL_VERSION,
        job_id=job or "",
        environment=environment or "",
        task=task or "",
        observation_size=stepper.observation_size,
        action_space=space,
        instances=stepper.instances,
        client_name=client_name,
        client_version=client_version,
    )


class _Attachment:
    """The state of one `attach` across its connections."""

    def __init__(
        self,
        stepper: Stepper,
        request: environments_pb2.AttachRequest,
        meta: tuple[tuple[str, str], ...],
        handshake_timeout: float,
        action_timeout: float,
        max_steps: int | None,
        deadline: float | None,
        on_episode: Callable[[int, float, int], None] | None,
        seed: int | None,
        retry_codes: frozenset[grpc.StatusCode],
    ) -> None:
        self.retry_codes = retry_codes
        self.stepper = stepper
        self.request = request
        self.meta = meta
        self.handshake_timeout = handshake_timeout
        self.action_timeout = action_timeout
        self.max_steps = max_steps
        self.deadline = deadline
        self.on_episode = on_episode
        self.seed = seed
        self.stats = AttachStats()
        self.attached_this_time = False
        n = stepper.instances
        self.next_episode_id: int = 0
        self.episode_ids = np.zeros(n, dtype=np.uint64)
        self.returns = np.zeros(n, dtype=np.float64)
        self.max_message_bytes = 0
        self.step_timeout = 0.0
        self.warned_slow = False

    def _new_episodes(self, which: np.ndarray[Any, np.dtype[np.intp]]) -> None:
        for i in which:
            self.episode_ids[i] = self.next_episode_id
            self.next_episode_id = self.next_episode_id + 1
            self.returns[i] = 0.0

    async def attach(
        self, addr: str, tls: TlsOption, tls_domain: str | None, max_reconnects: int, backoff: tuple[float, float]
    ) -> None:
        """Connections until Detached or max_steps, reattaching after a lost one (see `attach`)."""
        failures = 0
        async with open_aio_channel(addr, tls, tls_domain) as channel:
            stub = environments_pb2_grpc.EnvironmentsStub(channel)
            while True:
                try:
                    return await self.run(stub)
                except _Retry as e:
                    failures = 1 if self.attached_this_time else failures + 1
                    if failures > max_reconnects:
                        raise StatusError(
                            grpc.StatusCode.UNAVAILABLE,
                            f"{e} (gave up after {max_reconnects} reconnect attempts)",
                            "Attach",
                        ) from None
                    delay = min(backoff[1], backoff[0] * 2 ** (failures - 1)) * random.uniform(0.8, 1.2)
                    log.warning("attach: %s; reconnecting in %.2f s (attempt %d of %d)", e, delay, failures, max_reconnects)
                    self.stats.reconnects += 1
                    await asyncio.sleep(delay)

    async def run(self, stub: environments_pb2_grpc.EnvironmentsStub) -> None:
        """One connection: returns at Detached or max_steps; _Retry when the connection is lost."""
        self.attached_this_time = False
        stream: _Stream = AioBidiStream(stub.Attach, self.meta)
        try:
            await self._run(stream)
        finally:
            stream.close()

    async def _recv(self, stream: _Stream, timeout: float, what: str) -> environments_pb2.TrainerMessage:
        start = time.perf_counter()
        try:
            return await stream.recv(timeout)
        except StatusError as e:
            if e.code in self.retry_codes:
                raise _Retry(f"{what}: {e.code.name}: {e.details}") from None
            raise StatusError(e.code, e.details, "Attach") from None
        except StreamEnded:
            raise _Retry(f"{what}: the daemon ended the stream without Detached") from None
        except StreamTimeout as e:
            raise StatusError(grpc.StatusCode.DEADLINE_EXCEEDED, f"{what}: {e}", "Attach") from None
        finally:
            self.stats.wait_seconds += time.perf_counter() - start

    async def _run(self, stream: _Stream) -> None:
        n = self.stepper.instances
        await stream.send(environments_pb2.GameMessage(attach=self.request))
        first = await self._recv(stream, self.handshake_timeout, "waiting for Attached")
        kind = first.WhichOneof("kind")
        if kind == "detached":
            self.stats.detached_reason = first.detached.reason
            return
        if kind != "attached":
            raise ProtocolError(f"Attach: expected `attached` first, the daemon sent `{kind}`")
        attached = first.attached
        if attached.instances != n:
            raise ProtocolError(f"Attach: {n} instances asked, the daemon accepted {attached.instances}")
        if attached.protocol_version != PROTOCOL_VERSION:
            raise ProtocolError(
                f"Attach: this client speaks protocol {PROTOCOL_VERSION}, the daemon answered {attached.protocol_version}"
            )
        self.attached_this_time = True
        self.stats.connections += 1
        self.max_message_bytes = int(attached.max_message_bytes)
        self.step_timeout = attached.step_timeout_ms / 1000.0
        log.info(
            "attached to job %s task %s as %s (%d instances)",
            attached.job_id, attached.task, attached.connection_id, n,
        )
        # Every connection starts fresh episodes: the daemon discarded any cut by a reconnect.
        observations = self.stepper.reset(self.seed if self.stats.connections == 1 else None)
        self._new_episodes(np.arange(n))
        _check_observations(observations, "reset observation")
        await self._send(stream, environments_pb2.GameMessage(
            reset=environments_pb2.Reset(
                observations=observations.ravel().tolist(), episode_ids=self.episode_ids.tolist()
            )
        ))
        expected = 1
        while True:
            waited = self.stats.wait_seconds
            message = await self._recv(stream, self.action_timeout, f"waiting for ActionBatch {expected}")
            kind = message.WhichOneof("kind")
            if kind == "detached":
                self.stats.detached_reason = message.detached.reason
                log.info("detached: %s", message.detached.reason)
                return
            if kind != "actions":
                raise ProtocolError(f"Attach: expected `actions` or `detached`, the daemon sent `{kind}`")
            batch = message.actions
            if batch.batch != expected:
                raise ProtocolError(f"Attach: ActionBatch {batch.batch} arrived, {expected} was next")
            if len(batch.actions) != n:
                raise ProtocolError(f"Attach: ActionBatch {batch.batch} has {len(batch.actions)} actions for {n} instances")
            if expected > 1 and batch.policy_version != self.stats.policy_version:
                self.stats.update_wait_seconds += self.stats.wait_seconds - waited
                self.stats.updates_waited += 1
            self.stats.policy_version = int(batch.policy_version)
            before = time.perf_counter()
            steps = self.stepper.step(_actions(self.stepper, batch))
            took = time.perf_counter() - before
            if self.step_timeout and took > 0.5 * self.step_timeout and not self.warned_slow:
                self.warned_slow = True
                log.warning(
                    "stepping %d instances took %.3f s, more than half the daemon's step timeout of %.3f s",
                    n, took, self.step_timeout,
                )
            await self._send(stream, environments_pb2.GameMessage(step=self._step_batch(batch.batch, steps)))
            self.stats.batches += 1
            self.stats.steps += n
            expected += 1
            if self.max_steps is not None and self.stats.steps >= self.max_steps:
                return
            if self.deadline is not None and time.monotonic() >= self.deadline:
                return

    async def _send(self, stream: _Stream, message: environments_pb2.GameMessage) -> None:
        if self.max_message_bytes and message.ByteSize() > self.max_message_bytes:
            raise InputError(
                f"a {message.WhichOneof('kind')} message of {message.ByteSize()} bytes exceeds the daemon's "
                f"limit of {self.max_message_bytes} bytes: attach fewer instances per connection"
            )
        await stream.send(message)

    def _step_batch(self, batch: int, steps: Steps) -> environments_pb2.StepBatch:
        # One sum checks every number at once (NaN and infinities carry through it); only a sum
        # that is not finite (or overflowed) looks for the culprit.
        if not math.isfinite(float(steps.observations.sum(dtype=np.float64)) + float(steps.rewards.sum(dtype=np.float64))):
            self._check_finite(steps)
        ended = steps.terminated | steps.truncated
        self.returns += steps.rewards
        out = environments_pb2.StepBatch(batch=batch)
        add = out.steps.add
        for row, reward, episode_id in zip(steps.observations.tolist(), steps.rewards.tolist(), self.episode_ids.tolist()):
            step = add()
            step.observation.extend(row)
            step.reward = reward
            step.episode_id = episode_id
        if not ended.any():
            return out
        which = np.flatnonzero(ended)
        for k in which.tolist():
            step = out.steps[k]
            step.terminated = bool(steps.terminated[k])
            if steps.truncated[k]:
                step.truncated = True
                final = steps.final_observations[k]
                _check_observations(final.reshape(1, -1), "final observation", k)
                step.final_observation.extend(final.tolist())
            self.stats.episodes += 1
            self.stats.recent_returns.append(float(self.returns[k]))
            if self.on_episode is not None:
                self.on_episode(k, float(self.returns[k]), int(self.episode_ids[k]))
        self._new_episodes(which)
        return out

    @staticmethod
    def _check_finite(steps: Steps) -> None:
        """Raises InputError naming the first observation or reward that is not finite."""
        _check_observations(steps.observations, "observation")
        if not np.isfinite(steps.rewards).all():
            i = int(np.flatnonzero(~np.isfinite(steps.rewards))[0])
            raise InputError(f"instance {i}'s reward is {steps.rewards[i]}, not a finite number")


def _actions(stepper: Stepper, batch: environments_pb2.ActionBatch) -> list[int] | np.ndarray[Any, np.dtype[np.float32]]:
    spec = stepper.actions
    if isinstance(spec, DiscreteActions):
        out: list[int] = []
        for i, action in enumerate(batch.actions):
            if action.WhichOneof("kind") != "discrete":
                raise ProtocolError(f"ActionBatch {batch.batch}: action {i} is not discrete")
            if action.discrete >= spec.n:
                raise ProtocolError(f"ActionBatch {batch.batch}: action {i} is {action.discrete}, the space has {spec.n}")
            out.append(int(action.discrete))
        return out
    assert isinstance(spec, ContinuousActions)
    values = np.empty((stepper.instances, spec.dim), dtype=np.float32)
    for i, action in enumerate(batch.actions):
        if action.WhichOneof("kind") != "continuous" or len(action.continuous.values) != spec.dim:
            raise ProtocolError(f"ActionBatch {batch.batch}: action {i} is not a continuous vector of {spec.dim}")
        values[i] = action.continuous.values
    return values


def _check_observations(rows: np.ndarray[Any, np.dtype[np.float32]], what: str, first: int = 0) -> None:
    """Raises InputError naming the first number of `rows` that is not finite (row 0 is `first`)."""
    if not np.isfinite(rows).all():
        i, j = (int(k) for k in np.argwhere(~np.isfinite(rows))[0])
        raise InputError(f"instance {first + i}'s {what}[{j}] is {rows[i, j]}, not a finite number")


__all__ = ["AttachStats", "PROTOCOL_VERSION", "PrrError", "attach"]
