"""Checks and conversions between numpy arrays and prr.v1 messages."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from ._proto.prr.v1 import common_pb2
from .errors import InputError, ProtocolError

FloatArray = npt.NDArray[np.float32]


def observation_row(observation: Any, size: int | None, what: str = "observation") -> FloatArray:
    """One observation as a 1-D float32 array, checked: 1-D, non-empty, finite, `size` long."""
    try:
        row = np.asarray(observation, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise InputError(f"{what} is not a sequence of numbers: {e}") from e
    if row.ndim != 1:
        raise InputError(f"{what} must be 1-D (one observation), got shape {row.shape}")
    if row.size == 0:
        raise InputError(f"{what} is empty")
    if size is not None and row.size != size:
        raise InputError(f"{what} has {row.size} numbers, the model takes {size}")
    check_finite(row, what)
    return row


def observation_rows(observations: Any, size: int | None, what: str = "observations") -> FloatArray:
    """Many observations as a 2-D float32 array, checked like `observation_row` row by row."""
    if isinstance(observations, (list, tuple)):
        lengths = {len(r) if hasattr(r, "__len__") else -1 for r in observations}
        if len(lengths) > 1:
            raise InputError(f"{what} rows differ in length: {sorted(lengths)}")
    try:
        rows = np.asarray(observations, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise InputError(f"{what} is not a 2-D array of numbers: {e}") from e
    if rows.ndim != 2:
        raise InputError(f"{what} must be 2-D (one row per observation), got shape {rows.shape}")
    if rows.shape[0] == 0 or rows.shape[1] == 0:
        raise InputError(f"{what} is empty (shape {rows.shape})")
    if size is not None and rows.shape[1] != size:
        raise InputError(f"{what} rows have {rows.shape[1]} numbers, the model takes {size}")
    check_finite(rows, what)
    return rows


def check_finite(array: FloatArray, what: str) -> None:
    """InputError naming the first non-finite entry of `array`."""
    bad = ~np.isfinite(array)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        where = ", ".join(str(i) for i in index)
        raise InputError(f"{what}[{where}] is {array[index]}, not a finite number")


def action_value(action: common_pb2.Action) -> int | FloatArray:
    """An Action message as an int (discrete) or a float32 vector (continuous)."""
    kind = action.WhichOneof("kind")
    if kind == "discrete":
        return int(action.discrete)
    if kind == "continuous":
        return np.asarray(action.continuous.values, dtype=np.float32)
    raise ProtocolError("the daemon sent an action with neither `discrete` nor `continuous` set")
