"""`Policy`: actions from a served PRR model (prr.v1.Policy) for a game."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import grpc
import numpy as np
import numpy.typing as npt

from . import _convert
from ._grpc import RETRY_ATTEMPTS, BidiStream, StreamEnded, StreamTimeout, TlsOption, metadata, open_channel, read_token
from ._proto.prr.v1 import models_pb2, models_pb2_grpc, policy_pb2, policy_pb2_grpc
from .errors import InputError, PrrError, ProtocolError, StatusError


@dataclass(frozen=True)
class ActionResult:
    """One action: an int for a discrete action space, a float32 vector for a continuous one."""

    action: int | npt.NDArray[np.float32]
    log_prob: float
    version: int
    weights: tuple[float, ...]


@dataclass(frozen=True)
class ActionsResult:
    """Actions for a batch of observations, in their order.

    `actions` is int64 of shape (n,) for a discrete action space, float32 (n, dim) for a
    continuous one.
    """

    actions: npt.NDArray[Any]
    log_probs: npt.NDArray[np.float32]
    version: int
    weights: tuple[float, ...]


def _result(response: policy_pb2.GetActionResponse) -> ActionResult:
    return ActionResult(
        action=_convert.action_value(response.action),
        log_prob=float(response.log_prob),
        version=int(response.version),
        weights=tuple(float(w) for w in response.weights),
    )


class Policy:
    """A client of a daemon's Policy service, or of several serving replicas.

    `addr` is `host:port` (or `http://`/`https://host:port`); for replicas, several of them
    separated by commas (names resolved once, here) or `dns:///host:port` (gRPC's resolver: every
    address the name resolves to, re-resolved as gRPC does). Calls are balanced round-robin; gRPC
    retries GetAction and GetActions on the next replica when one is UNAVAILABLE (up to
    RETRY_ATTEMPTS attempts; these retries are gRPC's own and not visible here), and a session
    re-opens on another replica (counted in `stream_reopens`). `token` (or `token_file`) is sent
    as `authorization: Bearer`; `tls` is False, True (system roots) or a CA PEM path. With
    `check_input` (the default) observations are checked before sending: shape, finite values
    and the model's observation size (read once per model and version with Models.GetModel).
    """

    def __init__(
        self,
        addr: str,
        token: str | None = None,
        tls: TlsOption = False,
        *,
        token_file: str | os.PathLike[str] | None = None,
        tls_domain: str | None = None,
        timeout: float | None = 10.0,
        check_input: bool = True,
    ) -> None:
        self._channel = open_channel(addr, tls, tls_domain)
        self._meta = metadata(read_token(token, token_file))
        self._policy = policy_pb2_grpc.PolicyStub(self._channel)
        self._models = models_pb2_grpc.ModelsStub(self._channel)
        self._timeout = timeout
        self._check_input = check_input
        self._sizes: dict[tuple[str, int], int] = {}
        self.stream_reopens = 0
        """StreamActions sessions of this Policy opened again after they broke."""

    def __enter__(self) -> Policy:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Closes the channel."""
        self._channel.close()

    def observation_size(self, model: str, version: int = 0) -> int:
        """The model's observation size (Models.GetModel, cached)."""
        key = (model, version)
        if key not in self._sizes:
            try:
                response = self._models.GetModel(
                    models_pb2.GetModelRequest(name=model, version=version),
                    metadata=self._meta,
                    timeout=self._timeout,
                )
            except grpc.RpcError as e:
                raise StatusError.from_rpc(e, f"GetModel {model}") from None
            self._sizes[key] = int(response.observation_size)
        return self._sizes[key]

    def _size(self, model: str, version: int) -> int | None:
        return self.observation_size(model, version) if self._check_input else None

    def act(
        self,
        model: str,
        task: str,
        observation: Any,
        greedy: bool = False,
        seed: int | None = None,
        version: int = 0,
    ) -> ActionResult:
        """One action for one observation (GetAction)."""
        _check_common(model, task, seed, version)
        if self._check_input:
            row = _convert.observation_row(observation, self._size(model, version))
        else:
            row = np.asarray(observation, dtype=np.float32).ravel()
        request = policy_pb2.GetActionRequest(
            model=model, version=version, task=task, observation=row.tolist(), greedy=greedy, seed=seed
        )
        try:
            response = self._policy.GetAction(request, metadata=self._meta, timeout=self._timeout)
        except grpc.RpcError as e:
            raise StatusError.from_rpc(e, "GetAction") from None
        return _result(response)

    def act_many(
        self,
        model: str,
        task: str,
        observations: Any,
        greedy: bool = False,
        seed: int | None = None,
        version: int = 0,
    ) -> ActionsResult:
        """One action per row of `observations` (a 2-D array or a list of lists), one call."""
        _check_common(model, task, seed, version)
        if self._check_input:
            rows = _convert.observation_rows(observations, self._size(model, version))
        else:
            rows = np.atleast_2d(np.asarray(observations, dtype=np.float32))
        request = policy_pb2.GetActionsRequest(
            model=model,
            version=version,
            task=task,
            observations=rows.ravel().tolist(),
            greedy=greedy,
            seed=seed,
        )
        try:
            response = self._policy.GetActions(request, metadata=self._meta, timeout=self._timeout)
        except grpc.RpcError as e:
            raise StatusError.from_rpc(e, "GetActions") from None
        if len(response.actions) != rows.shape[0]:
            raise ProtocolError(f"GetActions: {rows.shape[0]} observations, {len(response.actions)} actions")
        values = [_convert.action_value(a) for a in response.actions]
        actions: npt.NDArray[Any]
        if values and isinstance(values[0], int):
            actions = np.asarray(values, dtype=np.int64)
        else:
            actions = np.stack([np.asarray(v, dtype=np.float32) for v in values])
        return ActionsResult(
            actions=actions,
            log_probs=np.asarray(response.log_probs, dtype=np.float32),
            version=int(response.version),
            weights=tuple(float(w) for w in response.weights),
        )

    def session(
        self,
        model: str,
        task: str,
        greedy: bool = False,
        version: int = 0,
        timeout: float | None = None,
    ) -> Session:
        """A StreamActions stream for a game loop (one per match): `with p.session(...) as s`."""
        _check_common(model, task, None, version)
        size = self._size(model, version)
        return Session(
            self._open_stream, model, task, greedy, version, size, timeout if timeout is not None else self._timeout, self
        )

    def _open_stream(self) -> BidiStream[policy_pb2.GetActionRequest, policy_pb2.GetActionResponse]:
        return BidiStream(self._policy.StreamActions, self._meta)


Stream = BidiStream[policy_pb2.GetActionRequest, policy_pb2.GetActionResponse]


class Session:
    """One StreamActions session: `act` sends a request and waits for its answer, in order.

    When the stream breaks with UNAVAILABLE (its replica died or drains) or ends before the
    answer, the session opens another stream (the channel puts it on another replica) and sends
    the unanswered request again: an action for an observation may be asked twice. At most
    RETRY_ATTEMPTS streams per request, counted in the Policy's `stream_reopens`.
    """

    def __init__(
        self,
        open_stream: Callable[[], Stream],
        model: str,
        task: str,
        greedy: bool,
        version: int,
        size: int | None,
        timeout: float | None,
        policy: Policy,
    ) -> None:
        self._open = open_stream
        self._stream = open_stream()
        self._policy = policy
        self._model = model
        self._task = task
        self._greedy = greedy
        self._version = version
        self._size = size
        self._timeout = timeout
        self._check = size is not None

    def __enter__(self) -> Session:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def act(self, observation: Any, seed: int | None = None) -> ActionResult:
        """The action for `observation`; a failed request ends the session with StatusError."""
        if seed is not None and seed < 0:
            raise InputError(f"seed must be a non-negative integer, got {seed}")
        if self._check:
            row = _convert.observation_row(observation, self._size)
        else:
            row = np.asarray(observation, dtype=np.float32).ravel()
        request = policy_pb2.GetActionRequest(
            model=self._model,
            version=self._version,
            task=self._task,
            observation=row.tolist(),
            greedy=self._greedy,
            seed=seed,
        )
        for attempt in range(1, RETRY_ATTEMPTS + 1):
            self._stream.send(request)
            try:
                return _result(self._stream.recv(self._timeout))
            except StatusError as e:
                if e.code != grpc.StatusCode.UNAVAILABLE or attempt == RETRY_ATTEMPTS:
                    raise StatusError(e.code, e.details, "StreamActions") from None
            except StreamEnded:
                if attempt == RETRY_ATTEMPTS:
                    raise ProtocolError("StreamActions: the daemon ended the stream before answering") from None
            except StreamTimeout as e:
                self.close()
                raise StatusError(grpc.StatusCode.DEADLINE_EXCEEDED, str(e), "StreamActions") from None
            self._stream.close()
            time.sleep(0.025 * 2 ** (attempt - 1))
            self._stream = self._open()
            self._policy.stream_reopens += 1
        raise AssertionError("unreachable: the last attempt returns or raises")

    def close(self) -> None:
        """Ends the stream."""
        self._stream.close()


def _check_common(model: str, task: str, seed: int | None, version: int) -> None:
    if not model:
        raise InputError("model is empty")
    if not task:
        raise InputError("task is empty")
    if seed is not None and not 0 <= seed < 2**64:
        raise InputError(f"seed must be in [0, 2^64), got {seed}")
    if not 0 <= version < 2**32:
        raise InputError(f"version must be in [0, 2^32), got {version}")


__all__ = ["RETRY_ATTEMPTS", "ActionResult", "ActionsResult", "Policy", "PrrError", "Session"]
