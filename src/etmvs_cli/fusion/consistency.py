"""What every geometric-consistency rule of depth-map fusion shares.

A rule looks at the round trip of each reference pixel through each source view
(:func:`etmvs_cli.geometry.reprojection.reproject_through_sources`), summarised as the pixel
distance ``dist`` and the relative depth difference ``rel`` (both (S, N)), and says which pixels
pass and which sources are averaged into a passing pixel's depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor


@dataclass(frozen=True)
class Consistency:
    """Outcome of a consistency rule for N reference pixels and S sources.

    ``geometric`` (N,) bool: the pixel passes; ``weight`` (S, N) float, 1.0 where that source's
    reprojected depth joins the average (it is then finite) and 0.0 elsewhere; ``used_count``
    (N,) int: how many sources have weight 1.
    """

    geometric: Tensor
    weight: Tensor
    used_count: Tensor


class ConsistencyRule(Protocol):
    """A geometric-consistency rule (see :mod:`etmvs_cli.fusion.dynamic`, :mod:`etmvs_cli.fusion.pcd`)."""

    name: str
    #: confidence above which a pixel keeps its own depth instead of the average (None: never)
    keep_reference_above: float | None

    def check(self, dist: Tensor, rel: Tensor) -> Consistency:
        """``dist``, ``rel`` (S, N) -> :class:`Consistency`."""
        ...

    def describe(self) -> dict:
        """The rule's name and thresholds, for the statistics file."""
        ...


def average_depth(ref_depth: Tensor, trip_depth: Tensor, consistency: Consistency) -> Tensor:
    """``(d + sum of the used reprojected depths) / (1 + their count)``.

    ``ref_depth`` (N,), ``trip_depth`` (S, N) -> (N,).
    """
    # a depth of a source with weight 0 may be NaN or infinite: its product is cleared to 0
    total = torch.mul(trip_depth, consistency.weight).nan_to_num_(nan=0.0).sum(0).add_(ref_depth)
    return total / (consistency.used_count + 1).to(total.dtype)
