"""Plane-sweep cost volume: warping, group-wise correlation, view aggregation (section 5).

Every function keeps the reference's float32 operation order (the matrix products, the
``z == 0`` guard, the normalisation of sample coordinates, the running sums over views), since
the depth maps of published checkpoints depend on those bits; at inference the correlation
and the view sums accumulate in place (fused multiply-adds), which moves them by rounding only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

#: Temperature of the softmax over depth that weights each source view.
VIEW_WEIGHT_TEMPERATURE = 2.0
#: Added to the sum of view weights before dividing by it.
VIEW_WEIGHT_EPS = 1e-8


def combined_projection(proj: Tensor) -> Tensor:
    """``[[K @ E[:3, :4]], [0 0 0 1]]`` from an (..., 2, 4, 4) extrinsic / intrinsic stack -> (..., 4, 4)."""
    out = proj[..., 0, :, :].clone()
    out[..., :3, :4] = torch.matmul(proj[..., 1, :3, :3], proj[..., 0, :3, :4])
    return out


def pixel_grid(height: int, width: int, device: torch.device) -> Tensor:
    """Homogeneous integer pixel coordinates ``(x, y, 1)`` of a grid, row-major: (3, height * width) float32."""
    y, x = torch.meshgrid(torch.arange(height, dtype=torch.float32, device=device),
                          torch.arange(width, dtype=torch.float32, device=device), indexing="ij")
    return torch.stack((x.reshape(-1), y.reshape(-1), torch.ones(height * width, device=device)))


def sampling_grid(rot_pixels: Tensor, trans: Tensor, hypotheses: Tensor, src_height: int, src_width: int) -> Tensor:
    """``grid_sample`` coordinates of reference pixels lifted to their hypotheses.

    Args:
        rot_pixels: (B, 3, H*W) ``R @ (x, y, 1)`` of the reference pixels.
        trans: (B, 3, 1) ``t`` of ``M = P_src @ inv(P_ref)``.
        hypotheses: (B, D, H, W).

    Returns:
        (B, D*H, W, 2), x then y, normalised by ``(W_src - 1) / 2`` and ``(H_src - 1) / 2``
        (``z == 0`` replaced by 1e-9).
    """
    batch, num_depths, height, width = hypotheses.shape
    points = rot_pixels.unsqueeze(2) * hypotheses.reshape(batch, 1, num_depths, -1)
    points += trans.reshape(batch, 3, 1, 1)  # (B, 3, D, H*W)
    z = points[:, 2:3]
    xy = points[:, :2] / torch.where(z == 0, 1e-9, z)
    grid = torch.stack((xy[:, 0] / ((src_width - 1) / 2), xy[:, 1] / ((src_height - 1) / 2)), dim=3) - 1
    return grid.reshape(batch, num_depths * height, width, 2)


def _relative_motion(src_projection: Tensor, inverse_ref_projection: Tensor, pixels: Tensor) -> tuple[Tensor, Tensor]:
    """``(R @ pixels, t)`` of ``M = P_src @ inv(P_ref)``: (B, 3, N) and (B, 3, 1)."""
    relative = torch.matmul(src_projection, inverse_ref_projection)
    rot_pixels = torch.matmul(relative[:, :3, :3], pixels.unsqueeze(0).repeat(relative.shape[0], 1, 1))
    return rot_pixels, relative[:, :3, 3:4]


def group_correlation(ref_features: Tensor, warped: Tensor, groups: int) -> Tensor:
    """Mean over each group of ``C / groups`` consecutive channels of ``ref * warped``.

    The reference volume is broadcast over the hypotheses, never repeated.

    Args:
        ref_features: (B, C, H, W), or (1, C, H, W) for the same reference in every item.
        warped: (B, C, D, H, W).

    Returns:
        (B, groups, D, H, W).
    """
    batch, channels, num_depths, height, width = warped.shape
    per_group = channels // groups
    ref = ref_features.reshape(ref_features.shape[0], groups, per_group, 1, height, width)
    warped = warped.reshape(batch, groups, per_group, num_depths, height, width)
    if torch.is_grad_enabled():
        return (warped * ref).mean(2)
    # at inference: the same sum channel by channel, without a (B, G, C/G, D, H, W) product
    out = warped[:, :, 0] * ref[:, :, 0]
    for channel in range(1, per_group):
        out.addcmul_(warped[:, :, channel], ref[:, :, channel])
    return out.div_(per_group)


def view_weight(cost: Tensor, channels: int) -> Tensor:
    """``softmax_D(sum_G(cost) / 2) / sqrt(C)``: (B, G, D, H, W) -> (B, D, H, W)."""
    return torch.softmax(cost.sum(1) / VIEW_WEIGHT_TEMPERATURE, 1) / math.sqrt(channels)


#: Bytes of warped source features per chunk of hypotheses at inference (two full-resolution
#: planes of 8 channels at 1152 x 832, so that both cores warp one each).
WARP_BUDGET_BYTES = 64 << 20


def _warp_planes(src_features: Tensor, grid: Tensor, num_depths: int) -> Tensor:
    """Bilinear samples of one view's features at ``num_depths`` planes of coordinates, plane-major.

    The planes go to ``grid_sample`` as a batch over a broadcast view of the features (no copy):
    its CPU kernel runs the items of a batch in parallel, not the rows of one item.

    Args:
        src_features: (1, C, H_src, W_src); grid: (1, D * H, W, 2) as :func:`sampling_grid` makes it.

    Returns:
        (D, C, H, W), the bits of ``grid_sample`` on the (1, D * H, W) grid.
    """
    _, channels, src_height, src_width = src_features.shape
    planes = grid.reshape(num_depths, -1, grid.shape[2], 2)
    return F.grid_sample(src_features.expand(num_depths, channels, src_height, src_width), planes,
                         mode="bilinear", padding_mode="zeros", align_corners=True)


def _source_cost(ref_features: Tensor, src_features: Tensor, rot_pixels: Tensor, trans: Tensor,
                 hypotheses: Tensor, groups: int) -> Tensor:
    """Group correlation of one source view over all hypotheses: (B, G, D, H, W).

    At inference the hypotheses are taken in chunks, so that the warped features of only a few
    depth planes exist at once, and each batch item's planes are warped as one batch.
    """
    batch, channels, src_height, src_width = src_features.shape
    _, num_depths, height, width = hypotheses.shape
    if torch.is_grad_enabled():
        with torch.no_grad():
            grid = sampling_grid(rot_pixels, trans, hypotheses, src_height, src_width)
        warped = F.grid_sample(src_features, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        return group_correlation(ref_features, warped.reshape(batch, channels, num_depths, height, width), groups)
    plane_bytes = channels * height * width * src_features.element_size()
    step = max(1, min(num_depths, WARP_BUDGET_BYTES // plane_bytes))
    cost = ref_features.new_empty((batch, groups, num_depths, height, width))
    for item in range(batch):
        for first in range(0, num_depths, step):
            chunk = hypotheses[item:item + 1, first:first + step]
            grid = sampling_grid(rot_pixels[item:item + 1], trans[item:item + 1], chunk, src_height, src_width)
            warped = _warp_planes(src_features[item:item + 1], grid, chunk.shape[1])
            del grid
            # (D, C, H, W) seen as (1, C, D, H, W): a view, whose channel groups are views too
            cost[item:item + 1, :, first:first + step] = group_correlation(
                ref_features[item:item + 1], warped.transpose(0, 1).unsqueeze(0), groups)
            del warped
    return cost


def build_cost_volume(ref_features: Tensor, src_features: Sequence[Tensor] | Tensor, ref_proj: Tensor,
                      src_proj: Tensor, hypotheses: Tensor, groups: int) -> Tensor:
    """Aggregated group-correlation cost of all source views.

    Args:
        ref_features: (B, C, H, W).
        src_features: S source views' (B, C, H, W) features (a sequence, or a (B, S, C, H, W) tensor).
        ref_proj: (B, 2, 4, 4) and src_proj: (B, S, 2, 4, 4) extrinsic / intrinsic stacks.
        hypotheses: (B, D, H, W).
        groups: G.

    Returns:
        (B, G, D, H, W): ``sum_v w_v cost_v / (1e-8 + sum_v w_v)``, summed in view order.
    """
    channels, height, width = ref_features.shape[1:]
    with torch.no_grad():
        inverse_ref = torch.inverse(combined_projection(ref_proj))
        pixels = pixel_grid(height, width, ref_features.device)
    weighted_sum: Tensor | None = None
    weight_sum: Tensor | None = None
    if isinstance(src_features, Tensor):
        src_features = src_features.unbind(1)
    for view, features in enumerate(src_features):
        with torch.no_grad():
            rot_pixels, trans = _relative_motion(combined_projection(src_proj[:, view]), inverse_ref, pixels)
        cost = _source_cost(ref_features, features, rot_pixels, trans, hypotheses, groups)
        weight = view_weight(cost, channels)
        if weighted_sum is None:
            weight_sum = VIEW_WEIGHT_EPS + weight
            weighted_sum = weight.unsqueeze(1) * cost
        elif torch.is_grad_enabled():
            weight_sum = weight_sum + weight
            weighted_sum = weighted_sum + weight.unsqueeze(1) * cost
        else:
            weight_sum += weight
            weighted_sum.addcmul_(weight.unsqueeze(1), cost)
        del cost, weight
    assert weighted_sum is not None and weight_sum is not None
    if torch.is_grad_enabled():
        return weighted_sum / weight_sum.unsqueeze(1)
    return weighted_sum.div_(weight_sum.unsqueeze(1))


def variance_cost_volume(ref_features: Tensor, src_features: Sequence[Tensor] | Tensor, ref_proj: Tensor,
                         src_proj: Tensor, hypotheses: Tensor) -> Tensor:
    """CasMVSNet's cost: the variance of the views' features over each hypothesis.

    Each source view is warped as CasMVSNet's authors warp it: the coordinates normalised by
    ``(W - 1) / 2`` as in :func:`sampling_grid`, but sampled with ``align_corners=False`` (their
    code predates ``grid_sample``'s change of default), a shift of half a pixel that their
    weights were trained with.

    Args:
        ref_features: (B, C, H, W).
        src_features: S source views' (B, C, H, W) features (a sequence, or a (B, S, C, H, W) tensor).
        ref_proj: (B, 2, 4, 4) and src_proj: (B, S, 2, 4, 4) extrinsic / intrinsic stacks.
        hypotheses: (B, D, H, W).

    Returns:
        (B, C, D, H, W): ``mean(f^2) - mean(f)^2`` over the V = S + 1 views, summed in view order.
    """
    batch, channels, height, width = ref_features.shape
    num_depths = hypotheses.shape[1]
    if isinstance(src_features, Tensor):
        src_features = src_features.unbind(1)
    num_views = len(src_features) + 1
    with torch.no_grad():
        inverse_ref = torch.inverse(combined_projection(ref_proj))
        pixels = pixel_grid(height, width, ref_features.device)
    volume_sum = ref_features.unsqueeze(2).repeat(1, 1, num_depths, 1, 1)
    volume_sq_sum = volume_sum ** 2
    for view, features in enumerate(src_features):
        with torch.no_grad():
            rot_pixels, trans = _relative_motion(combined_projection(src_proj[:, view]), inverse_ref, pixels)
            grid = sampling_grid(rot_pixels, trans, hypotheses, features.shape[-2], features.shape[-1])
        warped = F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        warped = warped.view(batch, channels, num_depths, height, width)
        del grid
        if torch.is_grad_enabled():
            volume_sum = volume_sum + warped
            volume_sq_sum = volume_sq_sum + warped ** 2
        else:
            volume_sum += warped
            volume_sq_sum += warped.pow_(2)
        del warped
    if torch.is_grad_enabled():
        return volume_sq_sum / num_views - (volume_sum / num_views) ** 2
    return volume_sq_sum.div_(num_views).sub_(volume_sum.div_(num_views).pow_(2))
