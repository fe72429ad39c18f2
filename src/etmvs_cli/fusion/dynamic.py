"""Dynamic-check fusion (D2HC style): the rule behind the published DTU numbers.

For levels i = 1..10 a source agrees with a reference pixel at level i when its round trip lands
within ``i / 2`` pixels and ``log10(max(i, 1.05)) / 1000`` relative depth. The pixel passes
when, for some i, at least i sources agree at level i: one very close source suffices, looser
agreement needs more witnesses. Its depth is the mean of its own and of the sources agreeing at
the loosest level, except where the confidence exceeds 0.75, where its own depth is kept.

Both thresholds grow with i, so "agrees at level i" holds for every i from a source's smallest
passing level on. The check therefore computes that level once per source and pixel and counts
levels per pixel, instead of evaluating ten masks.

The authors' Tanks and Temples scripts use the same rule with per-scene settings: thresholds
linear in i (``i * pixel_step`` pixels, ``i * relative_step`` relative depth), the witness
test only from level ``first_level`` on, and no reference-depth rule (see
:data:`etmvs_cli.fusion.fuse.PRESETS`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from etmvs_cli.errors import InputError
from etmvs_cli.fusion.consistency import Consistency


@dataclass(frozen=True)
class DynamicCheck:
    """Levels 1..``levels``: within ``i * pixel_step`` pixels and, with ``relative_step`` None
    (DTU), ``log10(max(i, 1.05)) / 1000`` relative depth, else ``i * relative_step``. A pixel
    passes when some level i >= ``first_level`` has at least i sources agreeing."""

    levels: int = 10
    keep_reference_above: float | None = 0.75
    first_level: int = 1
    pixel_step: float = 0.5
    relative_step: float | None = None

    name = "dynamic"

    def __post_init__(self) -> None:
        if not 1 <= self.levels <= 60:
            raise InputError(f"dynamic check levels must be in 1..60, got {self.levels}")
        if not 1 <= self.first_level <= self.levels:
            raise InputError(f"the dynamic check's first level must be in 1..{self.levels}, got {self.first_level}")
        if not self.pixel_step > 0 or (self.relative_step is not None and not self.relative_step > 0):
            raise InputError("the dynamic check's pixel and relative steps must be positive")

    def thresholds(self) -> list[tuple[float, float]]:
        """``(max pixel distance, max relative depth difference)`` of levels 1..``levels``."""
        if self.relative_step is None:
            return [(i * self.pixel_step, math.log10(max(i, 1.05)) / 1000) for i in range(1, self.levels + 1)]
        return [(i * self.pixel_step, i * self.relative_step) for i in range(1, self.levels + 1)]

    def agreement_level(self, dist: Tensor, rel: Tensor) -> Tensor:
        """Smallest level, 0-based, at which each source agrees; ``levels`` where none; (S, N) int32."""
        return self._level(dist, rel).to(torch.int32)

    def _level(self, dist: Tensor, rel: Tensor) -> Tensor:
        """:meth:`agreement_level` as a float tensor before the cast, which truncates (S, N).

        Distance: ``dist < i / 2`` holds from ``i - 1 = floor(2 dist)`` on. Depth: with
        ``g = 10 ** (1000 rel)``, ``rel < log10(max(i, 1.05)) / 1000`` holds from ``i - 1 = 0``
        when ``g < 1.05`` and from ``i - 1 = floor(g)`` otherwise. The level is the floor of the
        larger of ``2 dist`` and that ``g`` (floor is monotone, and the int32 cast of a
        non-negative number is its floor), capped at ``levels``. NaN counts as no agreement.
        Linear thresholds: ``x < i * step`` holds from ``i - 1 = floor(x / step)`` on.
        """
        if self.relative_step is None:
            growth = torch.mul(rel, 1000.0 * math.log2(10.0)).exp2_().nan_to_num_(nan=math.inf)
            growth = F.threshold(growth, _BELOW_1_05, 0.0, inplace=True)  # growth < 1.05 -> 0, in one pass
        else:
            growth = torch.mul(rel, 1.0 / self.relative_step).nan_to_num_(nan=math.inf)
        level = torch.maximum(dist * (1.0 / self.pixel_step), growth, out=growth)
        cap = float(self.levels)
        return level.nan_to_num_(nan=cap, posinf=cap).clamp_(max=cap)

    def check(self, dist: Tensor, rel: Tensor) -> Consistency:
        """``dist``, ``rel`` (S, N) -> pixels with, for some i, at least i sources agreeing at level i."""
        level = self._level(dist, rel)
        # 1.0 where a source agrees at some level (level < levels), else 0.0: float arithmetic
        # is much cheaper here than a boolean mask
        weight = torch.sub(self.levels, level).sign_()
        geometric, used_count = _witness_test(level.to(torch.int32), self.levels, self.first_level)
        return Consistency(geometric=geometric, weight=weight, used_count=used_count)

    def describe(self) -> dict:
        return {"name": self.name, "levels": [{"max_reproj_px": px, "max_rel_depth": rel}
                                              for px, rel in self.thresholds()],
                "first_level": self.first_level, "keep_reference_above": self.keep_reference_above}


#: the largest float32 below float32(1.05): ``x > _BELOW_1_05`` is ``not x < 1.05`` in float32
_BELOW_1_05 = float(np.nextafter(np.float32(1.05), np.float32(0.0)))

_FIELD_BITS = 5  # a count of at most 15 plus a carry bit


def _witness_test(level: Tensor, levels: int, first: int = 1) -> tuple[Tensor, Tensor]:
    """For ``level`` (S, N) int32 in 0..levels: does some k in first..levels have at
    least k sources with ``level < k``? Returns that (N,) bool and ``(level < levels).sum(0)``.

    Counting per level would take ``levels`` passes over (S, N). Instead each source adds, in
    one int64 per pixel, 1 to a 5-bit field for every k with ``level < k`` (a table lookup),
    so one sum over sources gives all the counts; adding ``16 - k`` to field k then sets its
    top bit exactly where the count reaches k. Needs S <= 15; otherwise counts level by level.
    """
    num_sources = level.shape[0]
    if num_sources > 15 or levels * _FIELD_BITS > 62:
        counts = torch.stack([(level < k).sum(0) for k in range(1, levels + 1)])  # (levels, N)
        witnesses = torch.arange(1, levels + 1, device=level.device)[:, None]
        return (counts >= witnesses)[first - 1:].any(0), counts[-1]
    field = [1 << (_FIELD_BITS * (k - 1)) for k in range(1, levels + 1)]  # field of k = 1..levels
    contribution = torch.tensor([sum(field[k - 1] for k in range(lvl + 1, levels + 1)) for lvl in range(levels + 1)],
                                dtype=torch.int64, device=level.device)  # level -> its fields
    lookup = contribution.index_select(0, level.view(-1))
    counts = lookup.view(num_sources, -1).sum(0)  # (N,) packed counts
    bias = sum((16 - k) * field[k - 1] for k in range(1, levels + 1))
    top_bits = sum(16 * field[k - 1] for k in range(first, levels + 1))
    geometric = ((counts + bias) & top_bits) != 0
    used_count = (counts >> (_FIELD_BITS * (levels - 1))) & 31
    return geometric, used_count
