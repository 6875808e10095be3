"""The errors of prr-client: one base class, `PrrError`."""

from __future__ import annotations

import grpc
import grpc.aio


class PrrError(Exception):
    """Base of every error prr-client raises."""


class StatusError(PrrError):
    """The daemon answered with a gRPC status other than OK (or the connection failed).

    `code` is the gRPC status code, `details` the daemon's message (e.g. which field was wrong).
    """

    def __init__(self, code: grpc.StatusCode, details: str, what: str = "") -> None:
        self.code = code
        self.details = details
        self.what = what
        prefix = f"{what}: " if what else ""
        super().__init__(f"{prefix}{code.name}: {details}")

    @classmethod
    def from_rpc(cls, error: grpc.RpcError, what: str = "") -> StatusError:
        """Wraps a grpc.RpcError raised by a call (a grpc.Call, or grpc.aio's AioRpcError)."""
        code = grpc.StatusCode.UNKNOWN
        details = str(error)
        if isinstance(error, (grpc.Call, grpc.aio.AioRpcError)):
            code = error.code()
            details = error.details() or ""
        return cls(code, details, what)


class InputError(PrrError, ValueError):
    """Input rejected on the client before anything was sent (wrong shape, NaN, bad option)."""


class ProtocolError(PrrError):
    """The daemon broke the order of messages (e.g. an unexpected message or batch number)."""
