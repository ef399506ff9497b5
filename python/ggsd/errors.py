"""Exception types of ggsd.

* :class:`GeomError` (a ``ValueError``): invalid input to a geometry routine (NaN, out of range…).
* :class:`ShapeError` (a :class:`GeomError`): an array argument has the wrong shape.
* :class:`ConfigError` (a ``ValueError``): an invalid configuration key or value.
* :class:`DataError` (a ``RuntimeError``): a dataset file is missing, malformed or inconsistent.
* :class:`TrainingError` (a ``RuntimeError``): a run diverged (non-finite loss or weights) and
  was stopped.

Wrong dtypes raise the built-in ``TypeError``.
"""


class GeomError(ValueError):
    """Invalid input to a ggsd geometry routine (NaN, out of range, duplicate rows…)."""


class ShapeError(GeomError):
    """An array argument has the wrong shape."""


class ConfigError(ValueError):
    """An invalid configuration: unknown key, wrong type or out-of-range value."""


class DataError(RuntimeError):
    """A dataset file is missing, malformed, or inconsistent with its scene."""


class TrainingError(RuntimeError):
    """Training stopped: the loss or the weights became NaN/inf (the message says where)."""


__all__ = ["ConfigError", "DataError", "GeomError", "ShapeError", "TrainingError"]
