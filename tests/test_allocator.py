"""ggsd.allocator: large blocks from the heap after retain_freed_memory (glibc), opt-out honoured.

Each case runs in a fresh interpreter: the setting is process-wide and cannot be undone.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="the setting is glibc's (Linux)"
)

# Prints whether the setting took and how many mmapped blocks (mallinfo2().hblks) a 40 MB
# array adds: 1 with glibc's defaults (above its 32 MiB maximum dynamic threshold), 0 from the heap.
_PROBE = """
import ctypes, json, sys
import numpy as np
from ggsd.allocator import retain_freed_memory

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
applied = retain_freed_memory() if sys.argv[1] == "apply" else None
again = retain_freed_memory() if sys.argv[1] == "apply" else None
before = libc.mallinfo2().hblks
block = np.ones(40 * 2**20 // 8)
during = libc.mallinfo2().hblks
print(json.dumps({"applied": applied, "again": again, "mmapped": during - before}))
"""


def _probe(mode: str, **env: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, mode],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, **env},
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _has_mallinfo2() -> bool:
    import ctypes

    try:
        return hasattr(ctypes.CDLL("libc.so.6"), "mallinfo2")
    except OSError:
        return False


pytestmark = [
    pytestmark,
    pytest.mark.skipif(not _has_mallinfo2(), reason="needs glibc >= 2.33 (mallinfo2)"),
]


def test_default_malloc_maps_a_large_block():
    assert _probe("none")["mmapped"] == 1


def test_retained_memory_serves_large_blocks_from_the_heap():
    result = _probe("apply")
    assert result["applied"] is True and result["again"] is True
    assert result["mmapped"] == 0


def test_ggsd_malloc_system_leaves_the_defaults():
    result = _probe("apply", GGSD_MALLOC="system")
    assert result["applied"] is False
    assert result["mmapped"] == 1
