"""The training losses: ET-MVSNet's cross entropy over the hypotheses of every stage, and
CasMVSNet's regression loss on every stage's depth.

ET-MVSNet: for each stage the target class of a pixel is the hypothesis nearest to the
ground-truth depth (``argmin_i |h_i - d_gt|``); the loss is ``-log(p[target] + 1e-6)`` averaged
over the valid pixels (mask > 0.5) of the whole batch, and the total is the plain sum over stages.

CasMVSNet (its authors' ``cas_mvsnet_loss``): the smooth L1 distance of each stage's expected
depth to the ground truth, averaged over the valid pixels, summed over the stages with the
weights 0.5, 1, 2 (their ``--dlossw``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

EPSILON = 1e-6


def stage_cross_entropy(probability: Tensor, hypotheses: Tensor, depth_gt: Tensor, mask: Tensor) -> Tensor:
    """Cross entropy of one stage, a scalar.

    Args:
        probability: (B, D, h, w) softmax over the hypotheses.
        hypotheses: (B, D, h, w) their depths.
        depth_gt: (B, h, w) ground truth.
        mask: (B, h, w) > 0.5 where the ground truth counts.

    Returns:
        () the mean over valid pixels; 0 (still attached to the graph) when none is valid.
    """
    probability = probability.float()
    target = torch.argmin(torch.abs(hypotheses.float() - depth_gt.float().unsqueeze(1)), dim=1, keepdim=True)
    picked = torch.gather(probability, 1, target).squeeze(1)
    valid = (mask > 0.5).to(picked.dtype)
    nll = -torch.log(picked + EPSILON)
    return (nll * valid).sum() / valid.sum().clamp(min=1.0)


def cascade_loss(outputs: Sequence, depth_gts: Sequence[Tensor], masks: Sequence[Tensor],
                 weights: Sequence[float] | None = None) -> tuple[Tensor, list[Tensor]]:
    """Sum of the stages' cross entropies.

    Args:
        outputs: the model's StageOutput list (``probability``, ``hypotheses`` (B, D, h_s, w_s)).
        depth_gts, masks: per stage (B, h_s, w_s), stage 1 first.
        weights: per stage (default 1 each).

    Returns:
        ``(total, per_stage)``: () and a list of () tensors.
    """
    weights = [1.0] * len(outputs) if weights is None else list(weights)
    per_stage = [stage_cross_entropy(o.probability, o.hypotheses, d, m) for o, d, m in zip(outputs, depth_gts, masks)]
    total = sum(w * s for w, s in zip(weights, per_stage))
    return total, per_stage


#: CasMVSNet's stage weights (its authors' ``--dlossw``).
CASMVSNET_STAGE_WEIGHTS = (0.5, 1.0, 2.0)


def stage_smooth_l1(depth: Tensor, depth_gt: Tensor, mask: Tensor) -> Tensor:
    """Smooth L1 of one stage's (B, h, w) depth against the ground truth over the valid pixels
    (mask > 0.5), a scalar; 0 (still attached to the graph) when none is valid."""
    valid = (mask > 0.5).to(torch.float32)
    error = F.smooth_l1_loss(depth.float(), depth_gt.float(), reduction="none")
    return (error * valid).sum() / valid.sum().clamp(min=1.0)  # no host sync, as stage_cross_entropy


def regression_loss(outputs: Sequence, depth_gts: Sequence[Tensor], masks: Sequence[Tensor],
                    weights: Sequence[float] = CASMVSNET_STAGE_WEIGHTS) -> tuple[Tensor, list[Tensor]]:
    """CasMVSNet's loss: the weighted sum of the stages' smooth L1 depth errors.

    Args:
        outputs: the model's StageOutput list (``depth`` (B, h_s, w_s)).
        depth_gts, masks: per stage (B, h_s, w_s), stage 1 first.

    Returns:
        ``(total, per_stage)``: () and a list of () tensors.
    """
    per_stage = [stage_smooth_l1(o.depth, d, m) for o, d, m in zip(outputs, depth_gts, masks)]
    total = sum(w * s for w, s in zip(weights, per_stage))
    return total, per_stage


def training_loss(architecture: str):
    """The loss its authors train ``architecture`` with: :func:`cascade_loss` for ET-MVSNet,
    :func:`regression_loss` for CasMVSNet and CasMVSNet+ET."""
    return cascade_loss if architecture == "etmvsnet" else regression_loss
