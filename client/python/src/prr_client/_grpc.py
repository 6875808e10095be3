"""Channels, tokens and the background reader that gives bidirectional streams a timeout."""

from __future__ import annotations

import os
import queue
import threading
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

    grpc's response iterator has no timeout of its own, so a thread reads it into a queue.
    """

    def __init__(self, method: grpc.StreamStreamMultiCallable[M, R], meta: tuple[tuple[str, str], ...]) -> None:
        self._requests: queue.Queue[M | _End] = queue.Queue()
        self._responses: queue.Queue[R | _End | grpc.RpcError] = queue.Queue()
        self._call = method(self._request_iter(), metadata=meta)
        self._reader = threading.Thread(target=self._read, name="prr-client-stream", daemon=True)
        self._reader.start()
        self._closed = False

    def _request_iter(self) -> Iterator[M]:
        while True:
            item = self._requests.get()
            if isinstance(item, _End):
                return
            yield item

    def _read(self) -> None:
        try:
            for response in self._call:
                self._responses.put(response)
        except grpc.RpcError as e:
            self._responses.put(e)
            return
        self._responses.put(_END)

    def send(self, message: M) -> None:
        """Queues one request."""
        self._requests.put(message)

    def recv(self, timeout: float | None) -> R:
        """The next response; StreamEnded at an OK end, StatusError for a status, StreamTimeout."""
        try:
            item = self._responses.get(timeout=timeout)
        except queue.Empty:
            raise StreamTimeout(f"no message from the daemon within {timeout} s") from None
        if isinstance(item, _End):
            self._responses.put(item)  # later calls see the end too
            raise StreamEnded("the daemon ended the stream")
        if isinstance(item, grpc.RpcError):
            self._responses.put(item)
            raise StatusError.from_rpc(item)
        return item

    def close(self) -> None:
        """Half-closes the request side and cancels the call; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._requests.put(_END)
        self._call.cancel()  # type: ignore[no-untyped-call]  # grpc-stubs leaves it untyped
        self._reader.join(timeout=5.0)
