"""Independent CPU tasks on PyTorch's own OpenMP threads, one task list per thread.

A sparse convolution's chunks are small matmuls and gathers (a few hundred rows each). ATen and
MKL split each of them across the intra-op threads, and at that size the split gains little:
two threads run a chunk about 1.4× as fast as one. Running disjoint chunk lists side by side,
one per thread, each op single-threaded, scales with the threads instead.

:func:`run_parts` does that inside one OpenMP parallel region of the runtime PyTorch already
loaded (``GOMP_parallel``, the GNU OpenMP entry point that libgomp and Intel's libiomp5 both
export), called through ``ctypes``: the region's threads are the ones ATen's own parallel ops
run on, so no other thread competes with them. (A separate thread pool does: after each
parallel op an OpenMP worker keeps spinning on its core for a while, waiting for the next
region, and a pool thread started then waits for that core.) Inside the region each thread
calls back into Python for its part; ATen runs every op inline there (``at::parallel_for``
does not nest) and MKL single-threaded (each part sets its thread's MKL setting to one), and
ctypes releases the GIL around the region, which each op releases again while it computes.

Invariants:

* Part ``i`` gets ``items[i::n]`` for ``n = parallel_parts(len(items))``: which thread computes
  an item depends only on the thread count, so a result assembled from the parts in part order
  is reproducible at a fixed thread count.
* Parts run with gradients and autocast off: the callers are autograd functions' passes that
  cast their operands explicitly.
* Without an OpenMP runtime exporting ``GOMP_parallel`` (PyTorch built with another parallel
  backend), inside a parallel region, or at one thread, ``fn`` runs once here with all items.
"""

from __future__ import annotations

import ctypes
import functools
import os
from typing import Callable, Optional, Sequence, TypeVar

import torch

T = TypeVar("T")
R = TypeVar("R")

_CALLBACK = ctypes.CFUNCTYPE(None, ctypes.c_void_p)


class _OpenMP:
    """The loaded OpenMP runtime's ``GOMP_parallel`` and thread queries."""

    def __init__(self, library: ctypes.CDLL) -> None:
        self.parallel = library.GOMP_parallel
        self.parallel.argtypes = [_CALLBACK, ctypes.c_void_p, ctypes.c_uint, ctypes.c_uint]
        self.parallel.restype = None
        self.thread_num = library.omp_get_thread_num
        self.thread_num.restype = ctypes.c_int
        self.in_parallel = library.omp_in_parallel
        self.in_parallel.restype = ctypes.c_int


def _mapped_libraries() -> list[str]:
    """Paths of the shared libraries mapped into this process (Linux; else none)."""
    try:
        with open("/proc/self/maps") as maps:
            return sorted({line.split()[-1] for line in maps if ".so" in line})
    except OSError:
        return []


def _find_openmp() -> Optional[_OpenMP]:
    """The OpenMP runtime already mapped into this process (PyTorch's), or None."""
    if "OpenMP" not in torch.__config__.parallel_info():
        return None
    for path in _mapped_libraries():
        # libgomp.so.1, a wheel's renamed libgomp-<hash>.so.1, Intel's libiomp5.so
        name = os.path.basename(path)
        if not (name.startswith("libgomp") or name.startswith("libiomp")) or ".so" not in name:
            continue
        try:
            # RTLD_NOLOAD: the mapped copy itself, never a second runtime.
            library = ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_LOCAL)
            return _OpenMP(library)
        except (OSError, AttributeError):
            continue
    return None


@functools.cache
def _openmp() -> Optional[_OpenMP]:
    return _find_openmp()


@functools.cache
def _mkl_local_threads() -> Optional[Callable[[int], int]]:
    """MKL's ``MKL_Set_Num_Threads_Local`` (C interface) in the mapped PyTorch, or None.

    It returns the calling thread's setting before the call (0: none, the process-wide one
    applies). A part sets its thread's to one: ``torch.set_num_threads`` turns MKL's dynamic
    adjustment off, and MKL then runs its threaded kernels inside a part: slower there than
    its single-threaded ones, and rounded differently from them.
    """
    for path in _mapped_libraries():
        name = os.path.basename(path)
        if "torch" not in name and "mkl" not in name:
            continue
        try:
            library = ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_LOCAL)
            setter = library.MKL_Set_Num_Threads_Local
        except (OSError, AttributeError):
            continue
        setter.argtypes = [ctypes.c_int]
        setter.restype = ctypes.c_int
        return setter
    return None


def parallel_parts(num_items: int) -> int:
    """How many parts :func:`run_parts` splits ``num_items`` items into here (1: no split)."""
    threads = torch.get_num_threads()
    if threads < 2 or num_items < 2:
        return 1
    openmp = _openmp()
    if openmp is None or openmp.in_parallel():
        return 1
    return min(threads, num_items)


def run_parts(fn: Callable[[int, Sequence[T]], R], items: Sequence[T]) -> list[R]:
    """``[fn(i, items[i::n]) for i in range(n)]``, the parts on ``n`` OpenMP threads at once.

    ``n = parallel_parts(len(items))``; with one part ``fn`` runs here, at the caller's thread
    count, with the caller's gradient mode. ``fn`` must not write what another part reads or
    writes (disjoint output rows, or a result per part that the caller combines). The first
    part's exception (by part index) is raised here after every part has finished.
    """
    n = parallel_parts(len(items))
    if n == 1:
        return [fn(0, items)]
    openmp = _openmp()
    assert openmp is not None
    results: list[Optional[R]] = [None] * n
    errors: list[Optional[BaseException]] = [None] * n
    ran = [False] * n

    mkl_threads = _mkl_local_threads()

    def run(part: int) -> None:
        # This thread's MKL calls single-threaded for the part, its own setting restored after
        # (torch.set_num_threads sets the calling thread's; 0 is none: the process-wide one).
        previous = mkl_threads(1) if mkl_threads is not None else 0
        try:
            with torch.no_grad(), torch.autocast("cpu", enabled=False):
                results[part] = fn(part, items[part::n])
        except BaseException as error:  # a ctypes callback cannot raise: carried out
            errors[part] = error
        finally:
            if mkl_threads is not None:
                mkl_threads(previous)
        ran[part] = True

    def body(_: Optional[int]) -> None:
        part = openmp.thread_num()
        if part < n:  # a runtime may give more threads than asked (or fewer: below)
            run(part)

    callback = _CALLBACK(body)  # referenced until the region returns
    openmp.parallel(callback, None, n, 0)
    for part in range(n):
        if not ran[part]:  # the runtime ran fewer threads (OMP_THREAD_LIMIT, OMP_DYNAMIC)
            run(part)
    for error in errors:
        if error is not None:
            raise error
    return results  # type: ignore[return-value]
