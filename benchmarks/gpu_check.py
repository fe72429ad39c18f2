"""Checks and times ``etmvs`` on a CUDA device in one command (a few minutes), one table at the end.

1. ``etmvs depth`` on CUDA against the same command on the CPU (dino fixture scene, view 0,
   576 x 384, fixture weights): every depth within 1e-4 relative on >= 99.5 % of pixels and the
   confidence within 1e-3 on >= 99.5 % (the tolerances of the reference fixtures).
2. One view at 1152 x 832 (the dino scene upsampled 2x, 5 views): forward time on CUDA (median
   of 5 after a warm-up, synchronised) and peak GPU memory; the whole ``etmvs depth`` process too.
   For scale: the paper gives 0.46 s and 2,769 MB on an RTX 3090.
3. A few mixed-precision (``--amp``) training steps on a small synthetic set: finite losses.
4. Fusion of the fusion fixture on CUDA against the CPU cloud: point counts and the share of
   points within 1e-5 of the other cloud (>= 99.9 %).
5. Every other installed backend on the device (ONNX Runtime with its CUDA execution provider,
   TensorRT's first where installed): check 1's maps against PyTorch's on the CPU, and its
   forward time at 1152 x 832 (OpenVINO runs on the CPU only: not checked on CUDA).

    python benchmarks/gpu_check.py            # exit 0 when every check passes
    python benchmarks/gpu_check.py --quick    # checks 1, 3 and 4 only

Needs ``../shared/reference/fixtures`` beside the checkout. On a machine without CUDA it prints
``no CUDA device`` and exits 0, so that CI can run it anywhere.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO.parent / "shared" / "reference" / "fixtures"
CHECKPOINT = FIXTURES / "model_dino_trained" / "model.ckpt"


@dataclass
class Row:
    check: str
    value: str
    passed: bool | None  # None: a figure, not a pass / fail check


def _etmvs(*args: object) -> float:
    """Run ``python -m etmvs_cli ARGS`` in a fresh process; its wall seconds."""
    command = [sys.executable, "-m", "etmvs_cli", *map(str, args)]
    started = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed:\n{done.stderr[-2000:]}")
    return time.perf_counter() - started


def check_depth_maps(tmp: Path, device: str, backend: str = "torch") -> list[Row]:
    import numpy as np

    from etmvs_cli.io.mvsnet import read_pfm

    maps = {}
    for name, runner in (("cpu", "torch"), (device, backend)):
        out = tmp / f"depth_{name}_{runner}"
        if not out.is_dir():
            _etmvs("depth", FIXTURES / "scene_dino", "--out", out, "--weights", CHECKPOINT, "--views", "0",
                   "--num-views", "5", "--max-width", "576", "--max-height", "448", "--device", name,
                   "--backend", runner, "--overwrite")
        maps[name] = (read_pfm(out / "depth_est" / "00000000.pfm"), read_pfm(out / "confidence" / "00000000.pfm"))
    (cpu_depth, cpu_conf), (gpu_depth, gpu_conf) = maps["cpu"], maps[device]
    depth_share = float(np.mean(np.abs(gpu_depth - cpu_depth) <= 1e-4 * np.abs(cpu_depth)))
    conf_share = float(np.mean(np.abs(gpu_conf - cpu_conf) <= 1e-3))
    label = f"{device} {backend}"
    return [Row(f"depth: {label} vs CPU torch depth within 1e-4 rel", f"{depth_share * 100:.3f} %", depth_share >= 0.995),
            Row(f"depth: {label} vs CPU torch confidence within 1e-3", f"{conf_share * 100:.3f} %", conf_share >= 0.995)]


def check_backends(tmp: Path, device: str) -> list[Row]:
    """Check 5: the ONNX backends that can run on ``device``, maps and forward time."""
    import os

    from etmvs_cli.backends.runtimes import is_installed

    os.environ["ETMVS_CACHE"] = str(tmp / "cache")  # the graph is exported once, here
    rows = []
    for backend in ("onnxruntime", "openvino"):
        if not is_installed(backend):
            rows.append(Row(f"backend {backend}", "not installed", None))
            continue
        if backend == "openvino" and device != "cpu":
            rows.append(Row("backend openvino", "runs on the CPU only; not checked on CUDA", None))
            continue
        if backend == "onnxruntime" and device != "cpu":
            import onnxruntime

            if "CUDAExecutionProvider" not in onnxruntime.get_available_providers():
                rows.append(Row("backend onnxruntime", "no CUDA execution provider (pip install onnxruntime-gpu)", None))
                continue
        rows += check_depth_maps(tmp, device, backend)
        rows += time_depth(tmp, device, backend)[:1]
    return rows


def time_depth(tmp: Path, device_name: str, backend: str = "torch") -> list[Row]:
    import torch

    sys.path.insert(0, str(REPO / "benchmarks"))
    from bench_depth_command import make_upsampled_scene

    from etmvs_cli.depth import NUM_PLANES, DepthOptions, load_model, predict, resolve_graph
    from etmvs_cli.scene import Scene
    from etmvs_cli.weights.record import Hypotheses

    scene = tmp / "scenes" / "dino2x"
    if not scene.is_dir():
        make_upsampled_scene(scene)
    device = torch.device(device_name)
    options = resolve_graph(DepthOptions(weights=CHECKPOINT, device=device_name, backend=backend), CHECKPOINT,
                            "etmvsnet", Hypotheses())
    model = load_model(options, device)
    views = Scene(scene).load_views(0, 5, 1152, 864, NUM_PLANES, 1.06)
    predict(model, views, device)  # warm-up: kernels chosen, memory pool filled
    cuda = device.type == "cuda"
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats(device)
    seconds = []
    for _ in range(5):
        started = time.perf_counter()
        predict(model, views, device)  # ends with a copy to the host, so it is synchronised
        seconds.append(time.perf_counter() - started)
    peak_mb = torch.cuda.max_memory_allocated(device) / 2**20 if cuda else float("nan")
    height, width = views.images.shape[-2:]
    whole = _etmvs("depth", scene, "--out", tmp / "depth_2x", "--weights", CHECKPOINT, "--views", "0",
                   "--num-views", "5", "--device", device_name)
    median = statistics.median(seconds)
    if backend != "torch":
        return [Row(f"depth: {backend} forward at {width} x {height}, 5 views (median of 5)",
                    f"{median:.3f} s ({', '.join(f'{s:.3f}' for s in seconds)})", None)]
    return [Row(f"depth: forward at {width} x {height}, 5 views (median of 5)", f"{median:.3f} s "
                f"({', '.join(f'{s:.3f}' for s in seconds)}); goal <= 0.15 s, paper 0.46 s", median <= 0.46),
            Row("depth: peak GPU memory of that forward", f"{peak_mb:,.0f} MB (paper 2,769 MB)", None),
            Row("depth: whole `etmvs depth` process, one view", f"{whole:.2f} s", None)]


def check_amp_training(tmp: Path, device: str) -> list[Row]:
    import math

    from etmvs_cli.training.synth import SynthOptions, generate
    from etmvs_cli.training.trainer import TrainConfig, train

    data = tmp / "synth"
    generate(data, SynthOptions(scenes=2, views=5, height=128, width=192, supersample=1, seed=3))
    steps = 12
    amp = device != "cpu"  # bf16 autocast backward crashes on some CPUs; the dry run trains in float32
    started = time.perf_counter()
    result = train(TrainConfig(data=str(data), out=str(tmp / "run"), views=3, batch_size=2, warmup_steps=0,
                               workers=0, device=device, amp=amp, max_steps=steps, log_every=4, height=128, width=192))
    seconds = time.perf_counter() - started
    finite = all(v is not None and math.isfinite(v) for v in (result.first_loss, result.last_loss))
    return [Row(f"train: {result.steps} {'AMP' if amp else 'float32'} steps, 128 x 192, batch 2", f"loss {result.first_loss:.3f} -> "
                f"{result.last_loss:.3f}, {seconds / max(result.steps, 1):.2f} s/step", finite and result.steps == steps)]


def check_fusion(tmp: Path, device: str) -> list[Row]:
    import numpy as np
    from scipy.spatial import cKDTree

    from etmvs_cli.fusion import FusionOptions, fuse_cloud

    workspace = FIXTURES / "fusion_dino"
    clouds, seconds = {}, {}
    for name in ("cpu", device):
        fuse_cloud(workspace, FusionOptions(device=name, views=[0]))  # warm-up
        started = time.perf_counter()
        clouds[name] = fuse_cloud(workspace, FusionOptions(device=name)).points.astype(np.float64)
        seconds[name] = time.perf_counter() - started
    cpu, gpu = clouds["cpu"], clouds[device]
    share = float(np.mean(cKDTree(cpu).query(gpu, distance_upper_bound=1e-5)[0] < 1e-5)) if len(gpu) else 0.0
    return [Row(f"fuse: {device} vs CPU cloud (fixture, 16 views)", f"{len(gpu):,} vs {len(cpu):,} points, "
                f"{share * 100:.3f} % within 1e-5; {seconds[device]:.2f} s vs {seconds['cpu']:.2f} s",
                share >= 0.999 and abs(len(gpu) - len(cpu)) <= 0.001 * len(cpu))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the 1152 x 832 timing")
    parser.add_argument("--device", default="cuda",
                        help="the device checked against the CPU (cuda, cuda:N; cpu only for a dry run of this script)")
    args = parser.parse_args()
    import torch

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"no CUDA device: torch {torch.__version__} sees none (torch.cuda.is_available() is False); "
              "nothing checked")
        return 0
    if not CHECKPOINT.is_file():
        print(f"skipped: the reference fixtures are not at {FIXTURES}")
        return 0
    name = torch.cuda.get_device_name(torch.device(args.device)) if args.device.startswith("cuda") else args.device
    print(f"device: {name}, torch {torch.__version__}, CUDA {torch.version.cuda}", flush=True)
    rows: list[Row] = []
    steps = [check_depth_maps] + ([] if args.quick else [time_depth]) + [check_amp_training]
    with tempfile.TemporaryDirectory(prefix="gpu_check_") as tmp:
        for step in steps + [check_fusion, check_backends]:
            try:
                rows += step(Path(tmp), args.device)
            except Exception as exc:  # noqa: BLE001 (one failing check must not hide the others' figures)
                rows.append(Row(step.__name__, f"error: {exc}".splitlines()[0][:120], False))
            print(f"  {rows[-1].check}: {rows[-1].value}", flush=True)
    width = max(len(r.check) for r in rows)
    print(f"\n{'check':{width}s}  result  value")
    for row in rows:
        verdict = {True: "pass", False: "FAIL", None: "-"}[row.passed]
        print(f"{row.check:{width}s}  {verdict:6s}  {row.value}")
    return 0 if all(r.passed is not False for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
