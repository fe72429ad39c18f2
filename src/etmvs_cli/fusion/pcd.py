"""Fixed-threshold fusion ("pcd"): the authors' other fusion rule, and the original MVSNet rule.

A reference pixel is kept when at least ``min_views`` sources bring it back within
``max_reproj_px`` pixels and ``max_rel_depth`` relative depth; its depth becomes the mean of its
own and those sources' reprojected depths. The authors' setting (with confidence > 0.9) is
5 views, 0.25 px, 0.001; the original MVSNet rule is 3 views, 1 px, 0.01.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from etmvs_cli.errors import InputError
from etmvs_cli.fusion.consistency import Consistency


@dataclass(frozen=True)
class FixedThresholdCheck:
    min_views: int = 5
    max_reproj_px: float = 0.25
    max_rel_depth: float = 0.001

    name = "pcd"
    keep_reference_above = None

    def __post_init__(self) -> None:
        if self.min_views < 1:
            raise InputError(f"--min-views must be at least 1, got {self.min_views}")
        if not self.max_reproj_px > 0:
            raise InputError(f"--max-reproj-px must be positive, got {self.max_reproj_px}")
        if not self.max_rel_depth > 0:
            raise InputError(f"--max-rel-depth must be positive, got {self.max_rel_depth}")

    def check(self, dist: Tensor, rel: Tensor) -> Consistency:
        """``dist``, ``rel`` (S, N): a source agrees when ``dist < max_reproj_px`` and ``rel < max_rel_depth``."""
        used = (dist < self.max_reproj_px) & (rel < self.max_rel_depth)
        count = used.sum(0)
        return Consistency(geometric=count >= self.min_views, weight=used.to(dist.dtype), used_count=count)

    def describe(self) -> dict:
        return {"name": self.name, "min_views": self.min_views, "max_reproj_px": self.max_reproj_px,
                "max_rel_depth": self.max_rel_depth}
