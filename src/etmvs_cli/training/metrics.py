"""Diagnostics logged during training: how far the cascade's ranges miss, and depth errors."""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor

from etmvs_cli.evaluation.depth_metrics import depth_error_metrics


def range_miss(hypotheses: Tensor, depth_gt: Tensor, mask: Tensor) -> Tensor:
    """Share of valid pixels whose ground truth lies outside the stage's hypothesis range.

    A stage cannot put a pixel closer to the truth than its nearest hypothesis, and the next
    stage searches only around it, so a miss here is an error no later stage repairs.

    Args:
        hypotheses: (B, D, h, w); depth_gt, mask: (B, h, w).

    Returns:
        () float tensor in [0, 1] (0 when no pixel is valid).
    """
    low = hypotheses.amin(dim=1)
    high = hypotheses.amax(dim=1)
    valid = mask > 0.5
    outside = ((depth_gt < low) | (depth_gt > high)) & valid
    return outside.sum().float() / valid.sum().clamp(min=1).float()


def depth_metrics(pred: Tensor, gt: Tensor, mask: Tensor) -> dict[str, float]:
    """:func:`etmvs_cli.evaluation.depth_metrics.depth_error_metrics` of ``pred`` against ``gt``
    where ``mask`` > 0.5 ((B, H, W) each): mean absolute and relative error, shares within 1% and
    2% relative and within 2, 4 and 8 scene units, and ``valid_pixels``."""
    return depth_error_metrics(pred, gt, mask > 0.5)


def stage_range_misses(outputs: Sequence, depth_gts: Sequence[Tensor], masks: Sequence[Tensor]) -> list[Tensor]:
    """:func:`range_miss` of every stage (tensors, no host sync)."""
    return [range_miss(o.hypotheses.detach(), d, m) for o, d, m in zip(outputs, depth_gts, masks)]
