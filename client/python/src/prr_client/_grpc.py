"""Channels, tokens, and bidirectional streams with a timeout (sync, and on grpc.aio)."""

from __future__ import annotations

import asyncio
import ipaddress
import json
import os
import queue
import socket
import threading
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any, Generic, TypeVar, Union

import grpc
import grpc.aio

from .errors import PrrError, StatusError

TlsOption = Union[bool, str, "os.PathLike[str]"]
"""False: plaintext; True: TLS with the system's roots; a path: TLS trusting that CA PEM."""

# Large enough for a batch of many instances; the daemon states its own limit in `Attached`.
_MESSAGE_BYTES = 64 * 1024 * 1024

RETRY_ATTEMPTS = 3
"""Attempts of an action call in all (the first included), as the service config asks gRPC."""

# round_robin over every address of the target, and gRPC's own retries of the idempotent action
# calls on UNAVAILABLE (a replica that is down or draining): the next attempt goes to the next
# replica in the rotation.
SERVICE_CONFIG = json.dumps(
    {
        "loadBalancingConfig": [{"round_robin": {}}],
        "methodConfig": [
            {
                "name": [
                    {"service": "prr.v1.Policy", "method": "GetAction"},
                    {"service": "prr.v1.Policy", "method": "GetActions"},
                ],
                "retryPolicy": {
                    "maxAttempts": RETRY_ATTEMPTS,
                    "initialBackoff": "0.025s",
                    "maxBackoff": "0.1s",
                    "backoffMultiplier": 2,
                    "retryableStatusCodes": ["UNAVAILABLE"],
                },
            }
        ],
    }
)

M = TypeVar("M")
R = TypeVar("R")


def open_channel(addr: str, tls: TlsOption = False, tls_domain: str | None = None) -> grpc.Channel:
    """A channel to `addr` (`host:port`, `http://host:port` or `https://host:port`), or balanced
    over several replicas: a comma-separated list of them, or `dns:///host:port`."""
    target, options, credentials = _channel_args(addr, tls, tls_domain)
    if credentials is None:
        return grpc.insecure_channel(target, options=options)
    return grpc.secure_channel(target, credentials, options=options)


def open_aio_channel(addr: str, tls: TlsOption = False, tls_domain: str | None = None) -> grpc.aio.Channel:
    """`open_channel` on grpc.aio (call it inside the event loop that uses the channel)."""
    target, options, credentials = _channel_args(addr, tls, tls_domain)
    if credentials is None:
        return grpc.aio.insecure_channel(target, options=options)
    return grpc.aio.secure_channel(target, credentials, options=options)


def _channel_args(
    addr: str, tls: TlsOption, tls_domain: str | None
) -> tuple[str, list[tuple[str, int | str]], grpc.ChannelCredentials | None]:
    """The target, channel options and credentials (None: plaintext) of `open_channel`."""
    parts = [_strip_scheme(a.strip(), addr) for a in addr.split(",")] if "," in addr else [_strip_scheme(addr, addr)]
    if any(https for _, https in parts):
        if not all(https for _, https in parts):
            raise PrrError(f"bad address list {addr!r}: it mixes http:// and https:// replicas")
        if tls is False:
            tls = True
    hosts = [h for h, _ in parts]
    if len(hosts) > 1:
        target, first_name = _address_list(hosts, addr)
        # The replicas are reached by IP address; their certificate names the name given.
        if tls is not False and not tls_domain and first_name:
            tls_domain = first_name
    else:
        target = hosts[0]
    options: list[tuple[str, int | str]] = [
        ("grpc.max_send_message_length", _MESSAGE_BYTES),
        ("grpc.max_receive_message_length", _MESSAGE_BYTES),
        ("grpc.service_config", SERVICE_CONFIG),
        ("grpc.enable_retries", 1),
    ]
    if len(hosts) > 1:
        # gRPC's default authority of a list target is the whole list, commas and all, which
        # HTTP/2 servers refuse (RST_STREAM PROTOCOL_ERROR): the first replica's name stands in.
        options.append(("grpc.default_authority", hosts[0]))
    if tls_domain:
        options.append(("grpc.ssl_target_name_override", tls_domain))
    if tls is False:
        return target, options, None
    root: bytes | None = None
    if tls is not True:
        try:
            root = Path(tls).read_bytes()
        except OSError as e:
            raise PrrError(f"cannot read the TLS CA file {os.fspath(tls)}: {e}") from e
    return target, options, grpc.ssl_channel_credentials(root)


def _strip_scheme(part: str, addr: str) -> tuple[str, bool]:
    """`part` without `http://`/`https://` and a trailing slash, and whether it was https."""
    https = part.startswith("https://")
    if https:
        part = part[len("https://") :]
    elif part.startswith("http://"):
        part = part[len("http://") :]
    part = part.rstrip("/")
    if not part:
        raise PrrError(f"empty daemon address in {addr!r}")
    return part, https


def _address_list(hosts: list[str], addr: str) -> tuple[str, str | None]:
    """gRPC's static target of several replicas (`ipv4:a:1,b:2` or `ipv6:[a]:1,[b]:2`), each
    name resolved once, now; and the first name given (None if only IP addresses were)."""
    if any(h.startswith("dns:") for h in hosts):
        raise PrrError(f"bad address list {addr!r}: a dns:/// name stands alone, not in a list")
    if len(set(hosts)) != len(hosts):
        raise PrrError(f"bad address list {addr!r}: an address is there twice")
    resolved: list[str] = []
    first_name: str | None = None
    for h in hosts:
        host, sep, port = h.rpartition(":")
        if not sep or not host or not port.isdigit():
            raise PrrError(f"bad address {h!r} in {addr!r}: host:port")
        host = host.strip("[]")
        try:
            ip = ipaddress.ip_address(host)
        except ValueError:
            first_name = first_name or host
            try:
                ip = ipaddress.ip_address(socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)[0][4][0])
            except OSError as e:
                raise PrrError(f"cannot resolve {host!r} in {addr!r}: {e}") from e
        resolved.append(f"[{ip}]:{port}" if ip.version == 6 else f"{ip}:{port}")
    v6 = [r.startswith("[") for r in resolved]
    if any(v6) and not all(v6):
        raise PrrError(f"bad address list {addr!r}: it mixes IPv4 and IPv6 replicas (gRPC takes one kind a list)")
    return ("ipv6:" if all(v6) else "ipv4:") + ",".join(resolved), first_name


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


class AioBidiStream(Generic[M, R]):
    """One bidirectional call on grpc.aio, all on the caller's event loop: `send` writes a
    request, `recv(timeout)` reads a response.

    Unlike `BidiStream` there is no request-iterator thread and no watchdog thread: a round trip
    hands nothing between Python threads (measured with a game of 8 instances against prrd: about
    40% less CPU per batch and 9-10 context switches instead of 13-17; README, "Remote
    environments"). A timeout is a timer on the loop that cancels the call.
    """

    def __init__(self, method: Any, meta: tuple[tuple[str, str], ...]) -> None:
        self._requests: asyncio.Queue[M | _End] = asyncio.Queue()
        self._call: Any = method(self._request_iter(), metadata=meta)
        self._timed_out = False
        self._ended = False

    async def _request_iter(self) -> AsyncIterator[M]:
        while True:
            item = await self._requests.get()
            if isinstance(item, _End):
                return
            yield item

    async def send(self, message: M) -> None:
        """Queues one request: grpc.aio writes it while `recv` waits for the answer."""
        self._requests.put_nowait(message)

    def _expire(self) -> None:
        self._timed_out = True
        self._call.cancel()

    async def recv(self, timeout: float | None) -> R:
        """The next response; StreamEnded at an OK end, StatusError for a status, StreamTimeout."""
        if self._timed_out:
            raise StreamTimeout("the stream was cancelled after an earlier timeout")
        if self._ended:
            raise StreamEnded("the daemon ended the stream")
        timer = None if timeout is None else asyncio.get_running_loop().call_later(timeout, self._expire)
        try:
            message = await self._call.read()
        except asyncio.CancelledError:
            if self._timed_out:
                raise StreamTimeout(f"no message from the daemon within {timeout} s") from None
            raise
        except grpc.aio.AioRpcError as e:
            raise StatusError.from_rpc(e) from None
        finally:
            if timer is not None:
                timer.cancel()
        if message is grpc.aio.EOF:  # type: ignore[attr-defined]  # grpc-stubs lacks it
            self._ended = True
            raise StreamEnded("the daemon ended the stream")
        result: R = message
        return result

    def close(self) -> None:
        """Cancels the call (a no-op once it ended); idempotent."""
        self._call.cancel()
