"""Depth quality of trained weights against the untrained network and a classical plane sweep.

Held-out synthetic scenes (rendered with a seed no training run uses, default 1000) give exact
ground truth; per reference view every method gets the same five views, cameras and depth range:

- ``trained``: ET-MVSNet with the weights under test (default: the bundled checkpoint);
- ``untrained``: the same network freshly initialised (seed 0), what training starts from;
- ``plane sweep``: the classical baseline, ZNCC over a 7 x 7 window of grey images, averaged
  over the sources, 192 planes uniform in inverse depth over the same range, winner takes all.

Reported: share of valid pixels within 1% (and 2%) of the true depth, mean relative error,
and the ratios against the plane sweep; for the networks, per cascade stage, the share of
pixels whose true depth lies outside the stage's hypotheses (the next stage searches only
around this one's depth, so a miss before the last stage is not repaired). With ``--real DIR`` (an MVSNet-layout scene, e.g. the
dino fixture), which has no ground-truth depth, each method's maps are also scored by
multi-view agreement: the share of pixels whose depth reprojects through at least two of the
first four sources within 1 pixel and 1% depth (the fusion check). With ``--fuse`` the
networks' depth and confidence maps of the real scene are also fused by ``etmvs fuse``'s
defaults (the threshold and dynamic-check levels the weights' card recommends, else the DTU
preset): the share of pixels kept, and the agreement of the kept pixels.

``--texture-dir`` renders the held-out scenes with photographic textures (``etmvs synth
--texture-dir``); every network's confidence is then also tabulated against its error on those
views (the calibration table: share within 1 % per confidence bin), with the fusion threshold
:func:`etmvs_cli.training.calibration.choose_threshold` picks from it.

    python benchmarks/bench_weights.py                       # bundled weights, 4 held-out scenes
    python benchmarks/bench_weights.py --weights runs/x/weights.ckpt --scenes 8 --size 256x320
    python benchmarks/bench_weights.py --real ../shared/reference/fixtures/scene_dino
    python benchmarks/bench_weights.py --weights new.ckpt --compare src/etmvs_cli/weights/old.ckpt
    python benchmarks/bench_weights.py --texture-dir ../shared/data/monstree/images --size 512x640 \
        --real ../shared/reference/fixtures/scene_dino --fuse
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path


def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", type=Path, default=None, help="checkpoint to test (default: bundled)")
    parser.add_argument("--compare", type=Path, action="append", default=[],
                        help="another checkpoint scored in the same run (repeatable), e.g. an earlier version")
    parser.add_argument("--skip", action="append", default=[], choices=["untrained", "plane sweep"],
                        help="leave out a baseline (repeatable), e.g. when its numbers are known from an earlier run")
    parser.add_argument("--data", type=Path, default=None, help="held-out MVSNet-layout data with depth_gt/ "
                        "(default: render --scenes scenes with --seed into a temporary folder)")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--views-per-scene", type=int, default=10)
    parser.add_argument("--refs-per-scene", type=int, default=5, help="reference views scored per scene")
    parser.add_argument("--seed", type=int, default=1000, help="render seed (training uses others)")
    parser.add_argument("--rig", default="mixed", help="camera rig of the rendered scenes (etmvs synth --rig), "
                        "e.g. ring for long-lens turntable captures like the dino's")
    parser.add_argument("--size", default="128x192", help="HEIGHTxWIDTH of the held-out images (multiples of 64)")
    parser.add_argument("--views", type=int, default=5, help="views per depth map (reference + sources)")
    parser.add_argument("--real", type=Path, default=None, help="an MVSNet-layout scene without ground truth")
    parser.add_argument("--real-max-size", default="480x640", help="HEIGHTxWIDTH limit for --real")
    parser.add_argument("--texture-dir", action="append", default=[],
                        help="photographs for the held-out scenes' textures (etmvs synth --texture-dir; repeatable)")
    parser.add_argument("--photo-share", type=float, default=0.6, help="with --texture-dir: etmvs synth --photo-share")
    parser.add_argument("--fuse", action="store_true",
                        help="with --real: fuse each network's maps with etmvs fuse's defaults and report what is kept")
    parser.add_argument("--fuse-conf", type=float, action="append", default=[],
                        help="with --fuse: also fuse at this confidence threshold (repeatable), e.g. a calibrated one")
    parser.add_argument("--worst", type=int, default=0,
                        help="also list the N held-out views of the largest mean relative error of --weights, "
                             "with every method's figures on them")
    parser.add_argument("--hypotheses", action="append", default=[],
                        help="depth hypotheses to run every network with, NDEPTHS/RATIOS (e.g. 8,8,4,4/0.5,0.5,0.5,0.5) "
                             "or card (each checkpoint's recommendation, else the authors'); repeat to compare "
                             "(default: card)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    return parser.parse_args()


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None:
    os.environ["OMP_NUM_THREADS"] = str(ARGS.threads)

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from etmvs_cli.device import resolve_device  # noqa: E402
from etmvs_cli.evaluation.depth_metrics import depth_error_metrics  # noqa: E402
from etmvs_cli.geometry.reprojection import reproject_through_sources, reprojection_errors, round_trip_cameras  # noqa: E402
from etmvs_cli.model import ETMVSNet, load_checkpoint  # noqa: E402
from etmvs_cli.model.checkpoint import checkpoint_architecture  # noqa: E402
from etmvs_cli.model.networks import build_network  # noqa: E402
from etmvs_cli.training.calibration import CalibrationTable, choose_threshold, predict_stages  # noqa: E402
from etmvs_cli.training.datasets import MVSNetLayout, MVSTrainingDataset, SampleOptions  # noqa: E402
from etmvs_cli.training.metrics import range_miss  # noqa: E402
from etmvs_cli.training.synth import SynthOptions, generate  # noqa: E402
from etmvs_cli.weights import default_weights  # noqa: E402
from etmvs_cli.weights.record import Hypotheses, recommended_hypotheses  # noqa: E402

PLANES, WINDOW = 192, 7


def plane_sweep_zncc(images: torch.Tensor, proj: torch.Tensor, depth_min: float, depth_max: float,
                     planes: int = PLANES, window: int = WINDOW) -> torch.Tensor:
    """Winner-take-all plane-sweep depth (H, W) of view 0.

    ``images`` (V, 3, H, W) in [0, 1]; ``proj`` (V, 2, 4, 4) full-resolution extrinsic /
    intrinsic stacks. ZNCC of ``window``-sized grey patches between the reference and each
    source warped at every plane, averaged over the sources that see the pixel.
    """
    grey = images.mean(dim=1, keepdim=True).double()  # (V, 1, H, W)
    num_views, _, height, width = grey.shape
    proj = proj.double()
    full = torch.eye(4, dtype=torch.float64).repeat(num_views, 1, 1)  # (V, 4, 4) P = [[K E], [0 0 0 1]]
    full[:, :3, :4] = proj[:, 1, :3, :3] @ proj[:, 0, :3, :4]
    pool = lambda x: F.avg_pool2d(x, window, stride=1, padding=window // 2, count_include_pad=False)  # noqa: E731
    ref = grey[:1]
    mu_r = pool(ref)
    var_r = (pool(ref * ref) - mu_r**2).clamp(min=0)
    inverse = torch.linspace(1.0 / depth_max, 1.0 / depth_min, planes, dtype=torch.float64)
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
                            indexing="ij")
    pixels = torch.stack([xs.ravel(), ys.ravel(), torch.ones(height * width, dtype=torch.float64)])  # (3, HW)
    best = torch.full((height, width), -2.0, dtype=torch.float64)
    best_depth = torch.zeros(height, width, dtype=torch.float64)
    for inv_d in inverse:
        depth = 1.0 / inv_d
        score = torch.zeros(height, width, dtype=torch.float64)
        seen = torch.zeros(height, width, dtype=torch.float64)
        for src in range(1, num_views):
            m = full[src] @ torch.linalg.inv(full[0])
            points = m[:3, :3] @ (pixels * depth) + m[:3, 3:]
            z = points[2].clamp(min=1e-9)
            grid = torch.stack([points[0] / z / (width - 1) * 2 - 1, points[1] / z / (height - 1) * 2 - 1], dim=-1)
            grid = grid.view(1, height, width, 2)
            warped = F.grid_sample(grey[src : src + 1], grid, mode="bilinear", padding_mode="zeros", align_corners=True)
            inside = ((grid.abs() <= 1).all(dim=-1) & (points[2] > 0).view(1, height, width)).double()
            mu_w = pool(warped)
            var_w = (pool(warped * warped) - mu_w**2).clamp(min=0)
            zncc = (pool(ref * warped) - mu_r * mu_w) / torch.sqrt(var_r * var_w + 1e-8)
            score += (zncc[0, 0] * inside[0])
            seen += inside[0]
        score = torch.where(seen > 0, score / seen.clamp(min=1), torch.full_like(score, -2.0))
        better = score > best
        best = torch.where(better, score, best)
        best_depth = torch.where(better, torch.full_like(best_depth, float(depth)), best_depth)
    return best_depth.float()


def network_depth(model: torch.nn.Module, sample: dict, device: torch.device) -> tuple:
    """``(depth, confidence, misses)`` of the network on one sample: the final stage's depth and
    confidence, (H, W) each, and, where the sample has ground truth, per stage the valid pixels
    and how many of them lie outside that stage's search range ((4, 2) float64, so that
    views add up; else None)."""
    stages = predict_stages(model, sample, device)
    misses = None
    if "depth" in sample:
        rows = [[float("nan"), float("nan")]] * (len(sample["depth"]) - len(stages))  # CasMVSNet: no 1/8 stage
        for stage, gt, mask in zip(stages, sample["depth"][-len(stages):], sample["mask"][-len(stages):]):
            valid = float((mask > 0.5).sum())
            rows.append([valid, valid * float(range_miss(stage.hypotheses.cpu(), gt[None], mask[None]))])
        misses = torch.tensor(rows, dtype=torch.float64)
    final = stages[-1]
    return final.depth[0].float().cpu(), final.confidence[0].float().cpu(), misses


def _depth_and_confidence(result) -> tuple[torch.Tensor, torch.Tensor | None]:
    """A method's ``(depth, confidence or None)``: the plane sweep has no confidence."""
    return result[:2] if isinstance(result, tuple) else (result, None)


def _accumulate(totals: dict, name: str, metrics: dict) -> None:
    count = metrics["valid_pixels"]
    if not count:
        return
    entry = totals.setdefault(name, {"pixels": 0, "within_1pct": 0.0, "within_2pct": 0.0, "rel_error": 0.0})
    entry["pixels"] += count
    for key in ("within_1pct", "within_2pct", "rel_error"):
        entry[key] += metrics[key] * count


def held_out(data: Path, methods: dict, device: torch.device) -> dict:
    layout = MVSNetLayout(data)
    dataset = MVSTrainingDataset(layout, SampleOptions(num_views=ARGS.views, robust=False, colour_jitter=0.0))
    chosen = []
    for scene in sorted({s.scene for s in dataset.specs}):
        specs = [i for i, s in enumerate(dataset.specs) if s.scene == scene]
        step = max(1, len(specs) // ARGS.refs_per_scene)
        chosen += specs[::step][: ARGS.refs_per_scene]
    totals: dict = {}
    timing: dict = {}
    tables: dict[str, CalibrationTable] = {}
    misses: dict[str, torch.Tensor] = {}
    per_view: list[dict] = []
    for index in chosen:
        sample = dataset[index]
        gt, mask = sample["depth"][3], sample["mask"][3] > 0.5
        spec = dataset.specs[index]
        per_view.append({"view": f"{spec.scene} view {spec.ref}"})
        for name, method in methods.items():
            started = time.perf_counter()
            result = method(sample)
            timing[name] = timing.get(name, 0.0) + time.perf_counter() - started
            depth, confidence = _depth_and_confidence(result)
            if isinstance(result, tuple) and len(result) > 2 and result[2] is not None:
                misses[name] = misses.get(name, 0) + result[2]
            metrics = depth_error_metrics(depth, gt, mask)
            _accumulate(totals, name, metrics)
            per_view[-1][name] = metrics
            if confidence is not None:
                tables.setdefault(name, CalibrationTable()).add(confidence, depth, gt, mask)
    for name, entry in totals.items():
        for key in ("within_1pct", "within_2pct", "rel_error"):
            entry[key] /= entry["pixels"]
        entry["seconds_per_view"] = timing[name] / len(chosen)
    return {"views": len(chosen), "methods": totals, "calibration": tables, "per_view": per_view,
            "range_misses": {name: (m[:, 1] / m[:, 0].clamp(min=1)).tolist() for name, m in misses.items()}}


def agreement(scene_dir: Path, depth_fn, max_h: int, max_w: int, views: int,
              fuse_with: Path | None = None, confs: tuple[float | None, ...] = (None,)) -> tuple[float, list[dict]]:
    """Share of pixels (over all views) consistent with >= 2 of their first 4 sources; with
    ``fuse_with`` (the checkpoint behind ``depth_fn``) also what ``etmvs fuse`` keeps at each of
    ``confs`` (``None``: its defaults): ``{"kept", "kept_agreement", "conf", "points"}`` each."""
    from etmvs_cli.scene import Scene
    from etmvs_cli.training.datasets.core import epipolar_labels

    scene = Scene(scene_dir)
    maps, confidences, cams, view_sets = {}, {}, {}, {}
    for ref in scene.view_ids:
        view_set = scene.load_views(ref, views, max_width=max_w, max_height=max_h)
        height, width = view_set.images.shape[-2:]
        sample = {"images": torch.from_numpy(view_set.images),
                  "proj_matrices": [torch.from_numpy(p) for p in view_set.proj_matrices],
                  "depth_min": torch.tensor(view_set.depth_min), "depth_max": torch.tensor(view_set.depth_max),
                  "epipolar_labels": epipolar_labels(view_set.proj_matrices[0], height // 8, width // 8)}
        maps[ref], confidences[ref] = _depth_and_confidence(depth_fn(sample))
        view_sets[ref] = view_set
        cams[ref] = (torch.from_numpy(view_set.intrinsic).double(), torch.from_numpy(view_set.extrinsic).double())
    agreeing, total = 0, 0
    agrees = {}
    for ref, depth in maps.items():
        sources = scene.pairs[ref].sources[:4]
        height, width = depth.shape
        ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
        pixels = torch.stack([xs.ravel(), ys.ravel()]).double()
        cameras = round_trip_cameras(cams[ref][0], cams[ref][1], torch.stack([cams[s][0] for s in sources]),
                                     torch.stack([cams[s][1] for s in sources]), [maps[s].shape for s in sources],
                                     dtype=torch.float64)
        d = depth.ravel().double()
        trip = reproject_through_sources(pixels, d, cameras, torch.stack([maps[s].double() for s in sources]))
        dist, rel = reprojection_errors(trip, pixels, d)
        good = ((dist < 1.0) & (rel < 0.01)).sum(dim=0) >= 2
        agrees[ref] = good.reshape(height, width)
        agreeing += int(good.sum())
        total += good.numel()
    fused = []
    if fuse_with is not None and all(c is not None for c in confidences.values()):
        fused = [fused_share(scene, view_sets, maps, confidences, agrees, fuse_with, conf) for conf in confs]
    return agreeing / max(total, 1), fused


def fused_share(scene, view_sets: dict, maps: dict, confidences: dict, agrees: dict, checkpoint: Path,
                conf: float | None = None) -> dict:
    """Write the maps as the workspace ``etmvs depth`` would (weights.json included), fuse it as
    ``etmvs fuse`` does (``conf``: its --conf, ``None`` for its defaults) and count the kept
    pixels and how many of them agree."""
    from etmvs_cli.depth import write_view_outputs
    from etmvs_cli.fusion import FusionOptions, fuse_cloud
    from etmvs_cli.weights.record import weights_record, write_weights_record

    with tempfile.TemporaryDirectory() as tmp:
        workspace = Path(tmp)
        (workspace / "pair.txt").write_bytes((scene.root / "pair.txt").read_bytes())
        for ref, view_set in view_sets.items():
            write_view_outputs(workspace, view_set, maps[ref].numpy(), confidences[ref].numpy())
        write_weights_record(workspace, weights_record(checkpoint))
        options = FusionOptions(normals="none", save_masks=True, device="cpu", conf=conf).for_workspace(workspace)
        cloud = fuse_cloud(workspace, options, mask_dir=workspace / "masks")
        import cv2

        kept = total = kept_agreeing = 0
        for ref in maps:
            mask = torch.from_numpy(cv2.imread(str(workspace / "masks" / f"{ref:08d}_final.png"), 0) > 0)
            kept += int(mask.sum())
            total += mask.numel()
            kept_agreeing += int((mask & agrees[ref]).sum())
    levels = "the card's levels" if "rule" in options.from_weights else "DTU levels"
    return {"kept": kept / max(total, 1), "kept_agreement": kept_agreeing / max(kept, 1),
            "conf": options.confidence_threshold(), "levels": levels, "points": int(cloud.num_points)}


def hypotheses_of(checkpoint: Path, specs: list[str]) -> list[Hypotheses]:
    """The distinct hypotheses ``checkpoint`` is run with: each of ``specs`` ("card" or
    "NDEPTHS/RATIOS"), in order."""
    chosen: list[Hypotheses] = []
    for spec in specs or ["card"]:
        if spec == "card":
            hypotheses = recommended_hypotheses(checkpoint, checkpoint_architecture(checkpoint))
        else:
            ndepths, ratios = spec.split("/")
            hypotheses = Hypotheses(tuple(int(v) for v in ndepths.split(",")), tuple(float(v) for v in ratios.split(",")))
        if hypotheses not in chosen:
            chosen.append(hypotheses)
    return chosen


def hypotheses_label(hypotheses: Hypotheses, with_ratios: bool) -> str:
    """The hypotheses' name in a row label: the counts per stage, and the half-widths when two
    variants share the counts (they would otherwise get one row between them)."""
    label = ",".join(map(str, hypotheses.ndepths))
    return f"{label}/{','.join(f'{r:g}' for r in hypotheses.depth_ratios)}" if with_ratios else label


def main() -> int:
    torch.set_num_threads(ARGS.threads)
    device = resolve_device(ARGS.device)
    weights = ARGS.weights or default_weights()
    if weights is None:
        print("no --weights given and no bundled checkpoint", file=sys.stderr)
        return 2
    torch.manual_seed(0)
    untrained = ETMVSNet().to(device).eval()
    methods, checkpoints, networks = {}, {}, {}
    stems = [other.stem for other in ARGS.compare]
    named = [(stem if stems.count(stem) == 1 else f"{other.parent.name}/{stem}", other)
             for stem, other in zip(stems, ARGS.compare)]
    for base, checkpoint in [("trained", Path(weights)), *named]:
        variants = hypotheses_of(checkpoint, ARGS.hypotheses)
        same_ndepths = len({h.ndepths for h in variants}) < len(variants)
        for hypotheses in variants:
            name = base if len(variants) == 1 else f"{base} {hypotheses_label(hypotheses, same_ndepths)}"
            model = build_network(checkpoint_architecture(checkpoint), hypotheses.ndepths, hypotheses.depth_ratios)
            model = load_checkpoint(checkpoint, model=model).to(device).eval()
            methods[name] = lambda s, model=model: network_depth(model, s, device)
            checkpoints[name], networks[name] = checkpoint, model
    methods |= {
        "untrained": lambda s: network_depth(untrained, s, device),
        "plane sweep": lambda s: plane_sweep_zncc(s["images"], s["proj_matrices"][3], float(s["depth_min"]),
                                                  float(s["depth_max"])),
    }
    for name in ARGS.skip:
        del methods[name]
    height, width = (int(v) for v in ARGS.size.lower().split("x"))
    print(f"weights: {weights}" + "".join(f"; compared with {p}" for p in ARGS.compare))
    print("hypotheses per stage / refined half-widths: " + "; ".join(
        f"{name} {','.join(map(str, net.ndepths))} / {','.join(f'{r:g}' for r in net.depth_ratios)}"
        for name, net in networks.items()))
    with tempfile.TemporaryDirectory() as tmp:
        data = ARGS.data
        if data is None:
            data = Path(tmp) / "held_out"
            started = time.perf_counter()
            generate(data, SynthOptions(scenes=ARGS.scenes, views=ARGS.views_per_scene, height=height, width=width,
                                        seed=ARGS.seed, rig=ARGS.rig, texture_sources=tuple(ARGS.texture_dir),
                                        photo_share=ARGS.photo_share))
            textures = f", photo textures from {', '.join(ARGS.texture_dir)}" if ARGS.texture_dir else ""
            print(f"rendered {ARGS.scenes} held-out scenes (seed {ARGS.seed}, rig {ARGS.rig}, {height} x {width}"
                  f"{textures}) in {time.perf_counter() - started:.1f} s")
        result = held_out(data, methods, device)
    base = result["methods"].get("plane sweep")
    print(f"\nheld-out synthetic views: {result['views']} ({ARGS.views} views each)")
    print(f"{'method':<24} {'within 1%':>10} {'within 2%':>10} {'mean rel err':>13} {'s/view':>8}"
          + (f"   {'x sweep (1%)':>12} {'x sweep (rel err)':>17}" if base else ""))
    for name, m in result["methods"].items():
        ratios = (f"   {m['within_1pct'] / base['within_1pct']:>12.2f} {m['rel_error'] / base['rel_error']:>17.2f}"
                  if base else "")
        print(f"{name:<24} {m['within_1pct']:>10.4f} {m['within_2pct']:>10.4f} {m['rel_error']:>13.4f} "
              f"{m['seconds_per_view']:>8.2f}" + ratios)
    if ARGS.worst:
        names = list(result["methods"])
        first = names[0]
        worst = sorted((v for v in result["per_view"] if first in v), key=lambda v: -v[first]["rel_error"])[: ARGS.worst]
        print(f"\nthe {len(worst)} views of the largest mean relative error of {first}: within 1% / mean rel err")
        print(f"{'view':<24}" + "".join(f" {name[:20]:>21}" for name in names))
        for v in worst:
            print(f"{v['view']:<24}" + "".join(
                f" {v[n]['within_1pct']:>10.3f} {v[n]['rel_error']:>10.3f}" if n in v else f" {'':>21}" for n in names))
    if result["range_misses"]:
        print("\nshare of valid pixels whose true depth lies outside each stage's search range (the next stage "
              "searches only around this one's depth)")
        print(f"{'method':<24}" + "".join(f" {f'at {scale}':>8}" for scale in ("1/8", "1/4", "1/2", "1/1")))
        for name, shares in result["range_misses"].items():
            print(f"{name:<24}" + "".join(f" {'-':>8}" if share != share else f" {share:>8.4f}" for share in shares))
    for name, table in result["calibration"].items():
        threshold = choose_threshold(table)
        kept, right = table.kept_above(threshold)
        print(f"\ncalibration of {name} (held-out views): share within 1% per confidence bin")
        print(table.format())
        print(f"chosen threshold {threshold:.1f}: keeps {kept:.3f} of the pixels, {right:.3f} of them within 1%")
    if ARGS.real is not None:
        max_h, max_w = (int(v) for v in ARGS.real_max_size.lower().split("x"))
        print(f"\nreal scene {ARGS.real} (no ground truth): share of pixels agreeing with >= 2 of 4 sources "
              f"(< 1 px, < 1% depth)" + ("; etmvs fuse defaults: share kept, agreement of the kept" if ARGS.fuse
                                         else ""))
        shares = {}
        for name, method in methods.items():
            started = time.perf_counter()
            share, fused = agreement(ARGS.real, method, max_h, max_w, ARGS.views,
                                     checkpoints.get(name) if ARGS.fuse else None, (None, *ARGS.fuse_conf))
            shares[name] = share
            print(f"{name:<24} {share:>8.4f}   ({time.perf_counter() - started:.0f} s)")
            for entry, conf in zip(fused, (None, *ARGS.fuse_conf)):
                how = "etmvs fuse defaults" if conf is None else "--conf given"
                print(f"{'':<24} {how}: conf > {entry['conf']:g}, {entry['levels']}, keeps {entry['kept']:.4f} of the pixels "
                      f"({entry['points']} points), {entry['kept_agreement']:.4f} of them agreeing")
        if "plane sweep" in shares:
            for name, share in shares.items():
                if name != "plane sweep":
                    print(f"{name:<24} agreement x{share / max(shares['plane sweep'], 1e-9):.2f} the plane sweep")
    return 0


if __name__ == "__main__":
    sys.exit(main())
