"""What every geometric-consistency rule of depth-map fusion shares.

A rule looks at the round trip of each reference pixel through each source view
(:func:`etmvs_cli.geometry.reprojection.reproject_through_sources`), summarised as the pixel
distance ``dist`` and the relative depth difference ``rel`` (both (S, N)), and says which pixels
pass and which sources are averaged into a passing pixel's depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from torch import Tensor


@dataclass(frozen=True)
class Consistency:
    """Outcome of a consistency rule for N reference pixels and S sources.

    ``geometric`` (N,) bool: the pixel passes; ``used`` (S, N) bool: that source's reprojected
    depth joins the average; ``used_count`` (N,) int: ``used.sum(0)``.
    """

    geometric: Tensor
    used: Tensor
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
    total = (trip_depth * consistency.used).sum(0) + ref_depth  # a product: faster than torch.where
    return total / (consistency.used_count + 1).to(total.dtype)
