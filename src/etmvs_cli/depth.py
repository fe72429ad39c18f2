"""Depth maps for a whole scene: the model over every reference view, resumable, atomic writes.

Output layout (the reference test layout, read by ``etmvs fuse`` and third-party tools)::

    OUT/depth_est/%08d.pfm     final-stage depth, network input resolution
    OUT/confidence/%08d.pfm    final-stage confidence, same size
    OUT/cams/%08d_cam.txt      cam file with intrinsics at depth-map resolution
    OUT/images/%08d.jpg        the resized reference image
    OUT/preview/%08d.png       image | depth | confidence, for people
    OUT/pair.txt               copied from the scene
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from etmvs_cli.device import resolve_device
from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import atomic_path
from etmvs_cli.io.mvsnet import CamFile, write_cam, write_pfm
from etmvs_cli.preview import depth_preview, write_image
from etmvs_cli.scene import Scene, ViewSet
from etmvs_cli.weights import default_weights

NUM_PLANES = 192


@dataclass
class DepthOptions:
    """What ``etmvs depth`` takes; the defaults are the DTU test preset."""

    weights: Path | None = None
    num_views: int = 5
    max_width: int = 1152
    max_height: int = 864
    views: list[int] | None = None
    device: str = "auto"
    interval_scale: float = 1.06
    ndepths: tuple[int, ...] = (8, 8, 4, 4)
    depth_ratios: tuple[float, ...] = (0.5, 0.5, 0.5, 0.5)
    overwrite: bool = False

    def validate(self) -> None:
        if self.num_views < 2:
            raise InputError(f"--num-views must be at least 2 (a reference and a source), got {self.num_views}")
        if self.max_width < 64 or self.max_height < 64:
            raise InputError("--max-width and --max-height must be at least 64")
        if self.interval_scale <= 0:
            raise InputError(f"--interval-scale must be positive, got {self.interval_scale}")
        if len(self.ndepths) != 4 or min(self.ndepths) < 2:
            raise InputError(f"--ndepths needs 4 values of at least 2, got {list(self.ndepths)}")
        if len(self.depth_ratios) != 4 or min(self.depth_ratios) <= 0:
            raise InputError(f"--depth-ratios needs 4 positive values, got {list(self.depth_ratios)}")


def resolve_weights(weights: Path | None) -> Path:
    """The checkpoint to use: ``weights`` if given, else the bundled one."""
    if weights is not None:
        if not Path(weights).is_file():
            raise InputError("no such checkpoint file", weights)
        return Path(weights)
    bundled = default_weights()
    if bundled is None:
        raise InputError(
            "no weights given and this installation bundles none: pass --weights PATH "
            "(an ET-MVSNet checkpoint, e.g. the authors' DTU model)"
        )
    return bundled


def output_paths(out_dir: Path, view: int) -> dict[str, Path]:
    """Where the outputs of ``view`` go."""
    return {
        "depth": out_dir / "depth_est" / f"{view:08d}.pfm",
        "confidence": out_dir / "confidence" / f"{view:08d}.pfm",
        "cam": out_dir / "cams" / f"{view:08d}_cam.txt",
        "image": out_dir / "images" / f"{view:08d}.jpg",
        "preview": out_dir / "preview" / f"{view:08d}.png",
    }


def view_is_done(out_dir: Path, view: int) -> bool:
    return all(p.is_file() for p in output_paths(out_dir, view).values())


def load_model(options: DepthOptions, device: torch.device) -> torch.nn.Module:
    """The network with the chosen weights on ``device``, prepared for inference (batch norm folded)."""
    from etmvs_cli.model import ETMVSNet, load_checkpoint
    from etmvs_cli.model.inference import prepare_for_inference

    model = ETMVSNet(ndepths=tuple(options.ndepths), depth_ratios=tuple(options.depth_ratios))
    model = load_checkpoint(resolve_weights(options.weights), model=model)
    return prepare_for_inference(model).to(device)


def predict(model: torch.nn.Module, views: ViewSet, device: torch.device) -> tuple[np.ndarray, np.ndarray]:
    """Final-stage ``(depth, confidence)``, both (H, W) float32, for one view set."""
    images = torch.from_numpy(views.images).unsqueeze(0).to(device)
    projections = [torch.from_numpy(p).unsqueeze(0).to(device) for p in views.proj_matrices]
    depth_min = torch.tensor([views.depth_min], dtype=torch.float32, device=device)
    depth_max = torch.tensor([views.depth_max], dtype=torch.float32, device=device)
    with torch.inference_mode():
        final = model(images, projections, depth_min, depth_max)[-1]
    return final.depth[0].cpu().numpy(), final.confidence[0].cpu().numpy()


def write_view_outputs(out_dir: Path, views: ViewSet, depth: np.ndarray, confidence: np.ndarray) -> None:
    """Write the five per-view files of ``views.view_ids[0]``, each atomically."""
    paths = output_paths(out_dir, views.view_ids[0])
    write_pfm(paths["depth"], depth)
    write_pfm(paths["confidence"], confidence)
    interval = (views.depth_max - views.depth_min) / (NUM_PLANES - 1)
    write_cam(
        paths["cam"],
        CamFile(views.extrinsic, views.intrinsic, views.depth_min, interval, NUM_PLANES, views.depth_max),
    )
    image_rgb = views.images[0].transpose(1, 2, 0)
    image_u8 = np.clip(image_rgb * 255 + 0.5, 0, 255).astype(np.uint8)
    write_image(paths["image"], image_u8[:, :, ::-1])
    write_image(paths["preview"], depth_preview(image_u8, depth, confidence))


def run_depth(
    scene_dir: str | Path,
    out_dir: str | Path,
    options: DepthOptions,
    on_view: Callable[[int, bool], None] | None = None,
    on_start: Callable[[int], None] | None = None,
) -> list[int]:
    """Estimate depth for the chosen views of an MVSNet-layout scene.

    Views whose five outputs already exist are skipped unless ``options.overwrite``.
    ``on_start(total)`` is called once with the number of views, ``on_view(view, skipped)``
    after each. Returns the ids of the views written in this call.
    """
    options.validate()
    scene = Scene(scene_dir)
    out_dir = Path(out_dir)
    views = options.views if options.views is not None else scene.view_ids
    missing = [v for v in views if v not in scene.pairs]
    if missing:
        raise InputError(f"--views names view(s) {missing} that pair.txt does not list", scene.root / "pair.txt")
    device = resolve_device(options.device)
    todo = [v for v in views if options.overwrite or not view_is_done(out_dir, v)]
    model = load_model(options, device) if todo else None
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_dir / "pair.txt") as tmp:
        shutil.copyfile(scene.root / "pair.txt", tmp)
    if on_start is not None:
        on_start(len(views))
    written = []
    for view in views:
        if view not in todo:
            if on_view is not None:
                on_view(view, True)
            continue
        view_set = scene.load_views(
            view, options.num_views, options.max_width, options.max_height, NUM_PLANES, options.interval_scale
        )
        depth, confidence = predict(model, view_set, device)
        write_view_outputs(out_dir, view_set, depth, confidence)
        written.append(view)
        if on_view is not None:
            on_view(view, False)
    return written
