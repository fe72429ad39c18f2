"""Depth-map error metrics (the paper's depth ablation; also used for validation in training).

Pure tensor functions: torch tensors on any device, or numpy arrays. A pixel is valid where the
mask is set, the ground truth is finite and positive and the prediction is finite.
"""

from __future__ import annotations

import math

import numpy as np
import torch

#: Absolute error thresholds in scene units (mm on DTU) and relative ones (fractions of the depth).
ABS_THRESHOLDS = (2.0, 4.0, 8.0)
REL_THRESHOLDS = (0.01, 0.02)


def metric_names(
    abs_thresholds: tuple[float, ...] = ABS_THRESHOLDS, rel_thresholds: tuple[float, ...] = REL_THRESHOLDS
) -> list[str]:
    """The keys of :func:`depth_error_metrics`, in order."""
    return (
        ["abs_error", "rel_error"]
        + [f"within_{100 * t:g}pct" for t in rel_thresholds]
        + [f"within_{t:g}" for t in abs_thresholds]
        + ["valid_pixels"]
    )


def depth_error_metrics(
    pred: torch.Tensor | np.ndarray,
    gt: torch.Tensor | np.ndarray,
    mask: torch.Tensor | np.ndarray | None = None,
    abs_thresholds: tuple[float, ...] = ABS_THRESHOLDS,
    rel_thresholds: tuple[float, ...] = REL_THRESHOLDS,
) -> dict[str, float]:
    """Errors of ``pred`` against ``gt`` over the valid pixels; all three of one shape (any,
    e.g. (H, W) or (B, H, W)).

    Returns ``abs_error`` (mean |pred - gt|), ``rel_error`` (mean |pred - gt| / gt),
    ``within_1pct``/``within_2pct`` (share with |pred - gt| <= 1 % / 2 % of gt),
    ``within_2``/``within_4``/``within_8`` (share with |pred - gt| <= 2 / 4 / 8 units; the
    keys follow the thresholds given) as floats in [0, 1], and ``valid_pixels``. With no valid
    pixel every metric is NaN.
    """
    pred_t, gt_t = torch.as_tensor(pred), torch.as_tensor(gt)
    if pred_t.shape != gt_t.shape:
        raise ValueError(f"prediction {tuple(pred_t.shape)} and ground truth {tuple(gt_t.shape)} differ in shape")
    dtype = torch.promote_types(torch.promote_types(pred_t.dtype, gt_t.dtype), torch.float32)
    pred_t, gt_t = pred_t.to(dtype), gt_t.to(device=pred_t.device, dtype=dtype)
    valid = torch.isfinite(gt_t) & (gt_t > 0) & torch.isfinite(pred_t)
    if mask is not None:
        mask_t = torch.as_tensor(mask).to(device=pred_t.device)
        if mask_t.shape != pred_t.shape:
            raise ValueError(f"mask {tuple(mask_t.shape)} and prediction {tuple(pred_t.shape)} differ in shape")
        valid &= mask_t.bool()
    count = int(valid.sum().item())
    names = metric_names(abs_thresholds, rel_thresholds)
    if count == 0:
        return {**{name: math.nan for name in names[:-1]}, "valid_pixels": 0}
    error = (pred_t[valid] - gt_t[valid]).abs()
    relative = error / gt_t[valid]
    values = [error.mean(), relative.mean()]
    values += [(relative <= t).to(dtype).mean() for t in rel_thresholds]
    values += [(error <= t).to(dtype).mean() for t in abs_thresholds]
    return {**dict(zip(names, torch.stack(values).tolist())), "valid_pixels": count}
