"""How structure from motion grows with the number of photos: a synthetic capture of 50-400 views.

Renders (once, cached in ``--work``) one procedural object scene of ``etmvs synth`` seen by
``--rig-views`` (400) cameras on a sphere cap (the ``dtu`` rig), JPEG at ``--size``; the capture of n
views takes every (max / n)-th of them (linked under names that do not tell the order, as in
a folder of unordered photos), so each n covers the same cap more densely. For each n it runs
``run_sfm`` with the default options (``--matcher auto``: exhaustive up to 61 photos, retrieval
with 30 neighbours beyond; the incremental mapper) but one camera model (``SIMPLE_RADIAL``), then
the global mapper on the same features and matches, and prints a table row for each: seconds per
step, candidate and verified pairs, the registered share and the pose error against the rendered
cameras (after a similarity alignment). Results are appended to ``--work/results.json`` as they
come, and the plot (``--plot``) is drawn from it.

    python benchmarks/bench_sfm_scale.py [--views 50,100,200,400]
        [--size 240x320] [--threads -1] [--camera-model SIMPLE_RADIAL] [--work DIR]
        [--plot docs/images/sfm_scaling.png] [--plot-only]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import ReconstructionError
from etmvs_cli.geometry.alignment import pose_errors
from etmvs_cli.poses.colmap import colmap_logging, read_colmap_model
from etmvs_cli.poses.options import SfmOptions
from etmvs_cli.poses.sfm import run_sfm

REPO = Path(__file__).resolve().parents[1]


def render_capture(folder: Path, views: int, height: int, width: int, seed: int) -> dict[str, np.ndarray]:
    """Render (or reuse) ``views`` JPEGs ``view_NNNN.jpg`` in ``folder``; name -> (4, 4) true extrinsic."""
    from etmvs_cli.training.synth.render import Renderer, draw_lighting
    from etmvs_cli.training.synth.rigs import dtu_rig
    from etmvs_cli.training.synth.scene import build_scene
    from etmvs_cli.training.synth.textures import TextureStyle

    rng = np.random.default_rng(seed)
    scene = build_scene(rng, "object", TextureStyle())
    cameras = dtu_rig(rng, scene.centre, scene.radius, views, height, width)
    folder.mkdir(parents=True, exist_ok=True)
    renderer = None
    truth = {}
    for index, camera in enumerate(cameras):
        name = f"view_{index:04d}.jpg"
        truth[name] = camera.extrinsic
        lighting = draw_lighting(rng, scene, 0.15)
        if (folder / name).is_file():
            continue
        renderer = renderer or Renderer(scene, threads=0)
        image = renderer.images(camera, [lighting], rng, supersample=1)[0]
        cv2.imwrite(str(folder / name), np.round(image * 255).astype(np.uint8)[..., ::-1],
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
        if index % 50 == 0:
            print(f"rendered {index + 1}/{views}", flush=True)
    return truth


def unordered_name(name: str) -> str:
    """A name that does not tell the capture order (as in a folder of unordered photos), so that
    ``--matcher auto`` does not take the rendered frames for a video."""
    return hashlib.sha1(name.encode()).hexdigest()[:12] + ".jpg"


def subset(all_views: Path, names: list[str], count: int, out: Path) -> list[str]:
    """A folder ``out`` linking every (len / count)-th of ``names`` under :func:`unordered_name`."""
    step = len(names) / count
    chosen = [names[int(i * step)] for i in range(count)]
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for name in chosen:
        (out / unordered_name(name)).symlink_to(all_views / name)
    return chosen


def errors_row(names: list[str], extrinsics: np.ndarray, truth: dict) -> dict:
    true = np.array([truth[n] for n in names])
    errors = pose_errors(names, extrinsics[:, :3, :3], extrinsics[:, :3, 3], true[:, :3, :3], true[:, :3, 3])
    return {"rotation_error_deg": [float(np.median(errors.rotation_deg)), float(errors.rotation_deg.max())],
            "center_error": [float(np.median(errors.center_error)), float(errors.center_error.max())]}


def measure(photos: Path, work: Path, truth: dict, mapper: str, options: SfmOptions) -> dict:
    """One whole ``run_sfm`` with ``mapper``; its summary, total seconds and pose errors."""
    if work.exists():
        shutil.rmtree(work)
    started = time.perf_counter()
    row = {"mapper": mapper}
    try:
        result = run_sfm(photos, work, replace(options, mapper=mapper))
    except ReconstructionError as exc:
        return {**row, "error": str(exc), "total": time.perf_counter() - started}
    row.update(result.to_json())
    row["total"] = time.perf_counter() - started
    model = read_colmap_model(result.model_dir, result.image_dir)
    row.update(errors_row(model.names, model.extrinsics, truth))
    return row


def global_on_same_matches(photos: Path, work: Path, first: dict, truth: dict, options: SfmOptions) -> dict:
    """The global mapper on the features and matches of the run ``first`` left in ``work``: its
    mapping seconds, with the extraction and matching seconds of that run (the same work)."""
    from etmvs_cli.poses.images import scan_images
    from etmvs_cli.poses.mapping import mapper_models

    folder = scan_images(photos)
    database = work / "database_global.db"
    shutil.copyfile(work / "database.db", database)
    started = time.perf_counter()
    with colmap_logging(verbose=False):
        models = mapper_models("global", database, folder.root, work / "models_global",
                               replace(options, mapper="global"))
    mapping = time.perf_counter() - started
    shared = {k: first["seconds"][k] for k in ("features", "matching") if k in first["seconds"]}
    row = {"mapper": "global", "matcher": first["matcher"], "candidate_pairs": first["candidate_pairs"],
           "matched_pairs": first["matched_pairs"], "seconds": {**shared, "mapping": mapping},
           "total": sum(shared.values()) + mapping, "same_matches_as": "incremental"}
    if not models:
        return {**row, "registered": 0, "error": "no model"}
    best = models[0]
    images = sorted((best.images[i] for i in best.reg_image_ids()), key=lambda image: image.name)
    extrinsics = np.array([np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]]) for image in images])
    row.update(registered=len(images), **errors_row([image.name for image in images], extrinsics, truth))
    return row


def table(rows: list[dict]) -> str:
    lines = ["| views | mapper | matcher | candidate pairs | verified pairs | registered | features s | "
             "matching s | mapping s | guided s | total s | rotation error median / max (deg) |",
             "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        if "error" in row:
            lines.append(f"| {row['views']} | {row['mapper']} | failed: {row['error'][:60]} |")
            continue
        sec = row["seconds"]
        lines.append(
            f"| {row['views']} | {row['mapper']} | {row['matcher']} | {row['candidate_pairs']} | "
            f"{row['matched_pairs']} | {100 * row['registered'] / row['views']:.0f}% | {sec.get('features', 0):.1f} | "
            f"{sec.get('matching', 0):.1f} | {sec.get('mapping', 0):.1f} | {sec.get('guided', 0):.1f} | "
            f"{row['total']:.1f} | {row['rotation_error_deg'][0]:.2f} / {row['rotation_error_deg'][1]:.2f} |")
    return "\n".join(lines)


def plot(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    for mapper, marker in (("incremental", "o"), ("global", "s")):
        done = sorted((r for r in rows if r["mapper"] == mapper and "error" not in r), key=lambda r: r["views"])
        if not done:
            continue
        views = np.array([r["views"] for r in done])
        left.plot(views, [r["total"] for r in done], marker=marker, label=f"total, {mapper} mapper")
        left.plot(views, [r["seconds"].get("mapping", 0) + r["seconds"].get("guided", 0) for r in done],
                  marker=marker, linestyle=":", label=f"mapping, {mapper}")
        if mapper == "incremental":
            left.plot(views, [r["seconds"]["features"] for r in done], marker="^", linestyle="--", label="features")
            left.plot(views, [r["seconds"]["matching"] for r in done], marker="v", linestyle="--", label="matching")
            right.plot(views, [r["candidate_pairs"] for r in done], marker="o", label="candidate pairs")
            right.plot(views, [r["matched_pairs"] for r in done], marker="s", label="verified pairs")
            right.plot(views, 30 * views, color="grey", linestyle="--", label="k n (k = 30)")
            right.plot(views, views * (views - 1) / 2, color="grey", linestyle=":", label="every pair n(n-1)/2")
    all_views = sorted({r["views"] for r in rows})
    for axis, title, unit in ((left, "seconds per step", "seconds"), (right, "image pairs", "pairs")):
        axis.set_xscale("log")
        axis.set_yscale("log")
        axis.set_xticks(all_views, [str(v) for v in all_views])
        axis.minorticks_off()
        axis.set_xlabel("views")
        axis.set_ylabel(unit)
        axis.set_title(title)
        axis.grid(True, which="both", alpha=0.3)
        axis.legend(fontsize=7)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", default="50,100,200,400")
    parser.add_argument("--rig-views", type=int, default=400,
                        help="cameras of the rendered rig, each n takes every (rig / n)-th (at least max(--views))")
    parser.add_argument("--size", default="240x320", help="HEIGHTxWIDTH of the rendered photos")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--threads", type=int, default=-1)
    parser.add_argument("--camera-model", default="SIMPLE_RADIAL",
                        help="as --camera-model of etmvs sfm; auto would map twice (the renders carry no EXIF)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/etmvs_sfm_scale"))
    parser.add_argument("--plot", type=Path, default=REPO / "docs" / "images" / "sfm_scaling.png")
    parser.add_argument("--plot-only", action="store_true", help="draw the plot from --work/results.json")
    args = parser.parse_args()

    results_path = args.work / "results.json"
    rows = json.loads(results_path.read_text()) if results_path.is_file() else []
    if not args.plot_only:
        counts = sorted(int(v) for v in args.views.split(","))
        height, width = (int(v) for v in args.size.lower().split("x"))
        rig = max(args.rig_views, counts[-1])
        all_views = args.work / f"views_{rig}_{height}x{width}_seed{args.seed}"
        truth = render_capture(all_views, rig, height, width, args.seed)
        names = sorted(truth)
        truth.update({unordered_name(name): extrinsic for name, extrinsic in list(truth.items())})
        for count in counts:
            photos = args.work / f"n{count}"
            subset(all_views, names, count, photos)
            options = SfmOptions(num_threads=args.threads, camera_model=args.camera_model)
            first = {"views": count, **measure(photos, args.work / "sfm", truth, "incremental", options)}
            new = [first]
            if "error" not in first:
                new.append({"views": count, **global_on_same_matches(photos, args.work / "sfm", first, truth, options)})
            shutil.rmtree(args.work / "sfm", ignore_errors=True)
            for row in new:
                rows = [r for r in rows if (r["views"], r["mapper"]) != (count, row["mapper"])] + [row]
                results_path.write_text(json.dumps(rows, indent=1) + "\n")
                print(table([row]).splitlines()[-1], flush=True)
    rows.sort(key=lambda r: (r["views"], r["mapper"]))
    print(table(rows))
    plot(rows, args.plot)
    print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
