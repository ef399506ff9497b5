"""Atomic file writing: every file ggsd writes appears complete or not at all.

A killed run never leaves a truncated checkpoint, feature file or cache behind: data goes to a
temporary file in the destination folder, is flushed to disk, and is renamed over the target
(``os.replace`` is atomic on POSIX and Windows).

Files that only ggsd writes (checkpoints, caches) can carry a SHA-256 of their content
(:func:`torch_save` with ``checksum=True``, :func:`verify_checksum` after loading), so a file
damaged on disk is reported instead of being read as wrong numbers.

Reading: :func:`safe_load` loads a ``torch.save`` file without executing code from it (every
reader of ggsd's and OpenScene's files goes through it), :func:`load_verified` also checks the
checksum.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pickle
import tempfile
from pathlib import Path
from typing import IO, Any, Callable, Iterator

from ggsd._types import PathLike


@contextlib.contextmanager
def atomic_open(path: PathLike, mode: str = "wb") -> Iterator[IO[Any]]:
    """Opens a temporary file beside ``path``; on success renames it to ``path``.

    On an exception the temporary file is removed and ``path`` is left untouched.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w', got {mode!r}")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        encoding = None if "b" in mode else "utf-8"
        with os.fdopen(fd, mode, encoding=encoding) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    """Writes ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as handle:
        handle.write(data)


def atomic_write_text(path: PathLike, text: str) -> None:
    """Writes ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_open(path, "w") as handle:
        handle.write(text)


def atomic_save(path: PathLike, writer: Callable[[IO[bytes]], None]) -> Path:
    """Calls ``writer(file)`` on a temporary binary file, then renames it to ``path``.

    Example: ``atomic_save(p, lambda f: np.save(f, array))``; :func:`torch_save` for torch.

    Returns:
        ``path`` as a :class:`Path`.
    """
    with atomic_open(path, "wb") as handle:
        writer(handle)
    return Path(path)


# --- checksums -------------------------------------------------------------------------------

#: The key under which :func:`torch_save` stores the SHA-256 of a dict payload.
CHECKSUM_KEY = "ggsd_sha256"


def _feed(hasher: Any, value: Any) -> None:
    """Feeds a canonical encoding of ``value`` (type tag, then content) to ``hasher``.

    The encoding depends only on what ``torch.load`` gives back (dict order included: pickle keeps
    insertion order), so the digest of a loaded payload equals the digest computed when saving.
    """
    import numpy as np
    import torch

    if isinstance(value, torch.Tensor):
        t = value.detach()
        hasher.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        if t.numel():
            raw = t.to("cpu").contiguous().reshape(-1).view(torch.uint8)
            hasher.update(raw.numpy().data)
    elif isinstance(value, np.ndarray):
        if value.dtype.hasobject:
            raise TypeError("cannot checksum an object array")
        hasher.update(f"A{value.dtype.str}{value.shape}".encode())
        hasher.update(np.ascontiguousarray(value).reshape(-1).view(np.uint8).data)
    elif isinstance(value, dict):
        hasher.update(f"D{len(value)}".encode())
        for key, item in value.items():
            _feed(hasher, key)
            _feed(hasher, item)
    elif isinstance(value, (list, tuple)):
        hasher.update(f"{'L' if isinstance(value, list) else 'U'}{len(value)}".encode())
        for item in value:
            _feed(hasher, item)
    elif isinstance(value, (bytes, bytearray)):
        hasher.update(f"B{len(value)}".encode())
        hasher.update(value)
    elif value is None or isinstance(value, (bool, int, float, str, np.generic)):
        text = repr(value.item() if isinstance(value, np.generic) else value)
        hasher.update(f"S{type(value).__name__}{len(text)}:{text}".encode())
    else:
        raise TypeError(f"cannot checksum a {type(value).__name__} (only plain data and arrays)")


def payload_digest(payload: Any) -> str:
    """Hex SHA-256 of a plain-data payload (tensors, arrays, dicts, lists, numbers, strings)."""
    hasher = hashlib.sha256()
    _feed(hasher, payload)
    return hasher.hexdigest()


def with_checksum(payload: dict[str, Any]) -> dict[str, Any]:
    """``payload`` plus :data:`CHECKSUM_KEY` = its :func:`payload_digest` (a new dict)."""
    if not isinstance(payload, dict):
        raise TypeError(f"only a dict payload can carry a checksum, got {type(payload).__name__}")
    if CHECKSUM_KEY in payload:
        raise ValueError(f"payload already has a {CHECKSUM_KEY!r} entry")
    return {**payload, CHECKSUM_KEY: payload_digest(payload)}


def verify_checksum(data: Any, path: PathLike, *, required: bool = False) -> Any:
    """Checks and strips the checksum :func:`torch_save` stored in a loaded dict.

    Args:
        data: what ``torch.load`` returned.
        path: the file it came from (named in errors).
        required: refuse a dict without a checksum (files only ggsd writes).

    Returns:
        ``data`` without :data:`CHECKSUM_KEY` (unchanged when it has none).

    Raises:
        DataError: the stored digest differs from the content (the file is damaged), or a
            required checksum is missing.
    """
    from ggsd.errors import DataError

    if not isinstance(data, dict) or CHECKSUM_KEY not in data:
        if required:
            raise DataError(f"{path}: has no {CHECKSUM_KEY} checksum (not written by ggsd?)")
        return data
    stored = data[CHECKSUM_KEY]
    payload = {k: v for k, v in data.items() if k != CHECKSUM_KEY}
    try:
        actual = payload_digest(payload)
    except TypeError as err:
        raise DataError(f"{path}: unexpected content: {err}") from None
    if stored != actual:
        raise DataError(
            f"{path}: checksum mismatch, the file is damaged (stored {str(stored)[:16]}…, "
            f"content {actual[:16]}…); delete it and recompute it or restore a copy"
        )
    return payload


def torch_save(obj: Any, path: PathLike, *, checksum: bool = False) -> Path:
    """``torch.save(obj, path)``, atomically; returns ``path`` as a :class:`Path`.

    Args:
        obj: what to save.
        path: the destination.
        checksum: store the SHA-256 of ``obj`` (a dict) under :data:`CHECKSUM_KEY`;
            :func:`verify_checksum` checks it after loading. ``torch.load`` checks no CRC, so
            without it a damaged file loads as wrong numbers.
    """
    import torch

    payload = with_checksum(obj) if checksum else obj
    return atomic_save(path, lambda handle: torch.save(payload, handle))


def _numpy_globals() -> list[Any]:
    """The NumPy callables that pickled arrays/scalars reference, under both module spellings.

    NumPy 2 pickles ``numpy._core.multiarray._reconstruct``; the published OpenScene files were
    written with NumPy 1 (``numpy.core.multiarray``). Nothing else is allowed.
    """
    import numpy as np

    try:
        from numpy._core import multiarray
    except ImportError:  # NumPy 1.x
        from numpy.core import multiarray  # type: ignore[no-redef]
    # ``bytes``: NumPy pickles the data of an empty array as ``bytes()`` (a GLOBAL call);
    # constructing bytes runs no code.
    out: list[Any] = [np.ndarray, np.dtype, bytes]
    for name in ("_reconstruct", "scalar"):
        obj = getattr(multiarray, name)
        out.append((obj, f"numpy.core.multiarray.{name}"))
        out.append((obj, f"numpy._core.multiarray.{name}"))
    # Unpickling a dtype instantiates its class (numpy.dtypes.Float64DType, …; NumPy ≥ 1.25),
    # which torch checks although the pickle never names it.
    dtypes = getattr(np, "dtypes", None)
    if dtypes is not None:
        for name in dir(dtypes):
            obj = getattr(dtypes, name)
            if isinstance(obj, type) and name.endswith("DType"):
                out.append(obj)
    return out


def safe_load(path: PathLike) -> Any:
    """Loads a ``torch.save`` file without executing code from it.

    ``torch.load(weights_only=True)`` with only NumPy's array/scalar/dtype reconstructors
    allowed. Tensors, NumPy arrays, numbers, strings, lists, tuples and dicts load; anything else
    (a class or a callable such as ``os.system`` in the pickle) is refused.

    Raises:
        DataError: the file is missing, truncated, not a torch file, or references a global that
            is not allowed. The message names the file.
    """
    import torch

    from ggsd.errors import DataError

    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no such file")
    if not hasattr(torch.serialization, "safe_globals"):  # added in torch 2.5/2.6
        raise DataError(f"{p}: reading it safely needs torch >= 2.6, found {torch.__version__}")
    try:
        with torch.serialization.safe_globals(_numpy_globals()):
            return torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        first = str(err).strip().splitlines()
        detail = next((line for line in first if "GLOBAL" in line or "global" in line), "")
        raise DataError(
            f"{p}: refused to load: the file is not plain data (weights_only): "
            f"{detail or type(err).__name__}"
        ) from None
    except Exception as err:  # torch.load of a damaged file raises many exception types
        raise DataError(f"{p}: cannot read torch file ({type(err).__name__}: {err})") from None


def load_verified(path: PathLike) -> Any:
    """:func:`safe_load`, then the check of the checksum ggsd writes into its files.

    Files without a checksum (OpenScene's published files) load as they are.

    Raises:
        DataError: unreadable (see :func:`safe_load`) or damaged (checksum mismatch).
    """
    return verify_checksum(safe_load(path), path)
