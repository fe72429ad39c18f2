"""``etmvs synth``: render procedural training scenes with exact depth."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from etmvs_cli.cli.app import app
from etmvs_cli.cli.common import console, parse_size, progress_bar, reports_errors


@app.command()
@reports_errors
def synth(
    out: Path = typer.Argument(..., help="Folder to write the data set into (created; finished scenes are kept)."),
    scenes: int = typer.Option(100, "--scenes", "-n", help="Number of scenes to render."),
    views: int = typer.Option(0, "--views", help="Views per scene (0: 20 for --layout mvsnet, 49 for dtu)."),
    image_size: str = typer.Option("512x640", "--image-size", help="Image size HEIGHTxWIDTH."),
    seed: int = typer.Option(0, "--seed", help="Base seed; scene i is drawn from (seed, i) alone."),
    rig: str = typer.Option("mixed", "--rig",
                            help="Camera rig: dtu (sphere cap), handheld, ring (long lens around an object "
                                 "with no table, as on a turntable), or mixed (dtu and handheld, no ring)."),
    layout: str = typer.Option("mvsnet", "--layout",
                               help="mvsnet (images/, cams/, pair.txt, depth_gt/, masks/ per scene) or dtu "
                                    "(the DTU training layout: Cameras/, Rectified/, Depths_raw/)."),
    supersample: int = typer.Option(2, "--supersample", help="Rays per pixel side for anti-aliased colour."),
    lighting_jitter: float = typer.Option(0.15, "--lighting-jitter",
                                          help="Light and exposure change between views (radians / stops)."),
    weak_textures: float = typer.Option(0.2, "--weak-textures",
                                        help="Share of surfaces with a weak, almost uniform texture (0-1)."),
    texture_dirs: list[str] = typer.Option([], "--texture-dir",
                                           help="Photographs to texture surfaces with: a folder (searched "
                                                "recursively), an image file, or 'scikit-image' for the public-"
                                                "domain and CC0 photos scikit-image ships. Repeatable. Never use "
                                                "images that come with ground-truth depth."),
    photo_share: float = typer.Option(0.5, "--photo-share",
                                      help="With --texture-dir: share of surfaces given a photographic texture "
                                           "(crop, colour, exposure, blur, JPEG and noise changes); the rest "
                                           "stay procedural. Views then also get lens blur and JPEG quality "
                                           "changes."),
    depth_format: str = typer.Option("pfm", "--depth-format",
                                     help="Depth maps (mvsnet layout): pfm, npy (float32) or npy16 (float16, "
                                          "5e-4 relative precision, compresses ten times better)."),
    workers: int = typer.Option(1, "--workers", "-j", help="Processes rendering scenes in parallel."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Render scenes again even if finished."),
) -> None:
    """Render procedural scenes (open3d ray casting) into a training data set with exact depth."""
    from etmvs_cli.training.synth import SynthOptions, generate

    height, width = parse_size(image_size, "--image-size")
    options = SynthOptions(scenes=scenes, views=views, height=height, width=width, seed=seed, rig=rig,
                           layout=layout, supersample=supersample, lighting_jitter=lighting_jitter,
                           weak_texture_share=weak_textures, texture_sources=tuple(texture_dirs),
                           photo_share=photo_share,
                           depth_format=depth_format, workers=workers, overwrite=overwrite)
    options.validate()
    started = time.monotonic()
    with progress_bar() as progress:
        task = progress.add_task("rendering scenes", total=scenes)
        summaries = generate(out, options, on_scene=lambda _: progress.advance(task))
    rendered = sum(not s.skipped for s in summaries)
    console.print(f"{rendered} scenes rendered, {len(summaries) - rendered} already there, "
                  f"{sum(s.views for s in summaries)} views in {out} ({time.monotonic() - started:.1f} s)")
