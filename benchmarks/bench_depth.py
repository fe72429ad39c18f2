"""Benchmark of the ET-MVSNet forward pass: one reference view, DTU test preset size.

Times the forward pass and its peak memory for several configurations in one process, and
prints each against the baseline ``plain``:

- ``lean``: the inference path (``torch.inference_mode``; banded full-resolution FPN level,
  chunked warping / correlation, bounded-workspace 3D convolutions, in-place normalisation);
- ``lean-no-et``: the same without the epipolar transformer;
- ``plain``: the same weights through the straightforward path the model takes when autograd
  is enabled (as in training; parameters frozen so no graph is kept), which computes what the
  reference implementation computes, the way it computes it.

The depth maps of all configurations are compared (the inference kernels move results by
float rounding, so ``same`` can be False for a few pixels). Memory is the peak
resident-set growth during the call on CPU (sampled every 2 ms), ``torch.cuda.max_memory_allocated``
on CUDA. Timings on a shared machine are noisy: each configuration is run ``--repeats`` times,
interleaved, and the minimum is reported besides the first call; ``cpu s`` is the process CPU
time of the call (all threads), which other users of the machine disturb less than wall time. ``--reuse-heap`` applies
:func:`etmvs_cli.heap.reuse_freed_memory` first (as the command-line tools do); ``--cold``
runs every configuration once in a fresh process instead, which is what one ``etmvs depth``
view costs.

    python benchmarks/bench_depth.py                          # CPU, 1152 x 832, 5 views, warm
    python benchmarks/bench_depth.py --cold                   # fresh process per configuration
    python benchmarks/bench_depth.py --cold --reuse-heap
    python benchmarks/bench_depth.py --device cuda --repeats 5
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

from etmvs_cli.device import resolve_device
from etmvs_cli.geometry.cameras import stage_projections
from etmvs_cli.model import ETMVSNet, load_checkpoint
from etmvs_cli.heap import reuse_freed_memory

def ring_cameras(num_views: int, height: int, width: int) -> list[torch.Tensor]:
    """Per-stage projections (1, V, 2, 4, 4) of cameras 8 degrees apart on a ring around (0, 0, 5)."""
    intrinsic = np.array([[1.2 * width, 0, width / 2], [0, 1.2 * width, height / 2], [0, 0, 1]], np.float32)
    extrinsics = []
    for view in range(num_views):
        angle = np.deg2rad(8.0 * view)
        rot = np.array([[np.cos(angle), 0, -np.sin(angle)], [0, 1, 0], [np.sin(angle), 0, np.cos(angle)]], np.float32)
        centre = np.array([5 * np.sin(angle), 0, 5 - 5 * np.cos(angle)], np.float32)
        extrinsic = np.eye(4, dtype=np.float32)
        extrinsic[:3, :3], extrinsic[:3, 3] = rot, -rot @ centre
        extrinsics.append(extrinsic)
    stages = stage_projections(np.stack(extrinsics), np.stack([intrinsic] * num_views))
    return [torch.from_numpy(s)[None] for s in stages]


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


def _release_free_heap() -> None:
    """Give freed heap pages back to the OS so the next RSS peak starts from a clean baseline."""
    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


class PeakMemory:
    """Peak memory growth (MB) during a ``with`` block: RSS on CPU, allocator peak on CUDA.

    On CPU, freed heap pages are first returned to the OS (``trim``) so that the baseline is clean.
    """

    def __init__(self, device: torch.device, trim: bool = True):
        self.device = device
        self.trim = trim
        self.peak_mb = 0.0

    def __enter__(self) -> "PeakMemory":
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self._base = torch.cuda.memory_allocated(self.device) / 2**20
            return self
        if self.trim:
            _release_free_heap()
        self._base = _rss_mb()
        self._peak = self._base
        self._stop = threading.Event()

        def sample() -> None:
            while not self._stop.is_set():
                self._peak = max(self._peak, _rss_mb())
                time.sleep(0.002)

        self._thread = threading.Thread(target=sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.peak_mb = torch.cuda.max_memory_allocated(self.device) / 2**20 - self._base
            return
        self._stop.set()
        self._thread.join()
        self.peak_mb = max(self._peak, _rss_mb()) - self._base


def run_configuration(name: str, models: dict[str, ETMVSNet], inputs, device: torch.device, trim: bool = True):
    """One forward pass: (wall seconds, process CPU seconds, peak MB, final depth on the CPU)."""
    model = models["no-et" if name.endswith("no-et") else "et"]
    context = torch.enable_grad() if name == "plain" else torch.inference_mode()
    with PeakMemory(device, trim) as memory:
        start, start_cpu = time.perf_counter(), time.process_time()
        with context:
            depth = model(*inputs)[-1].depth
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - start_cpu
    return seconds, cpu_seconds, memory.peak_mb, depth.detach().cpu()


def _parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto")
    parser.add_argument("--height", type=int, default=832, help="network input height (multiple of 64)")
    parser.add_argument("--width", type=int, default=1152, help="network input width (multiple of 64)")
    parser.add_argument("--views", type=int, default=5, help="views including the reference")
    parser.add_argument("--repeats", type=int, default=3, help="runs per configuration (interleaved)")
    parser.add_argument("--weights", type=Path, default=None, help="checkpoint (default: random weights)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--configs", default="lean,lean-no-et,plain", help="comma-separated configurations")
    parser.add_argument("--reuse-heap", action="store_true", help="keep freed memory for reuse (glibc mallopt)")
    parser.add_argument("--cold", action="store_true", help="one run per configuration, each in a fresh process")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    return parser.parse_args()


def _setup(args: argparse.Namespace):
    if args.reuse_heap:
        reuse_freed_memory()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    torch.manual_seed(0)
    base = ETMVSNet() if args.weights is None else load_checkpoint(args.weights)
    base = base.eval().to(device).requires_grad_(False)
    no_et = ETMVSNet(use_epipolar_transformer=False).eval().to(device).requires_grad_(False)
    no_et.load_state_dict(base.state_dict())
    proj = [p.to(device) for p in ring_cameras(args.views, args.height, args.width)]
    images = torch.rand(1, args.views, 3, args.height, args.width, device=device)
    inputs = (images, proj, torch.tensor([3.0], device=device), torch.tensor([7.0], device=device))
    return device, {"et": base, "no-et": no_et}, inputs


def _cold_runs(args: argparse.Namespace, configs: list[str]):
    """Each configuration once in a fresh process: {config: (seconds, peak MB, depth checksum)}."""
    results = {}
    forwarded = [a for a in sys.argv[1:] if a != "--cold"]
    for config in configs:
        out = subprocess.run([sys.executable, __file__, *forwarded, "--child", config], check=True,
                             capture_output=True, text=True).stdout
        results[config] = json.loads(out.strip().splitlines()[-1])
    return results


def main() -> None:
    args = _parse_args()
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    if args.child:
        device, models, inputs = _setup(args)
        seconds, cpu_seconds, peak, depth = run_configuration(args.child, models, inputs, device)
        print(json.dumps([seconds, cpu_seconds, peak, float(depth.double().sum())]))
        return

    if args.cold:
        cold = _cold_runs(args, configs)
        times = {c: [cold[c][0]] for c in configs}
        cpu_times = {c: [cold[c][1]] for c in configs}
        peaks = {c: [cold[c][2]] for c in configs}
        sums = {c: cold[c][3] for c in configs}
        device = resolve_device(args.device)
        print(f"cold: one fresh process per configuration, device {device}, {args.views} views of "
              f"{args.width} x {args.height}, weights {args.weights or 'random'}, reuse heap {args.reuse_heap}")
    else:
        device, models, inputs = _setup(args)
        print(f"device {device} ({torch.get_num_threads()} CPU threads), {args.views} views of "
              f"{args.width} x {args.height}, weights {args.weights or 'random'}, reuse heap {args.reuse_heap}")
        times = {c: [] for c in configs}
        cpu_times = {c: [] for c in configs}
        peaks = {c: [] for c in configs}
        sums = {}
        for _ in range(args.repeats):
            for config in configs:
                seconds, cpu_seconds, peak, depth = run_configuration(config, models, inputs, device,
                                                                      not args.reuse_heap)
                times[config].append(seconds)
                cpu_times[config].append(cpu_seconds)
                peaks[config].append(peak)
                sums.setdefault(config, float(depth.double().sum()))

    baseline = "plain" if "plain" in configs else configs[0]
    print(f"{'config':12s} {'first s':>8s} {'best s':>8s} {'cpu s':>7s} {'peak MB':>8s} {'x ' + baseline:>9s} "
          f"{'cpu x':>6s} {'mem / ' + baseline:>11s}  depth checksum as {baseline}")
    for config in configs:
        best, cpu, peak = min(times[config]), min(cpu_times[config]), max(peaks[config])
        print(f"{config:12s} {times[config][0]:8.2f} {best:8.2f} {cpu:7.2f} {peak:8.0f} "
              f"{min(times[baseline]) / best:9.2f} {min(cpu_times[baseline]) / cpu:6.2f} "
              f"{peak / max(max(peaks[baseline]), 1e-9):11.2f}  {sums[config] == sums[baseline]}")
    print("(against the authors' implementation: benchmarks/bench_depth_command.py, side by side)")


if __name__ == "__main__":
    main()
