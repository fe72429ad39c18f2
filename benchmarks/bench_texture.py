"""Texture quality on photos the texture never saw: the model textured from every photo but every
``--every``-th, rendered from the held-back photos' cameras and compared with those photos (PSNR
and SSIM over the pixels every rendering covers), against vertex-coloured meshes rendered the
same way:

- ``vertex, all photos``: ``mesh.ply`` with its own vertex colours. They come from the fused
  cloud, whose points took their colours from every photo, the held-back ones included, at
  positions their own depth maps put them: this comparison favours the vertex colours.
- ``vertex, same photos``: the same mesh, each vertex coloured from its nearest points (inverse
  distance, 8 points) of a cloud fused with the held-back views left out as reference views, so
  that its colours come from the photos the texture used.
- ``vertex, model faces``: the mesh decimated to the model's faces (the mesh the texture is
  made for) with its own vertex colours (from every photo, as the first).

Each rendering is scored as it is and brought to the held-back photo's exposure (one gain per
colour channel, fitted by least squares over the compared pixels: ``exposure-matched``): the
photos of one capture differ in exposure by 10-20 % (phones choose it shot by shot), which no
rendering can know, and PSNR counts that difference over every pixel.

    python benchmarks/bench_texture.py runs/dino [--every 8] [--faces 200000] [--texture-size 4096]
        [--blend-views 16] [--blend-weights equal|area]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.evaluation.image_metrics import exposure_matched, masked_psnr, masked_ssim
from etmvs_cli.surface.model import decimate, scene_views
from etmvs_cli.surface.render import render_textured, render_vertex_colours
from etmvs_cli.surface.texture import BLEND_WEIGHTS, TextureOptions, texture_mesh


def same_photo_colours(workspace: Path, held: list[int], vertices: np.ndarray, neighbours: int = 8) -> np.ndarray:
    """(V, 3) colours for ``vertices`` from a cloud fused without the ``held`` reference views."""
    import tempfile

    from scipy.spatial import cKDTree

    from etmvs_cli.fusion import FusionOptions, fuse_workspace
    from etmvs_cli.io.mvsnet import read_pair

    depth_dir = workspace / "depth"
    references = [entry.ref for entry in read_pair(depth_dir / "pair.txt") if entry.ref not in held]
    with tempfile.TemporaryDirectory() as folder:
        cloud = fuse_workspace(depth_dir, Path(folder) / "cloud.ply",
                               FusionOptions(views=references, normals="none", write_stats=False))
    distance, index = cKDTree(cloud.points).query(vertices, k=neighbours, workers=-1)
    weight = 1.0 / np.maximum(distance, 1e-12)
    return (cloud.colors[index].astype(np.float64) * weight[..., None]).sum(axis=1) / weight.sum(axis=1, keepdims=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("workspace", type=Path, help="a workspace of etmvs reconstruct (scene/ and mesh.ply)")
    parser.add_argument("--every", type=int, default=8, help="hold back views 0, N, 2N, ...")
    parser.add_argument("--faces", type=int, default=200_000)
    parser.add_argument("--texture-size", type=int, default=4096)
    parser.add_argument("--blend-views", type=int, default=TextureOptions.blend_views)
    parser.add_argument("--blend-weights", choices=BLEND_WEIGHTS, default=TextureOptions.blend_weights)
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args()

    import open3d as o3d

    scene = args.workspace / "scene"
    every_view = scene_views(scene)
    held = list(range(0, len(every_view), args.every))
    sources = scene_views(scene, exclude=held)
    full = o3d.io.read_triangle_mesh(str(args.workspace / "mesh.ply"))
    decimated, _ = decimate(o3d.io.read_triangle_mesh(str(args.workspace / "mesh.ply")), args.faces)
    print(f"mesh.ply {len(full.triangles):,} faces, the model {len(decimated.triangles):,}")
    started = time.perf_counter()
    textured, report = texture_mesh(np.asarray(decimated.vertices), np.asarray(decimated.triangles), sources,
                                    TextureOptions(size=args.texture_size, blend_views=args.blend_views, blend_weights=args.blend_weights,
                                                   candidates=max(TextureOptions.candidates, args.blend_views)),
                                    vertex_colours=np.asarray(decimated.vertex_colors) * 255)
    fair_colours = same_photo_colours(args.workspace, held, np.asarray(full.vertices))
    print(f"{args.workspace}: {len(every_view)} views, held back {held}; texture from {len(sources)} in "
          f"{time.perf_counter() - started:.1f} s ({report.patches} patches, scale {report.scale})")
    names = ("texture", "vertex_all_photos", "vertex_same_photos", "vertex_model_faces")
    print(f"{'view':>5} {'pixels':>9} | " + " | ".join(f"{name:>18} PSNR   SSIM" for name in names)
          + "   (as rendered; exposure-matched below each)")
    rows = []
    for view_index in held:
        view = every_view[view_index]
        photo = view.load_rgb()
        args_cam = (view.intrinsic, view.extrinsic, view.height, view.width)
        texture_image, texture_covered = render_textured(textured, *args_cam)
        full_image, full_covered = render_vertex_colours(np.asarray(full.vertices), np.asarray(full.triangles),
                                                         np.asarray(full.vertex_colors) * 255, *args_cam)
        fair_image, _ = render_vertex_colours(np.asarray(full.vertices), np.asarray(full.triangles), fair_colours,
                                              *args_cam)
        model_image, model_covered = render_vertex_colours(
            np.asarray(decimated.vertices), np.asarray(decimated.triangles), np.asarray(decimated.vertex_colors) * 255,
            *args_cam)
        mask = texture_covered & full_covered & model_covered
        row = {"view": view_index, "pixels": int(mask.sum())}
        for name, image in zip(names, (texture_image, full_image, fair_image, model_image)):
            matched = exposure_matched(image, photo, mask)
            row[name] = {"psnr": masked_psnr(image, photo, mask), "ssim": masked_ssim(image, photo, mask),
                         "psnr_matched": masked_psnr(matched, photo, mask),
                         "ssim_matched": masked_ssim(matched, photo, mask)}
        rows.append(row)
        print(f"{view_index:>5} {row['pixels']:>9} | "
              + " | ".join(f"{'':>18} {row[n]['psnr']:>5.2f} {row[n]['ssim']:>6.3f}" for n in names))
        print(f"{'':>5} {'matched':>9} | "
              + " | ".join(f"{'':>18} {row[n]['psnr_matched']:>5.2f} {row[n]['ssim_matched']:>6.3f}" for n in names))
        if view_index == held[0]:
            side = np.concatenate([photo, texture_image, fair_image], axis=1)[:, :, ::-1]
            cv2.imwrite(str(args.workspace / "texture_check.jpg"), side)
    metrics = ("psnr", "ssim", "psnr_matched", "ssim_matched")
    mean = {name: {metric: float(np.mean([r[name][metric] for r in rows])) for metric in metrics} for name in names}
    for suffix, label in (("", "mean"), ("_matched", "matched")):
        print(f"{'mean':>5} {label if suffix else '':>9} | " + " | ".join(
            f"{'':>18} {mean[n]['psnr' + suffix]:>5.2f} {mean[n]['ssim' + suffix]:>6.3f}" for n in names))
    for suffix, label in (("", "as rendered"), ("_matched", "exposure-matched")):
        for name in names[1:]:
            print(f"texture - {name}, {label}: {mean['texture']['psnr' + suffix] - mean[name]['psnr' + suffix]:+.2f} dB "
                  f"PSNR, {mean['texture']['ssim' + suffix] - mean[name]['ssim' + suffix]:+.3f} SSIM")
    if args.json:
        args.json.write_text(json.dumps({"held": held, "rows": rows, "mean": mean}, indent=1))


if __name__ == "__main__":
    main()
