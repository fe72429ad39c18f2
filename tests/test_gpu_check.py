"""benchmarks/gpu_check.py runs anywhere: without CUDA it says so in one line and exits 0."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


def test_gpu_check_without_cuda_says_so_and_exits_0():
    # CUDA_VISIBLE_DEVICES="" hides any GPU, so this holds on every machine
    environment = dict(os.environ, CUDA_VISIBLE_DEVICES="")
    done = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True, env=environment,
                          timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().startswith("no CUDA device:")
    assert len(done.stdout.strip().splitlines()) == 1
