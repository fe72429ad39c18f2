"""Whole-process timing of ``etmvs`` against the authors' implementation, alternating in one run.

Every run is a fresh child process (imports, start-up, loading, work, writing: what a user
waits for). The two commands alternate (ours, theirs, ours, theirs, ...) so that a change in
the machine's load lands on both; the ratio reported is the median of the per-pair ratios, and
every time is printed. Peak memory is the child's peak resident set (``ru_maxrss``); CPU
seconds (user + system) are printed beside the wall time, as a check on a shared machine,
where the wall time of a run also measures what else was running.
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
BASELINE = SHARED / "baseline"
FIXTURES = SHARED / "reference" / "fixtures"


@dataclass(frozen=True)
class Run:
    seconds: float
    peak_gb: float
    cpu_seconds: float


def baseline_missing_reason() -> str | None:
    """Why the side-by-side benchmark cannot run here, or None when it can."""
    if not (BASELINE / "depth_once.py").is_file() or not (BASELINE / "ETMVSNet").is_dir():
        return f"the authors' implementation is not at {BASELINE} (it sits in ../shared beside a development checkout)"
    missing = [name for name in ("plyfile", "PIL", "sklearn") if _missing(name)]
    if missing:
        return f"the baseline needs {', '.join(missing)}: pip install plyfile pillow scikit-learn"
    return None


def _missing(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is None


def run_child(command: Sequence[str], env: dict[str, str] | None = None) -> Run:
    """Seconds and peak RSS (GB) of one child process; exits with its command line if it fails."""
    start = time.perf_counter()
    pid = os.fork()
    if pid == 0:
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)
            os.dup2(devnull, 2)
            os.execve(command[0], list(command), env if env is not None else os.environ.copy())
        finally:
            os._exit(127)
    _, status, usage = os.wait4(pid, 0)
    seconds = time.perf_counter() - start
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"failed (exit {os.waitstatus_to_exitcode(status)}): {' '.join(command)}")
    return Run(seconds, usage.ru_maxrss / 1024**2, usage.ru_utime + usage.ru_stime)  # ru_maxrss: KiB on Linux


def alternate(ours: Sequence[str], theirs: Sequence[str], repeats: int, label: str,
              ours_env: dict[str, str] | None = None, after_each=None) -> tuple[list[Run], list[Run]]:
    """Run ``ours`` and ``theirs`` alternately ``repeats`` times each, printing every time.

    ``after_each(side, index)`` (side ``"ours"`` or ``"theirs"``) runs after each child, outside
    the timing (e.g. to keep its output for a comparison).
    """
    ours_runs, theirs_runs = [], []
    for index in range(repeats):
        for side, command, runs in (("ours", ours, ours_runs), ("theirs", theirs, theirs_runs)):
            run = run_child(command, ours_env if side == "ours" else None)
            runs.append(run)
            print(f"  {label} pair {index + 1}: {side:6s} {run.seconds:7.2f} s  (CPU {run.cpu_seconds:6.2f} s)"
                  f"  peak {run.peak_gb:5.2f} GB", flush=True)
            if after_each is not None:
                after_each(side, index)
    return ours_runs, theirs_runs


def summarise(ours: list[Run], theirs: list[Run], label: str) -> float:
    """Print the times, the median per-pair ratio and peak memory of both; return that ratio."""
    ratios = [t.seconds / o.seconds for o, t in zip(ours, theirs)]
    median = statistics.median(ratios)
    print(f"{label}:")
    print(f"  etmvs   {', '.join(f'{r.seconds:.2f}' for r in ours)} s   (median {statistics.median(r.seconds for r in ours):.2f} s)")
    print(f"  authors {', '.join(f'{r.seconds:.2f}' for r in theirs)} s   (median {statistics.median(r.seconds for r in theirs):.2f} s)")
    print(f"  per-pair ratios (authors / etmvs): {', '.join(f'{r:.2f}' for r in ratios)}")
    print(f"  median ratio: {median:.2f}x")
    cpu_ratios = [t.cpu_seconds / o.cpu_seconds for o, t in zip(ours, theirs)]
    print(f"  CPU seconds: etmvs {', '.join(f'{r.cpu_seconds:.2f}' for r in ours)}; authors "
          f"{', '.join(f'{r.cpu_seconds:.2f}' for r in theirs)}; median per-pair ratio {statistics.median(cpu_ratios):.2f}x")
    print(f"  peak RSS: etmvs {max(r.peak_gb for r in ours):.2f} GB, authors {max(r.peak_gb for r in theirs):.2f} GB")
    return median


def machine_line() -> str:
    """Cores and load average, to print beside the figures (the machine may be shared)."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return (f"{os.cpu_count()} CPU cores, load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} "
            f"(1 / 5 / 15 min), python {sys.version.split()[0]}")
