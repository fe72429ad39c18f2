"""Which image pairs to match: every pair, or each frame of a video with its successors."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from etmvs_cli.poses.options import SfmOptions


def looks_like_video(names: list[str]) -> bool:
    """Whether file names are numbered frames: one shared prefix and suffix around a number
    that grows by small steps (``frame_0001.jpg``, ``frame_0002.jpg``, ...)."""
    parts = [re.fullmatch(r"(.*?)(\d+)(\D*)", Path(n).stem + Path(n).suffix) for n in names]
    if len(names) < 2 or any(p is None for p in parts):
        return False
    if len({(p.group(1), p.group(3)) for p in parts}) != 1:
        return False
    numbers = sorted(int(p.group(2)) for p in parts)
    steps = np.diff(numbers)
    return bool(len(steps) and steps.min() > 0 and np.median(steps) <= 10)


def choose_matcher(options: SfmOptions, names: list[str]) -> str:
    """``exhaustive`` or ``sequential`` for ``options.matcher`` and these image names."""
    if options.matcher != "auto":
        return options.matcher
    if len(names) <= options.exhaustive_limit or not looks_like_video(names):
        return "exhaustive"
    return "sequential"
