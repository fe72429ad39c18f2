"""ET-MVSNet, CasMVSNet and CasMVSNet+ET side by side (the compatibility table of ET-MVSNet's paper).

Quality: every checkpoint given (``--weights``, repeatable; the network is read from each) and the
classical ZNCC plane sweep of ``bench_weights.py`` on real MVSNet-layout scenes with ground-truth
depth (``--real``, repeatable; default ``../shared/data/middlebury2003_cones``, a real stereo pair
kept for measuring only; ``--middlebury2005 DIR`` adds the six Middlebury 2005 pairs, converted
by :mod:`etmvs_cli.io.middlebury_stereo`), each at its network's default input (the authors' test
loaders) and hypotheses: per scene and pooled over the pixels of all, the share of pixels within
1 % and 2 % of the true depth, the mean relative error, seconds per view and the peak RSS of the
process that ran it (each method and scene in a child process of its own).

Speed (``--speed``): the three networks, untrained (their speed does not depend on the weights),
alternately for ``--rounds`` rounds on the dino scene at one resolution and number of views:
every forward pass's seconds, the median ratio against ET-MVSNet, and each child's peak RSS.

The held-out synthetic figures come from ``bench_weights.py --weights A --compare B --compare C``.

    python benchmarks/bench_architectures.py --weights runs/et/weights.ckpt --weights runs/cas/weights.ckpt
    python benchmarks/bench_architectures.py --weights W.ckpt --middlebury2005 ../shared/data/middlebury2005
    python benchmarks/bench_architectures.py --speed --size 448x640 --views 5 --rounds 3
"""

from __future__ import annotations

import argparse
import multiprocessing
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_real import RealSet, Setting, score  # noqa: E402

from etmvs_cli.depth import DepthOptions, input_layout, predict, resolve_architecture  # noqa: E402
from etmvs_cli.geometry.cameras import InputScale  # noqa: E402
from etmvs_cli.io.middlebury_stereo import write_pair_scene  # noqa: E402
from etmvs_cli.model.networks import ARCHITECTURES, DISPLAY_NAMES, build_network  # noqa: E402
from etmvs_cli.scene import Scene  # noqa: E402
from etmvs_cli.weights.record import Hypotheses  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared"
DEFAULT_REAL = SHARED / "data" / "middlebury2003_cones"
DINO = SHARED / "reference" / "fixtures" / "scene_dino"


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def in_child(function, *args):
    """``function(*args)`` in a child process (its own peak RSS), returning what it returns."""
    with multiprocessing.get_context("fork").Pool(1) as pool:
        return pool.apply(function, args)


def score_method(scene_dir: Path, weights: Path | None, num_views: int, max_size: tuple[int, int], threads: int):
    """``(name, metrics, seconds per view, peak RSS MiB)`` of one checkpoint, or the plane sweep
    for ``weights`` None, on every view of the scene that has ``depth_gt/``, at the network's
    default input (photos at their size) and hypotheses (:func:`bench_real.score`)."""
    torch.set_num_threads(threads)
    scene = Scene(scene_dir)
    views = [v for v in scene.view_ids if (scene_dir / "depth_gt" / f"{v:08d}.npy").is_file()]
    real = RealSet(scene_dir.name, scene_dir, num_views, {view: False for view in views})
    if weights is not None:
        architecture = resolve_architecture(DepthOptions(weights=weights), weights)
        name = f"{DISPLAY_NAMES[architecture]} ({weights.parent.name}/{weights.name})"
        result = score(real, "network", weights, Setting("card@1", None, None, InputScale()), max_size)
    else:
        name = "plane sweep (ZNCC 7x7)"
        result = score(real, "zncc", None, None, max_size)
    return name, result["splits"]["measure"], result["seconds_per_view"], peak_rss_mib()


def time_forward(architecture: str, size: tuple[int, int], num_views: int, threads: int, passes: int):
    """Seconds of ``passes`` forward passes of the untrained ``architecture`` on dino view 0, and peak RSS."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    hypotheses = Hypotheses.authors(architecture)
    from etmvs_cli.model.inference import prepare_for_inference

    model = prepare_for_inference(build_network(architecture, hypotheses.ndepths, hypotheses.depth_ratios))
    view_set = Scene(DINO).load_views(0, num_views, size[1], size[0], 192, 1.06, input_layout(architecture))
    times = []
    for _ in range(passes):
        started = time.perf_counter()
        predict(model, view_set, torch.device("cpu"))
        times.append(time.perf_counter() - started)
    return times, view_set.images.shape[-2:], peak_rss_mib()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", type=Path, action="append", default=[], help="a checkpoint (repeatable)")
    parser.add_argument("--real", type=Path, action="append", default=[],
                        help="MVSNet-layout scene with depth_gt/ (repeatable; default: middlebury2003_cones)")
    parser.add_argument("--middlebury2005", type=Path, default=None, help="folder of Middlebury 2005 pairs to add")
    parser.add_argument("--views", type=int, default=None, help="views per estimate (default: 2 for quality, 5 for speed)")
    parser.add_argument("--max-size", default="864x1152", help="largest network input HEIGHTxWIDTH (quality)")
    parser.add_argument("--no-plane-sweep", action="store_true")
    parser.add_argument("--speed", action="store_true", help="time the three networks instead")
    parser.add_argument("--size", default="448x640", help="HEIGHTxWIDTH for --speed")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()

    if args.speed:
        size = tuple(int(v) for v in args.size.lower().split("x"))
        views = args.views or 5
        if not DINO.is_dir():
            raise SystemExit(f"skipped: {DINO} is absent (../shared ships beside the checkout)")
        times: dict[str, list[float]] = {a: [] for a in ARCHITECTURES}
        peaks: dict[str, float] = {}
        for round_index in range(args.rounds):
            for architecture in ARCHITECTURES:
                seconds, shape, peak = in_child(time_forward, architecture, size, views, args.threads, 1)
                times[architecture] += seconds
                peaks[architecture] = max(peaks.get(architecture, 0.0), peak)
                print(f"round {round_index + 1} {DISPLAY_NAMES[architecture]:<13} {shape[1]} x {shape[0]}, "
                      f"{views} views: {seconds[0]:.2f} s, peak RSS {peak:.0f} MiB", flush=True)
        base = statistics.median(times["etmvsnet"])
        for architecture in ARCHITECTURES:
            median = statistics.median(times[architecture])
            print(f"{DISPLAY_NAMES[architecture]:<13} median {median:.2f} s ({median / base:.2f}x ET-MVSNet), "
                  f"peak RSS {peaks[architecture]:.0f} MiB")
        return 0

    scenes = list(args.real) or [DEFAULT_REAL]
    work = tempfile.TemporaryDirectory()
    if args.middlebury2005 is not None:
        for pair in sorted(p for p in args.middlebury2005.iterdir() if (p / "disp1.png").is_file()):
            scenes.append(write_pair_scene(pair, Path(work.name) / pair.name))
    for scene in scenes:
        if not (scene / "depth_gt").is_dir():
            raise SystemExit(f"skipped: {scene}/depth_gt is absent")
    max_size = tuple(int(v) for v in args.max_size.lower().split("x"))
    views = args.views or 2
    methods = [*args.weights] + ([] if args.no_plane_sweep else [None])
    print(f"{len(scenes)} scene(s): {views} views per estimate, input at most {max_size[1]} x {max_size[0]}")
    print(f"{'scene':<12} {'method':<52} {'within 1%':>10} {'within 2%':>10} {'mean rel err':>13} {'s/view':>7} "
          f"{'peak MiB':>9}")
    pooled: dict[str, dict] = {}
    for scene in scenes:
        for weights in methods:
            name, metrics, seconds, peak = in_child(score_method, scene, weights, views, max_size, args.threads)
            print(f"{scene.name[:12]:<12} {name:<52} {metrics['within_1pct']:>10.4f} {metrics['within_2pct']:>10.4f} "
                  f"{metrics['rel_error']:>13.4f} {seconds:>7.2f} {peak:>9.0f}", flush=True)
            total = pooled.setdefault(name, {"pixels": 0, "within_1pct": 0.0, "within_2pct": 0.0, "rel_error": 0.0})
            total["pixels"] += metrics["pixels"]
            for key in ("within_1pct", "within_2pct", "rel_error"):
                total[key] += metrics[key] * metrics["pixels"]
    if len(scenes) > 1:
        for name, total in pooled.items():
            count = max(total["pixels"], 1)
            print(f"{'all':<12} {name:<52} {total['within_1pct'] / count:>10.4f} {total['within_2pct'] / count:>10.4f} "
                  f"{total['rel_error'] / count:>13.4f}")
    work.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
