"""Depth hypotheses of each cascade stage, uniform in inverse depth (section 5)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def _fractions(num_depths: int, height: int, width: int, like: Tensor) -> Tensor:
    """``t_i = i / (D - 1)`` as a float32 (1, D, height, width) tensor (computed before any product)."""
    steps = torch.arange(num_depths, dtype=like.dtype, device=like.device).reshape(1, -1, 1, 1)
    return steps.repeat(1, 1, height, width) / (num_depths - 1)


def initial_hypotheses(depth_min: Tensor, depth_max: Tensor, num_depths: int, height: int, width: int) -> Tensor:
    """Stage-1 hypotheses, far to near, the same for every pixel.

    ``d_i = 1 / (1/d_max + (1/d_min - 1/d_max) t_i)``.

    Args:
        depth_min, depth_max: (B,).

    Returns:
        (B, D, height, width).
    """
    inverse_near = 1.0 / depth_min
    inverse_far = 1.0 / depth_max
    t = _fractions(num_depths, height, width, depth_min)
    inverse = inverse_far[:, None, None, None] + (inverse_near - inverse_far)[:, None, None, None] * t
    return 1.0 / inverse


def inverse_depth_bounds(depth: Tensor, hypotheses: Tensor, ratio: float) -> tuple[Tensor, Tensor]:
    """Inverse-depth bounds of the next stage's range around a stage's depth.

    ``itv = 1/h[2] - 1/h[1]``; returns ``(1/d + ratio*itv, 1/d - ratio*itv)`` (near, far).

    Args:
        depth: (B, h, w); hypotheses: (B, D, h, w) of the same stage.

    Returns:
        two (B, h, w) tensors.
    """
    interval = 1.0 / hypotheses[:, 2, :, :] - 1.0 / hypotheses[:, 1, :, :]
    inverse_depth = 1 / depth
    return inverse_depth + ratio * interval, inverse_depth - ratio * interval


def refined_hypotheses(inverse_near: Tensor, inverse_far: Tensor, num_depths: int, height: int, width: int) -> Tensor:
    """Later-stage hypotheses between per-pixel inverse-depth bounds, resized to the new grid.

    Args:
        inverse_near, inverse_far: (B, h, w) on the previous stage's grid.

    Returns:
        (B, D, height, width): ``1 / trilinear_resize(inv_far + (inv_near - inv_far) t_i)``
        (align_corners=True).
    """
    t = _fractions(num_depths, inverse_near.shape[-2], inverse_near.shape[-1], inverse_near)
    inverse = inverse_far[:, None, :, :] + (inverse_near - inverse_far)[:, None, :, :] * t
    inverse = F.interpolate(inverse.unsqueeze(1), [num_depths, height, width], mode="trilinear",
                            align_corners=True).squeeze(1)
    return 1.0 / inverse
