"""Argument coercion and validation shared by the public wrappers.

Every public function of :mod:`ggsd.geom` (and the readers) funnels its arrays through these
helpers, so that the checks and their messages are the same everywhere: the argument's name, what
was expected and what was given.
"""

from __future__ import annotations

import numbers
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


def _spelled(shape: tuple[Optional[int], ...]) -> str:
    """``(N, 3)``-style spelling of a shape (``None`` = ``N``)."""
    spelled = "(" + ", ".join("N" if s is None else str(s) for s in shape)
    return spelled + (",)" if len(shape) == 1 else ")")


def check_shape(name: str, array: np.ndarray, shape: tuple[Optional[int], ...]) -> None:
    """Raises :class:`ShapeError` unless ``array.shape`` matches ``shape`` (``None`` = any)."""
    ok = array.ndim == len(shape) and all(
        want is None or want == got for want, got in zip(shape, array.shape)
    )
    if not ok:
        raise ShapeError(f"{name} must have shape {_spelled(shape)}, got {tuple(array.shape)}")


def _array(name: str, value: Any, shape: tuple[Optional[int], ...]) -> np.ndarray:
    """:func:`to_numpy`, with a ragged nested sequence reported as such (not NumPy's message)."""
    try:
        array = to_numpy(value)
    except ValueError:
        raise ShapeError(
            f"{name} must be an {_spelled(shape)} array, got a ragged sequence"
        ) from None
    if array.dtype == object:
        raise TypeError(f"{name} must be an {_spelled(shape)} numeric array, got dtype object")
    return array


def float_array(
    name: str,
    value: Any,
    shape: tuple[Optional[int], ...],
    dtype: type = np.float32,
    *,
    finite: bool = True,
) -> np.ndarray:
    """A C-contiguous float array of ``dtype``; accepts any real floating or integer input."""
    array = _array(name, value, shape)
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
    array = _array(name, value, shape)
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


def check_finite_tensor(name: str, tensor: Any) -> None:
    """Raises :class:`GeomError` unless every value of a torch tensor (or array) is finite.

    The first non-finite value and its flat index are named; the check runs on the tensor's
    device (no copy to the host unless a value is bad).
    """
    if hasattr(tensor, "isfinite") and hasattr(tensor, "detach"):  # torch, without importing it
        bad = ~tensor.detach().isfinite()
        if bool(bad.any()):
            index = int(bad.reshape(-1).nonzero()[0, 0])
            value = float(tensor.detach().reshape(-1)[index])
            raise GeomError(f"{name} must be finite, found {value} at flat index {index}")
        return
    array = to_numpy(tensor)
    if array.size and not np.isfinite(array).all():
        index = int(np.flatnonzero(~np.isfinite(array.reshape(-1)))[0])
        raise GeomError(
            f"{name} must be finite, found {array.reshape(-1)[index]} at flat index {index}"
        )


def boolean(name: str, value: Any) -> bool:
    """``value`` as a bool: only ``True``/``False`` (or NumPy bools) are accepted, not 0/1."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a bool, got {type(value).__name__}")
    return bool(value)


def real(
    name: str,
    value: Any,
    *,
    low: Optional[float] = None,
    high: Optional[float] = None,
    low_open: bool = False,
    high_open: bool = False,
    infinite: bool = False,
) -> float:
    """``value`` as a float in a range: the one check of every scalar option.

    Args:
        name: the argument's name, for the messages.
        value: a real number (Python or NumPy int/float); bools, strings, None and arrays are
            a ``TypeError``.
        low: the lower bound (``None``: unbounded below).
        high: the upper bound (``None``: unbounded above).
        low_open: whether ``low`` itself is excluded (``> low`` rather than ``>= low``).
        high_open: whether ``high`` itself is excluded.
        infinite: whether ``±inf`` is accepted (within the bounds); NaN never is.

    Raises:
        TypeError: not a real number. GeomError: NaN, inf (unless ``infinite``), out of range.
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    number = float(value)
    if np.isnan(number) or (np.isinf(number) and not infinite):
        raise GeomError(f"{name} must be finite, got {value}")
    too_low = low is not None and (number <= low if low_open else number < low)
    too_high = high is not None and (number >= high if high_open else number > high)
    if too_low or too_high:
        if high is None:
            wanted = f"{'>' if low_open else '>='} {low:g}"
        elif low is None:
            wanted = f"{'<' if high_open else '<='} {high:g}"
        else:
            wanted = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise GeomError(f"{name} must be {wanted}, got {value}")
    return number


def positive(name: str, value: Any) -> float:
    """``value`` as a finite float > 0 (:func:`real`)."""
    return real(name, value, low=0.0, low_open=True)


def non_negative(name: str, value: Any) -> float:
    """``value`` as a finite float ≥ 0 (:func:`real`)."""
    return real(name, value, low=0.0)


def integer(name: str, value: Any, *, minimum: int, maximum: int) -> int:
    """``value`` as an int in ``minimum..=maximum``; bools and floats are a ``TypeError``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if not minimum <= int(value) <= maximum:
        raise GeomError(f"{name} must be in {minimum}..{maximum}, got {value}")
    return int(value)


def positive_int(name: str, value: Any, *, minimum: int = 1, maximum: int = INT32_MAX) -> int:
    """``value`` as an int in ``minimum..=maximum`` (:func:`integer`; default 1..INT32_MAX)."""
    return integer(name, value, minimum=minimum, maximum=maximum)
