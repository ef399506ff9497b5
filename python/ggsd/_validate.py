"""Argument coercion and validation shared by the public wrappers.

Every public function of :mod:`ggsd.geom` (and the readers) funnels its arrays through these
helpers, so that the checks and their messages are the same everywhere: the argument's name, what
was expected and what was given.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ggsd.errors import GeomError, ShapeError

INT32_MIN = int(np.iinfo(np.int32).min)
INT32_MAX = int(np.iinfo(np.int32).max)


def to_numpy(value: Any) -> np.ndarray:
    """Returns ``value`` as a NumPy array (torch tensors are detached and moved to the CPU)."""
    if hasattr(value, "detach") and hasattr(
        value, "cpu"
    ):  # a torch.Tensor, without importing torch
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def check_shape(name: str, array: np.ndarray, shape: tuple[Optional[int], ...]) -> None:
    """Raises :class:`ShapeError` unless ``array.shape`` matches ``shape`` (``None`` = any)."""
    ok = array.ndim == len(shape) and all(
        want is None or want == got for want, got in zip(shape, array.shape)
    )
    if not ok:
        spelled = "(" + ", ".join("N" if s is None else str(s) for s in shape)
        spelled += ",)" if len(shape) == 1 else ")"
        raise ShapeError(f"{name} must have shape {spelled}, got {tuple(array.shape)}")


def float_array(
    name: str,
    value: Any,
    shape: tuple[Optional[int], ...],
    dtype: type = np.float32,
    *,
    finite: bool = True,
) -> np.ndarray:
    """A C-contiguous float array of ``dtype``; accepts any real floating or integer input."""
    array = to_numpy(value)
    check_shape(name, array, shape)
    if array.dtype == np.bool_ or not (
        np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)
    ):
        raise TypeError(f"{name} must be a real floating-point array, got dtype {array.dtype}")
    array = np.ascontiguousarray(array, dtype=dtype)
    if finite and array.size and not np.isfinite(array).all():
        bad = int(np.flatnonzero(~np.isfinite(array.reshape(-1)))[0])
        raise GeomError(
            f"{name} must be finite, found {array.reshape(-1)[bad]} at flat index {bad}"
        )
    return array


def int_array(
    name: str,
    value: Any,
    shape: tuple[Optional[int], ...],
    dtype: type = np.int64,
) -> np.ndarray:
    """A C-contiguous integer array of ``dtype``; floats are rejected, values range-checked."""
    array = to_numpy(value)
    check_shape(name, array, shape)
    if not np.issubdtype(array.dtype, np.integer) or array.dtype == np.bool_:
        raise TypeError(f"{name} must be an integer array, got dtype {array.dtype}")
    info = np.iinfo(dtype)
    if array.size and (array.min() < info.min or array.max() > info.max):
        raise GeomError(
            f"{name} values must fit {np.dtype(dtype).name} "
            f"({info.min}..{info.max}), got {array.min()}..{array.max()}"
        )
    return np.ascontiguousarray(array, dtype=dtype)


def positive(name: str, value: Any) -> float:
    """``value`` as a finite float > 0."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}") from None
    if not (np.isfinite(number) and number > 0):
        raise GeomError(f"{name} must be > 0, got {value}")
    return number


def positive_int(name: str, value: Any, *, minimum: int = 1, maximum: int = INT32_MAX) -> int:
    """``value`` as an int in ``minimum..=maximum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if not minimum <= int(value) <= maximum:
        raise GeomError(f"{name} must be in {minimum}..{maximum}, got {value}")
    return int(value)


def non_negative(name: str, value: Any) -> float:
    """``value`` as a finite float ≥ 0."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}") from None
    if not (np.isfinite(number) and number >= 0):
        raise GeomError(f"{name} must be finite and >= 0, got {value}")
    return number
