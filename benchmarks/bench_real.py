"""Depth on every real set with ground truth, the release benchmark: weights at any hypotheses and
input scale, beside a ZNCC plane sweep and OpenCV's semi-global matching, in one run.

The sets (``../shared/data``), each split into the part that may be used to tune or train and
the part kept for measuring:

- ``cones``: Middlebury 2003 cones, a 2-view pair: measuring only, never tuned on;
- ``mb2005``: the six Middlebury 2005 pairs as 2-view scenes (:mod:`etmvs_cli.io.middlebury_stereo`):
  Art, Books, Dolls and Laundry to tune (the pairs the fine-tune in docs/model.md trained on),
  Moebius and Reindeer to measure;
- ``tum``: TUM RGB-D fr1/plant, 19 hand-held frames as an MVSNet scene with the Kinect depth
  (:mod:`etmvs_cli.io.tum_rgbd`), 5 views an estimate: even frames to tune, odd ones to measure.

Per set, split and method: the share of pixels within 1 % and 2 % of the true depth and the mean
relative error over the pixels with ground truth (pooled over the views), and the seconds per
view. The network runs deterministically on the CPU: a second run gives the same figures, so
any change beyond rounding is the change's own.

A ``--setting`` is ``HYPOTHESES@SCALE``: ``card`` (the weights' own) or ``NDEPTHS/RATIOS`` such as
``8,8,4,4/0.5``, and how the photos are enlarged before the network (within the maximum size,
864 x 1152 by default; :class:`etmvs_cli.geometry.cameras.InputScale`): a factor, or
``SIDE/FACTOR``, enlarged to a long side of SIDE pixels by at most FACTOR; for example
``card@1``, ``8,8,4,4/0.5@2`` or ``card@1024/2``; without ``@``, as the weights' card recommends
(``card``: everything as ``etmvs depth`` runs the weights by default).

    python benchmarks/bench_real.py [--weights W.ckpt] [--setting card@1 --setting 8,8,4,4/0.5@2 ...]
        [--sets cones,mb2005,tum] [--no-baselines] [--json figures.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_weights import plane_sweep_zncc  # noqa: E402

from etmvs_cli.depth import DepthOptions, input_layout, load_model, predict, resolve_architecture  # noqa: E402
from etmvs_cli.evaluation.depth_metrics import depth_error_metrics  # noqa: E402
from etmvs_cli.geometry.cameras import InputScale  # noqa: E402
from etmvs_cli.scene import Scene  # noqa: E402
from etmvs_cli.weights.record import checkpoint_input_scale, read_card  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
MB2005_TUNE = ("Art", "Books", "Dolls", "Laundry")
METRICS = ("within_1pct", "within_2pct", "rel_error")


@dataclass
class RealSet:
    """One scene with ``depth_gt/``: its name, folder, views an estimate and, per view with
    ground truth, whether it is in the tuning part."""

    name: str
    root: Path
    num_views: int
    tune: dict[int, bool]


@dataclass
class Setting:
    label: str
    ndepths: tuple[int, ...] | None
    depth_ratios: tuple[float, ...] | None
    scale: InputScale | None  # None: what the weights' card recommends


def parse_setting(text: str) -> Setting:
    hypotheses, _, scale_text = text.partition("@")
    scale = None
    if scale_text:
        side, _, factor = scale_text.rpartition("/")
        scale = InputScale(float(factor), int(side) if side else None)
    if hypotheses == "card":
        return Setting(text, None, None, scale)
    ndepths, _, ratios = hypotheses.partition("/")
    depths = tuple(int(v) for v in ndepths.split(","))
    values = tuple(float(v) for v in (ratios or "0.5").split(","))
    if len(values) == 1:
        values = values * len(depths)
    return Setting(text, depths, values, scale)


def real_sets(names: list[str], work: Path) -> list[RealSet]:
    from etmvs_cli.io.middlebury_stereo import write_pair_scene
    from etmvs_cli.io.tum_rgbd import write_sequence_scene

    def views_with_truth(root: Path) -> list[int]:
        return [v for v in Scene(root).view_ids if (root / "depth_gt" / f"{v:08d}.npy").is_file()]

    sets = []
    if "cones" in names and (SHARED / "middlebury2003_cones").is_dir():
        root = SHARED / "middlebury2003_cones"
        sets.append(RealSet("cones", root, 2, {v: False for v in views_with_truth(root)}))
    if "mb2005" in names and (SHARED / "middlebury2005").is_dir():
        for pair in sorted(p for p in (SHARED / "middlebury2005").iterdir() if (p / "disp1.png").is_file()):
            root = write_pair_scene(pair, work / pair.name)
            sets.append(RealSet(pair.name, root, 2, {v: pair.name in MB2005_TUNE for v in views_with_truth(root)}))
    if "tum" in names and (SHARED / "tum_fr1_plant").is_dir():
        root = write_sequence_scene(SHARED / "tum_fr1_plant", work / "tum_fr1_plant")
        sets.append(RealSet("tum_plant", root, 5, {v: v % 2 == 0 for v in views_with_truth(root)}))
    return sets


def sgbm_depth(images: np.ndarray, proj: np.ndarray, depth_min: float, depth_max: float) -> np.ndarray:
    """OpenCV's semi-global matching on a rectified pair: ``images`` (2, 3, H, W) in [0, 1],
    ``proj`` (2, 2, 4, 4) extrinsics and intrinsics -> depth (H, W) of view 0, holes filled
    from the nearest matched pixel."""
    grey = [cv2.cvtColor((im.transpose(1, 2, 0) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY) for im in images]
    (ref_e, ref_k), (src_e, src_k) = proj[0], proj[1]
    centre = [-e[:3, :3].T @ e[:3, 3] for e in (ref_e, src_e)]
    offset = ref_e[:3, :3] @ (centre[1] - centre[0])  # the source's centre in the reference camera's frame
    baseline = float(np.linalg.norm(offset))
    focal = float(ref_k[0, 0])
    side = 1.0 if offset[0] > 0 else -1.0
    # measured disparity = focal x baseline / depth + shift (the pairs' principal points differ)
    shift = side * float(ref_k[0, 2] - src_k[0, 2])
    left, right = grey
    if side < 0:  # the source is left of the reference: mirrored, it is on the right
        left, right = np.fliplr(left).copy(), np.fliplr(right).copy()
    low = int(np.floor(focal * baseline / depth_max + shift))
    count = int(np.ceil((focal * baseline / depth_min + shift - low) / 16.0)) * 16
    block = 5
    matcher = cv2.StereoSGBM_create(minDisparity=low, numDisparities=max(count, 16), blockSize=block,
                                    P1=8 * block * block, P2=32 * block * block, uniquenessRatio=5,
                                    speckleWindowSize=100, speckleRange=2, disp12MaxDiff=1,
                                    mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disparity = matcher.compute(left, right).astype(np.float32) / 16.0
    if side < 0:
        disparity = np.fliplr(disparity)
    valid = disparity > low - 0.5
    if not valid.any():
        return np.zeros_like(disparity)
    nearest = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    disparity = disparity[tuple(nearest)] - shift
    return focal * baseline / np.maximum(disparity, 1e-3)


def score(real: RealSet, method: str, weights: Path | None, setting: Setting | None,
          max_size: tuple[int, int]) -> dict:
    """{split: {metric: value, "pixels": n}} and seconds per view of one method on one set."""
    device = torch.device("cpu")
    scene = Scene(real.root)
    layout = input_layout("etmvsnet")
    model = None
    scale = InputScale()
    if method == "network":
        options = DepthOptions(weights=weights, num_views=real.num_views, max_height=max_size[0],
                               max_width=max_size[1], ndepths=setting.ndepths, depth_ratios=setting.depth_ratios)
        layout = input_layout(resolve_architecture(options, weights))
        model = load_model(options, device)
        scale = setting.scale or checkpoint_input_scale(read_card(weights), weights) or InputScale()
    totals: dict[str, dict] = {}
    seconds = 0.0
    for view, tune in real.tune.items():
        view_set = scene.load_views(view, real.num_views, max_size[1], max_size[0], 192, 1.06, layout, scale)
        started = time.perf_counter()
        if model is not None:
            depth, _ = predict(model, view_set, device)
        elif method == "zncc":
            depth = plane_sweep_zncc(torch.from_numpy(view_set.images), torch.from_numpy(view_set.proj_matrices[-1]),
                                     view_set.depth_min, view_set.depth_max).numpy()
        else:
            depth = sgbm_depth(view_set.images[:2], view_set.proj_matrices[-1][:2], view_set.depth_min,
                               view_set.depth_max)
        seconds += time.perf_counter() - started
        truth = np.load(real.root / "depth_gt" / f"{view:08d}.npy").astype(np.float32)
        truth = cv2.resize(truth, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_NEAREST)
        metrics = depth_error_metrics(torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)),
                                      torch.from_numpy(truth), torch.from_numpy(truth > 0))
        for split in ("tune" if tune else "measure", "all"):
            total = totals.setdefault(split, {"pixels": 0, **{key: 0.0 for key in METRICS}})
            total["pixels"] += metrics["valid_pixels"]
            for key in METRICS:
                total[key] += metrics[key] * metrics["valid_pixels"]
    for total in totals.values():
        for key in METRICS:
            total[key] /= max(total["pixels"], 1)
    return {"splits": totals, "seconds_per_view": seconds / max(len(real.tune), 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", type=Path, default=None, help="checkpoint (default: the bundled weights)")
    parser.add_argument("--setting", action="append", default=[], help="HYPOTHESES[@SCALE] (repeatable; default card: the weights' defaults)")
    parser.add_argument("--sets", default="cones,mb2005,tum")
    parser.add_argument("--max-size", default="864x1152", help="largest network input HEIGHTxWIDTH")
    parser.add_argument("--no-baselines", action="store_true", help="leave out the plane sweep and SGBM")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.weights is None:
        from etmvs_cli.weights import default_weights

        args.weights = default_weights()
    max_size = tuple(int(v) for v in args.max_size.lower().split("x"))
    settings = [parse_setting(text) for text in (args.setting or ["card"])]
    work = tempfile.TemporaryDirectory()
    sets = real_sets(args.sets.split(","), Path(work.name))
    if not sets:
        raise SystemExit(f"skipped: no real set with ground truth under {SHARED}")
    methods = [("network", s.label, s) for s in settings]
    if not args.no_baselines:
        methods += [("zncc", "plane sweep (ZNCC 7x7)", None), ("sgbm", "SGBM (OpenCV, 2 views)", None)]
    print(f"weights: {args.weights}; input at most {max_size[1]} x {max_size[0]}")
    print(f"{'set':<11} {'split':<8} {'method':<26} {'within 1%':>9} {'within 2%':>9} {'rel err':>8} {'s/view':>7}")
    figures = []
    for real in sets:
        for method, label, setting in methods:
            if method == "sgbm" and real.num_views != 2:
                continue
            result = score(real, method, args.weights, setting, max_size)
            for split, total in result["splits"].items():
                if split == "all" and len(result["splits"]) == 2:
                    continue  # one split only: "all" repeats it
                print(f"{real.name:<11} {split:<8} {label:<26} {total['within_1pct']:>9.4f} {total['within_2pct']:>9.4f} "
                      f"{total['rel_error']:>8.4f} {result['seconds_per_view']:>7.2f}", flush=True)
                figures.append({"set": real.name, "split": split, "method": label, **total,
                                "seconds_per_view": result["seconds_per_view"]})
    pooled: dict[tuple[str, str], dict] = {}
    for row in figures:
        kind = "pairs" if row["set"] != "tum_plant" else "multi-view"
        if row["split"] == "all" or row["set"] == "tum_plant":
            continue
        total = pooled.setdefault((kind, row["split"], row["method"]), {"pixels": 0, **{key: 0.0 for key in METRICS}})
        total["pixels"] += row["pixels"]
        for key in METRICS:
            total[key] += row[key] * row["pixels"]
    print("pooled over the stereo pairs:")
    for (kind, split, label), total in sorted(pooled.items()):
        count = max(total["pixels"], 1)
        print(f"{'pairs':<11} {split:<8} {label:<26} {total['within_1pct'] / count:>9.4f} "
              f"{total['within_2pct'] / count:>9.4f} {total['rel_error'] / count:>8.4f}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))
    work.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
