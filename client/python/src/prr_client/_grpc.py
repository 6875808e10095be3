"""Channels, tokens and the background reader that gives bidirectional streams a timeout."""

from __future__ import annotations

import os
import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Generic, TypeVar, Union

import grpc

from .errors import PrrError, StatusError

TlsOption = Union[bool, str, "os.PathLike[str]"]
"""False: plaintext; True: TLS with the system's roots; a path: TLS trusting that CA PEM."""

# Large enough for a batch of many instances; the daemon states its own limit in `Attached`.
_MESSAGE_BYTES = 64 * 1024 * 1024

M = TypeVar("M")
R = TypeVar("R")


def open_channel(addr: str, tls: TlsOption = False, tls_domain: str | None = None) -> grpc.Channel:
    """A channel to `addr` (`host:port`, `http://host:port` or `https://host:port`)."""
    target = addr
    if target.startswith("https://"):
        target = target[len("https://") :]
        if tls is False:
            tls = True
    elif target.startswith("http://"):
        target = target[len("http://") :]
    target = target.rstrip("/")
    if not target:
        raise PrrError(f"empty daemon address {addr!r}")
    options: list[tuple[str, int | str]] = [
        ("grpc.max_send_message_length", _MESSAGE_BYTES),
        ("grpc.max_receive_message_length", _MESSAGE_BYTES),
    ]
    if tls_domain:
        options.append(("grpc.ssl_target_name_override", tls_domain))
    if tls is False:
        return grpc.insecure_channel(target, options=options)
    root: bytes | None = None
    if tls is not True:
        try:
            root = Path(tls).read_bytes()
        except OSError as e:
            raise PrrError(f"cannot read the TLS CA file {os.fspath(tls)}: {e}") from e
    return grpc.secure_channel(target, grpc.ssl_channel_credentials(root), options=options)


def read_token(token: str | None, token_file: str | os.PathLike[str] | None) -> str | None:
    """The token given, or the trimmed contents of `token_file`."""
    if token is not None and token_file is not None:
        raise PrrError("give a token or a token file, not both")
    if token_file is not None:
        try:
            text = Path(token_file).read_text().strip()
        except OSError as e:
            raise PrrError(f"cannot read the token file {os.fspath(token_file)}: {e}") from e
        if not text:
            raise PrrError(f"the token file {os.fspath(token_file)} is empty")
        return text
    return token


def metadata(token: str | None) -> tuple[tuple[str, str], ...]:
    """Call metadata carrying the token as `authorization: Bearer`."""
    return (("authorization", f"Bearer {token}"),) if token else ()


class _End:
    """Marks the end of a queue's stream."""


_END = _End()


class StreamTimeout(PrrError):
    """No message arrived on a stream within the timeout."""


class StreamEnded(PrrError):
    """The daemon ended the stream with OK."""


class BidiStream(Generic[M, R]):
    """One bidirectional call: `send` queues a request, `recv(timeout)` waits for a response.

    grpc's response iterator has no timeout of its own: a watchdog thread cancels the call when
    a `recv` waits past its timeout (checked every 50 ms), so the hot path reads the iterator
    directly, without a hand-off between threads.
    """

    _WATCH_INTERVAL = 0.05

    def __init__(self, method: grpc.StreamStreamMultiCallable[M, R], meta: tuple[tuple[str, str], ...]) -> None:
        self._requests: queue.Queue[M | _End] = queue.Queue()
        self._call = method(self._request_iter(), metadata=meta)
        self._responses = iter(self._call)
        self._deadline: float | None = None
        self._timed_out = threading.Event()
        self._stopped = threading.Event()
        self._ended = False
        self._watchdog = threading.Thread(target=self._watch, name="prr-client-watchdog", daemon=True)
        self._watchdog.start()
        self._closed = False

    def _request_iter(self) -> Iterator[M]:
        while True:
            item = self._requests.get()
            if isinstance(item, _End):
                return
            yield item

    def _watch(self) -> None:
        while not self._stopped.wait(self._WATCH_INTERVAL):
            deadline = self._deadline
            if deadline is not None and time.monotonic() > deadline:
                self._timed_out.set()
                self._call.cancel()  # type: ignore[no-untyped-call]  # grpc-stubs leaves it untyped
                return

    def send(self, message: M) -> None:
        """Queues one request."""
        self._requests.put(message)

    def recv(self, timeout: float | None) -> R:
        """The next response; StreamEnded at an OK end, StatusError for a status, StreamTimeout."""
        if self._timed_out.is_set():
            raise StreamTimeout("the stream was cancelled after an earlier timeout")
        if self._ended:
            raise StreamEnded("the daemon ended the stream")
        self._deadline = None if timeout is None else time.monotonic() + timeout
        try:
            return next(self._responses)
        except StopIteration:
            self._ended = True
            raise StreamEnded("the daemon ended the stream") from None
        except grpc.RpcError as e:
            if self._timed_out.is_set():
                raise StreamTimeout(f"no message from the daemon within {timeout} s") from None
            raise StatusError.from_rpc(e) from None
        finally:
            self._deadline = None

    def close(self) -> None:
        """Half-closes the request side and cancels the call; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stopped.set()
        self._requests.put(_END)
        self._call.cancel()  # type: ignore[no-untyped-call]  # grpc-stubs leaves it untyped
        self._watchdog.join(timeout=5.0)
