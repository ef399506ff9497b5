"""The CPU allocator setting of ggsd's own processes (the CLI, the demo's workers, benchmarks).

PyTorch allocates CPU tensors with the C library's ``malloc`` and has no caching allocator on
the CPU. glibc serves every block above its mmap threshold (at most 32 MiB by default) with a
fresh ``mmap`` and returns it with ``munmap`` when freed, and gives freed heap memory above its
trim threshold back to the system. A training step creates and frees the same large tensors
every iteration (a 30k-voxel scene's (M, 512) head output is 62 MB; its gradients, the loss's
temporaries), so each of them is faulted in page by page again on every step; on a small VM
first-touched memory runs at a few GB/s, slower than the arithmetic on it.

:func:`retain_freed_memory` raises both thresholds, so large blocks come from the heap and freed
ones are reused by the next step instead of being returned and faulted in again. This is the
effect PyTorch's CPU performance guide gets from preloading jemalloc or tcmalloc, without a
preload. The cost: the process keeps the memory of its largest step until it exits (its peak
RSS is unchanged; ``free`` no longer lowers RSS). That suits a training or inference process,
not a library call inside someone else's program, so only ggsd's entry points call it; a user's
own script may call it too.

``GGSD_MALLOC=system`` leaves the C library's defaults (the function then does nothing).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

# mallopt's parameter numbers (glibc <malloc.h>).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

#: Blocks below this many bytes come from the heap (above: mmap, as before).
MMAP_THRESHOLD = 1 << 30
#: Free memory at the heap's top is returned to the system only above this many bytes (the
#: largest value ``mallopt``'s int takes).
TRIM_THRESHOLD = (1 << 31) - 1

_applied: bool | None = None


def retain_freed_memory() -> bool:
    """Serve large CPU allocations from the heap and keep freed memory for reuse (glibc).

    Idempotent and process-wide. Returns whether the setting is in effect: False with
    ``GGSD_MALLOC=system``, on a C library without glibc's ``mallopt`` (macOS, musl, Windows),
    or where ``mallopt`` refuses a value. Never raises.
    """
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if os.environ.get("GGSD_MALLOC", "").strip().lower() == "system" or not sys.platform.startswith(
        "linux"
    ):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    if not hasattr(libc, "gnu_get_libc_version"):  # mallopt's numbers are glibc's
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # Setting either threshold also turns off glibc's dynamic mmap threshold: a raised trim
    # threshold alone would leave every block above 128 KiB to mmap. Hence mmap first, and the
    # trim threshold only once that took.
    _applied = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
    return _applied


__all__ = ["MMAP_THRESHOLD", "TRIM_THRESHOLD", "retain_freed_memory"]
