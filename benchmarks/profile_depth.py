"""Where the time of one ``etmvs depth`` process goes: start-up, loading, forward, writing.

Runs the steps of ``etmvs depth SCENE --views 0`` one after the other in this (fresh) process,
timing each in wall and CPU seconds: imports of torch and the package, the malloc setting,
reading and building the network from the checkpoint, reading and resizing the 5 images, the
first forward pass, a second one on the same input (the difference is the first-call cost:
kernel selection, memory pools), and writing the five outputs. Also the forward split by
part of the network (feature pyramid, epipolar transformer, cost volumes, regularisers).

    python benchmarks/profile_depth.py [--weights CKPT] [--scene SCENE]

Without ``--scene`` the dino scene of ``../shared`` is upsampled 2x (1280 x 960; the network
runs at 1152 x 832). Start the process with ``python -X importtime`` for the import tree.
"""

from __future__ import annotations

import time

_STARTED_WALL, _STARTED_CPU = time.perf_counter(), time.process_time()

import argparse
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import torch

from etmvs_cli.cli import app  # noqa: F401  (what the command imports before it runs)
from etmvs_cli.heap import reuse_freed_memory


class Clock:
    """Wall and CPU seconds per named step, printed as a table."""

    def __init__(self) -> None:
        self.rows: list[tuple[str, float, float]] = []
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def lap(self, name: str) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        self.rows.append((name, wall - self.wall, cpu - self.cpu))
        self.wall, self.cpu = wall, cpu

    def print(self) -> None:
        total_wall = sum(r[1] for r in self.rows)
        print(f"{'step':44s} {'wall s':>8s} {'CPU s':>8s} {'share':>6s}")
        for name, wall, cpu in self.rows:
            print(f"{name:44s} {wall:8.2f} {cpu:8.2f} {wall / total_wall * 100:5.1f}%")
        print(f"{'total':44s} {total_wall:8.2f} {sum(r[2] for r in self.rows):8.2f}")


def time_parts(model: torch.nn.Module) -> dict[str, list[float]]:
    """Wrap the network's parts so that each call adds its [wall, CPU] seconds to the result."""
    from etmvs_cli.model import etmvsnet

    totals: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])

    def timed(name, function):
        def run(*args, **kwargs):
            wall, cpu = time.perf_counter(), time.process_time()
            result = function(*args, **kwargs)
            totals[name][0] += time.perf_counter() - wall
            totals[name][1] += time.process_time() - cpu
            return result
        return run

    features = model.features
    features.encode = timed("feature pyramid: encoder", features.encode)
    features.decode = timed("feature pyramid: decoder", features.decode)
    features.epipolar_transformer.forward = timed("epipolar transformer", features.epipolar_transformer.forward)
    etmvsnet.build_cost_volume = timed("cost volumes (warping, correlation)", etmvsnet.build_cost_volume)
    etmvsnet.compute_epipolar_labels = timed("epipolar pair search", etmvsnet.compute_epipolar_labels)
    for stage, regularizer in enumerate(model.regularizers, start=1):
        regularizer.forward = timed(f"regulariser, stage {stage}", regularizer.forward)
    return totals


def main() -> int:
    clock = Clock()
    clock.wall, clock.cpu = _STARTED_WALL, _STARTED_CPU
    clock.lap("imports (torch, numpy, cv2, etmvs_cli, typer)")
    reuse_freed_memory()
    from etmvs_cli.depth import NUM_PLANES, DepthOptions, load_model, predict, write_view_outputs
    from etmvs_cli.scene import Scene

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_depth_command import make_upsampled_scene
    from side_by_side import FIXTURES

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, default=FIXTURES / "model_dino_trained" / "model.ckpt")
    parser.add_argument("--scene", type=Path)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="profile_depth_") as tmp:
        scene_dir = args.scene
        if scene_dir is None:
            scene_dir = Path(tmp) / "scene"
            make_upsampled_scene(scene_dir)
        clock.lap("(making the test scene, not part of etmvs depth)")
        options = DepthOptions(weights=args.weights, device="cpu", views=[0])
        device = torch.device("cpu")
        model = load_model(options, device)
        clock.lap("checkpoint read, network built and prepared")
        scene = Scene(scene_dir)
        views = scene.load_views(0, options.num_views, options.max_width, options.max_height, NUM_PLANES,
                                 options.interval_scale)
        clock.lap("scene and 5 images read and resized")
        parts = time_parts(model)
        depth, confidence = predict(model, views, device)
        clock.lap("forward pass (first call)")
        first_parts = {name: list(values) for name, values in parts.items()}
        predict(model, views, device)
        clock.lap("forward pass again (not part of etmvs depth)")
        write_view_outputs(Path(tmp) / "out", views, depth, confidence)
        clock.lap("outputs written (PFMs, cam, image, preview)")
    height, width = views.images.shape[-2:]
    print(f"etmvs depth, one view at {width} x {height}, {options.num_views} views, CPU, "
          f"{torch.get_num_threads()} threads, torch {torch.__version__}")
    clock.print()
    print(f"\n{'first forward pass, by part':44s} {'wall s':>8s} {'CPU s':>8s}")
    for name, (wall, cpu) in first_parts.items():
        print(f"{name:44s} {wall:8.2f} {cpu:8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
