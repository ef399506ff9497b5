"""The prepared GPU benchmark runs unchanged, at toy size on the CPU (``slow``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_bench_gpu_runs_unchanged_on_cpu(tmp_path: Path) -> None:
    """The prepared GPU benchmark's code path, at toy size on the CPU (no GPU needed)."""
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_gpu.py"
    out = tmp_path / "bench.json"
    done = subprocess.run(
        [sys.executable, str(script), "--device", "cpu", "--quick", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    results = json.loads(out.read_text())
    assert results["maps"]["rust_cpu_ms"] > 0 and results["maps"]["torch_device_ms"] > 0
    assert {"old", "new"} <= set(results["network"]["paths"])
    assert {"old_stage1", "new_stage1", "new_stage2"} <= set(results["steps"])
    assert results["stage2_over_stage1"] > 0
