"""prr-client: the Python client of prrd.

- `Policy`: actions from served PRR models (prr.v1.Policy): `act`, `act_many`, `session`; one
  daemon, or several replicas (balanced round-robin, retried on another).
- `attach`: a Gymnasium environment as the remote environment of a training job
  (prr.v1.Environments.Attach).
"""

from __future__ import annotations

__version__ = "0.1.0"

from .errors import InputError, PrrError, ProtocolError, StatusError
from .policy import RETRY_ATTEMPTS, ActionResult, ActionsResult, Policy, Session
from .remote import PROTOCOL_VERSION, AttachStats, attach

__all__ = [
    "PROTOCOL_VERSION",
    "RETRY_ATTEMPTS",
    "ActionResult",
    "ActionsResult",
    "AttachStats",
    "InputError",
    "Policy",
    "PrrError",
    "ProtocolError",
    "Session",
    "StatusError",
    "__version__",
    "attach",
]
