"""The demo's training workers end with the demo, even when it is killed with SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

# The parent: the demo's worker pool (or one with the watchdog alone), two busy workers whose
# pids it prints once both are running; then it waits to be killed.
PARENT = r"""
import concurrent.futures, functools, multiprocessing, os, sys, time
from ggsd.demo import end_with_parent, worker_pool

if sys.argv[1] == "demo":
    pool = worker_pool(2)
else:
    pool = concurrent.futures.ProcessPoolExecutor(
        2,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=functools.partial(end_with_parent, use_prctl=False),
        initargs=(os.getpid(),),
    )
pids = set()
while len(pids) < 2:  # both workers started and initialised
    pids.update(f.result() for f in [pool.submit(os.getpid) for _ in range(4)])
busy = [pool.submit(time.sleep, 600) for _ in range(2)]
print(" ".join(map(str, sorted(pids))), flush=True)
time.sleep(600)
"""


def _alive(pid: int) -> bool:
    """Running (a zombie, waiting for a reaper, counts as ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("mode", ["demo", "watchdog"])
def test_workers_end_when_the_parent_is_killed(mode: str) -> None:
    pids: list[int] = []
    with subprocess.Popen(
        [sys.executable, "-c", PARENT, mode], stdout=subprocess.PIPE, text=True
    ) as parent:
        try:
            line = parent.stdout.readline()  # type: ignore[union-attr]
            pids = [int(p) for p in line.split()]
            assert len(pids) == 2 and all(_alive(p) for p in pids)
            os.kill(parent.pid, signal.SIGKILL)
            parent.wait()
            deadline = time.monotonic() + 15.0  # the watchdog polls every 0.5 s
            while any(_alive(p) for p in pids) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert not any(_alive(p) for p in pids), f"workers {pids} outlived their parent"
        finally:
            if parent.poll() is None:
                parent.kill()
            for pid in pids:
                if _alive(pid):
                    os.kill(pid, signal.SIGKILL)
