"""Training data sets: three folder layouts over one sample builder (:mod:`.core`)."""

from __future__ import annotations

from pathlib import Path

from etmvs_cli.errors import InputError
from etmvs_cli.training.datasets.blendedmvs import BlendedMVSLayout
from etmvs_cli.training.datasets.core import Layout, MVSTrainingDataset, SampleOptions, SampleSpec
from etmvs_cli.training.datasets.dtu import DTULayout
from etmvs_cli.training.datasets.mvsnet import MVSNetLayout

LAYOUT_NAMES = ("auto", "mvsnet", "dtu", "blendedmvs")


def detect_layout(root: str | Path) -> str:
    """``dtu``, ``blendedmvs`` or ``mvsnet`` from the files under ``root``."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("no such data set folder", root)
    if (root / "Cameras" / "pair.txt").is_file() or (root / "Rectified").is_dir():
        return "dtu"
    children = [p for p in root.iterdir() if p.is_dir()]
    if any((p / "blended_images").is_dir() for p in children):
        return "blendedmvs"
    if (root / "cams").is_dir() or any((p / "cams").is_dir() for p in children):
        return "mvsnet"
    raise InputError("not a training data set: expected the MVSNet layout ({scene}/images, cams, pair.txt, "
                     "depth_gt), the DTU training layout (Cameras/, Rectified/, Depths_raw/) or the BlendedMVS "
                     "layout ({scene}/blended_images, cams, rendered_depth_maps)", root)


def open_layout(kind: str, root: str | Path, list_file: str | Path | None = None) -> Layout:
    """The layout ``kind`` (one of :data:`LAYOUT_NAMES`) of the data set at ``root``."""
    if kind == "auto":
        kind = detect_layout(root)
    if kind == "mvsnet":
        return MVSNetLayout(root, list_file)
    if kind == "dtu":
        return DTULayout(root, list_file)
    if kind == "blendedmvs":
        return BlendedMVSLayout(root, list_file)
    raise InputError(f"--dataset must be one of {', '.join(LAYOUT_NAMES)}, got {kind!r}")


__all__ = [
    "BlendedMVSLayout",
    "DTULayout",
    "LAYOUT_NAMES",
    "Layout",
    "MVSNetLayout",
    "MVSTrainingDataset",
    "SampleOptions",
    "SampleSpec",
    "detect_layout",
    "open_layout",
]
