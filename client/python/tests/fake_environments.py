"""A fake prr.v1.Environments server, in Python, for the protocol tests of `attach`.

Each connection runs the next of the given scripts: `script(conn)` gets a `Conn` whose `recv`
returns the game's next message (with a timeout) and whose `send` queues the daemon's answer;
what the script records is checked by the tests. Scripts raise `Abort` to end the stream with a
status.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator
from concurrent import futures
from dataclasses import dataclass, field
from typing import Any

import grpc

from prr_client._proto.prr.v1 import environments_pb2 as pb
from prr_client._proto.prr.v1 import environments_pb2_grpc as pb_grpc

Script = Callable[["Conn"], None]


class Abort(Exception):
    """Ends the stream with `code` and `details`."""

    def __init__(self, code: grpc.StatusCode, details: str) -> None:
        super().__init__(details)
        self.code = code
        self.details = details


@dataclass
class Conn:
    """One Attach stream as the fake daemon sees it."""

    requests: Iterator[pb.GameMessage]
    metadata: dict[str, str]
    out: queue.Queue[pb.TrainerMessage | None] = field(default_factory=queue.Queue)
    received: list[pb.GameMessage] = field(default_factory=list)

    def recv(self, timeout: float = 5.0) -> pb.GameMessage:
        """The game's next message; AssertionError after `timeout` s or at the stream's end."""
        box: list[Any] = []
        done = threading.Event()

        def read() -> None:
            try:
                box.append(next(self.requests))
            except StopIteration:
                box.append(None)
            except Exception as e:  # noqa: BLE001 - reported to the script
                box.append(e)
            done.set()

        threading.Thread(target=read, daemon=True).start()
        if not done.wait(timeout):
            raise AssertionError(f"the game sent nothing within {timeout} s")
        item = box[0]
        if item is None or isinstance(item, Exception):
            raise AssertionError(f"the game's stream ended: {item!r}")
        self.received.append(item)
        return item

    def send(self, message: pb.TrainerMessage) -> None:
        """Queues a message to the game."""
        self.out.put(message)


class FakeEnvironments(pb_grpc.EnvironmentsServicer):
    """Runs `scripts[k]` for the k-th connection; records errors a script raised."""

    def __init__(self, scripts: list[Script]) -> None:
        self.scripts = scripts
        self.connections: list[Conn] = []
        self.failures: list[BaseException] = []
        self.lock = threading.Lock()

    def Attach(self, request_iterator: Iterator[pb.GameMessage], context: grpc.ServicerContext) -> Iterator[pb.TrainerMessage]:
        conn = Conn(request_iterator, dict(context.invocation_metadata()))
        with self.lock:
            index = len(self.connections)
            self.connections.append(conn)
        if index >= len(self.scripts):
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, f"fake: no script for connection {index}")
        result: list[BaseException | None] = []

        def run() -> None:
            try:
                self.scripts[index](conn)
                result.append(None)
            except BaseException as e:  # noqa: BLE001 - handed to the servicer thread
                result.append(e)
            conn.out.put(None)

        worker = threading.Thread(target=run, daemon=True)
        worker.start()
        while True:
            message = conn.out.get(timeout=30)
            if message is None:
                break
            yield message
        worker.join(timeout=5)
        error = result[0] if result else AssertionError("script did not finish")
        if isinstance(error, Abort):
            context.abort(error.code, error.details)
        if error is not None:
            self.failures.append(error)
            context.abort(grpc.StatusCode.INTERNAL, f"fake script failed: {error!r}")


class Server:
    """A grpc server with FakeEnvironments on an ephemeral port of 127.0.0.1."""

    def __init__(self, scripts: list[Script], port: int = 0) -> None:
        self.fake = FakeEnvironments(scripts)
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=8))
        pb_grpc.add_EnvironmentsServicer_to_server(self.fake, self.server)
        self.port = self.server.add_insecure_port(f"127.0.0.1:{port}")
        assert self.port, "could not bind the fake server"
        self.server.start()

    @property
    def addr(self) -> str:
        """host:port of the server."""
        return f"127.0.0.1:{self.port}"

    def stop(self) -> None:
        """Stops at once, cutting open streams."""
        self.server.stop(grace=None).wait(5)


def attached(request: pb.AttachRequest, **overrides: Any) -> pb.TrainerMessage:
    """The Attached answer to `request`."""
    fields: dict[str, Any] = dict(
        protocol_version=1,
        job_id=request.job_id or "7",
        task=request.task or "cartpole",
        connection_id="c1",
        instances=request.instances,
        step_timeout_ms=10_000,
        max_message_bytes=16 << 20,
    )
    fields.update(overrides)
    return pb.TrainerMessage(attached=pb.Attached(**fields))


def actions(batch: int, values: list[int], policy_version: int = 0) -> pb.TrainerMessage:
    """An ActionBatch of discrete actions."""
    from prr_client._proto.prr.v1 import common_pb2

    return pb.TrainerMessage(
        actions=pb.ActionBatch(
            batch=batch, actions=[common_pb2.Action(discrete=v) for v in values], policy_version=policy_version
        )
    )


def detached(reason: str) -> pb.TrainerMessage:
    """The Detached message."""
    return pb.TrainerMessage(detached=pb.Detached(reason=reason))
