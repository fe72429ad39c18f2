"""ET-MVSNet: the 4-stage coarse-to-fine cascade (sections 3-5).

Stage s (1..4) works at 1/8, 1/4, 1/2, 1/1 of the input. Each stage builds a group-correlation
cost volume over its hypotheses, regularises it into a probability per hypothesis, and takes
the most probable hypothesis as depth; the next stage's hypotheses are a narrower inverse-depth
range around that depth.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from etmvs_cli.errors import InputError
from etmvs_cli.model.cost_volume import build_cost_volume
from etmvs_cli.model.features import STAGE_CHANNELS, FeaturePyramid
from etmvs_cli.model.hypotheses import initial_hypotheses, inverse_depth_bounds, refined_hypotheses
from etmvs_cli.model.regularizer import CostRegularizer

NUM_STAGES = 4
#: Input height and width must be multiples of this.
SIZE_MULTIPLE = 64
#: Stage s works at 1 / STAGE_DOWNSCALE[s] of the input.
STAGE_DOWNSCALE = (8, 4, 2, 1)

EpipolarLabels = Sequence[tuple[Tensor, Tensor]]


@dataclass
class StageOutput:
    """What one cascade stage produces (h, w its resolution, H, W the input's).

    Attributes:
        depth: (B, h, w) the most probable hypothesis.
        confidence: (B, H, W) its probability, resized to the input resolution (not differentiable).
        hypotheses: (B, D, h, w) depth hypotheses.
        probability: (B, D, h, w) softmax over the hypotheses.
    """

    depth: Tensor
    confidence: Tensor
    hypotheses: Tensor
    probability: Tensor


def compute_epipolar_labels(proj_stage1: Tensor, height: int, width: int) -> list[tuple[Tensor, Tensor]]:
    """Epipolar line labels of every (reference, source) pair of a batch (section 2).

    Args:
        proj_stage1: (B, V, 2, 4, 4) stage-1 extrinsic / intrinsic stacks.
        height, width: the stage-1 (1/8) grid.

    Returns:
        one ``(ref_labels, src_labels)`` pair per source view, each (B, height, width) int64 on the CPU.
        The search runs on the CPU in numpy (float64 after the float32 camera products).
    """
    from etmvs_cli.geometry.epipolar import relative_pose, search_epipolar_pairs

    stacks = proj_stage1.detach().to("cpu", torch.float32).numpy()
    batch, num_views = stacks.shape[:2]
    labels = []
    for view in range(1, num_views):
        ref_maps, src_maps = [], []
        for b in range(batch):
            rot, trans = relative_pose(stacks[b, 0], stacks[b, view])
            ref_map, src_map = search_epipolar_pairs(rot, trans, height, width)
            ref_maps.append(torch.from_numpy(np.asarray(ref_map, dtype=np.int64)))
            src_maps.append(torch.from_numpy(np.asarray(src_map, dtype=np.int64)))
        labels.append((torch.stack(ref_maps), torch.stack(src_maps)))
    return labels


def resolve_epipolar_labels(epipolar_labels: EpipolarLabels | None, proj_stage1: Tensor, grid: tuple[int, int],
                            num_views: int, device: torch.device) -> list[tuple[Tensor, Tensor]]:
    """The line labels a network's epipolar transformer attends along, on ``device``: the given
    ones (one pair per source view, else :class:`InputError`), or for None those of
    :func:`compute_epipolar_labels` on the (h, w) ``grid`` of ``proj_stage1`` (B, V, 2, 4, 4)."""
    if epipolar_labels is None:
        epipolar_labels = compute_epipolar_labels(proj_stage1, *grid)
    if len(epipolar_labels) != num_views - 1:
        raise InputError(f"epipolar_labels has {len(epipolar_labels)} pairs for {num_views - 1} source views")
    return [(ref.to(device), src.to(device)) for ref, src in epipolar_labels]


#: The authors' DTU test-time hypotheses per stage and refined half-widths (their ``--ndepths``
#: and ``--depth_inter_r``), what weights whose card recommends none are run with.
AUTHORS_NDEPTHS = (8, 8, 4, 4)
AUTHORS_DEPTH_RATIOS = (0.5, 0.5, 0.5, 0.5)


class ETMVSNet(nn.Module):
    """ET-MVSNet with the authors' test-time configuration.

    Args:
        ndepths: hypotheses per stage.
        depth_ratios: ``depth_ratios[s - 1]`` (s >= 1, 0-based stages) scales the half-width of
            stage s's inverse-depth range in units of stage s-1's hypothesis interval, indexed as
            the authors' code does (so their test setting ``0.5,0.5,0.5,1`` means the same here);
            the last value is not used.
        use_epipolar_transformer: run the epipolar transformer on source views (its weights are
            part of the model either way, so checkpoints are the same).
        groups: correlation groups per stage (the regularisers' input channels).
    """

    def __init__(self, ndepths: Sequence[int] = AUTHORS_NDEPTHS, depth_ratios: Sequence[float] = AUTHORS_DEPTH_RATIOS,
                 use_epipolar_transformer: bool = True, groups: Sequence[int] = (8, 8, 4, 4)):
        super().__init__()
        if len(ndepths) != NUM_STAGES or len(depth_ratios) != NUM_STAGES or len(groups) != NUM_STAGES:
            raise ValueError(f"ndepths, depth_ratios and groups need {NUM_STAGES} values each")
        if any(int(d) < 3 for d in ndepths):
            raise ValueError(f"every stage needs at least 3 hypotheses, got {tuple(ndepths)}")
        for channels, g in zip(STAGE_CHANNELS, groups):
            if channels % int(g):
                raise ValueError(f"{g} groups do not divide {channels} feature channels")
        self.ndepths = tuple(int(d) for d in ndepths)
        self.depth_ratios = tuple(float(r) for r in depth_ratios)
        self.groups = tuple(int(g) for g in groups)
        self.use_epipolar_transformer = bool(use_epipolar_transformer)
        self.features = FeaturePyramid()
        self.regularizers = nn.ModuleList(CostRegularizer(g) for g in self.groups)

    def forward(self, images: Tensor, proj_matrices: Sequence[Tensor], depth_min: Tensor, depth_max: Tensor,
                epipolar_labels: EpipolarLabels | None = None) -> list[StageOutput]:
        """Depth maps of the reference view (view 0).

        Args:
            images: (B, V, 3, H, W) float in [0, 1], reference first; H, W multiples of 64.
            proj_matrices: 4 tensors (B, V, 2, 4, 4), stage 1 first: ``[:, :, 0]`` extrinsic,
                ``[:, :, 1, :3, :3]`` that stage's intrinsic.
            depth_min, depth_max: (B,) the depth range.
            epipolar_labels: per source view a ``(ref_labels, src_labels)`` pair of (B, H/8, W/8)
                integer tensors; None computes them from ``proj_matrices[0]``. Ignored without
                the epipolar transformer.

        Returns:
            4 StageOutput, stage 1 first.
        """
        check_network_inputs(images, proj_matrices, depth_min, depth_max, NUM_STAGES, SIZE_MULTIPLE)
        batch, num_views, _, height, width = images.shape
        device, dtype = images.device, images.dtype
        labels = None
        if self.use_epipolar_transformer:
            labels = resolve_epipolar_labels(epipolar_labels, proj_matrices[0], (height // 8, width // 8), num_views,
                                             device)
        stage_features = self.features(images, labels)
        depth_min = depth_min.to(device, dtype)
        depth_max = depth_max.to(device, dtype)

        outputs: list[StageOutput] = []
        for stage in range(NUM_STAGES):
            features = stage_features[stage]
            stage_features[stage] = []  # each stage's features are freed once used
            proj = proj_matrices[stage].to(device, dtype)
            h, w = features[0].shape[-2:]
            if stage == 0:
                hypotheses = initial_hypotheses(depth_min, depth_max, self.ndepths[0], h, w)
            else:
                previous = outputs[-1]
                near, far = inverse_depth_bounds(previous.depth.detach(), previous.hypotheses.detach(),
                                                 self.depth_ratios[stage - 1])
                hypotheses = refined_hypotheses(near, far, self.ndepths[stage], h, w)
            cost = build_cost_volume(features[0], features[1:], proj[:, 0], proj[:, 1:], hypotheses,
                                     self.groups[stage])
            del features
            logits = self.regularizers[stage](cost)
            del cost
            probability = F.softmax(logits, dim=1)
            best = probability.max(1, keepdim=True)[1]
            depth = torch.gather(hypotheses, 1, best).squeeze(1)
            with torch.no_grad():
                confidence = probability.detach().max(1)[0]
                if (h, w) != (height, width):
                    confidence = F.interpolate(confidence.unsqueeze(1), size=(height, width), mode="bilinear",
                                               align_corners=True).squeeze(1)
            outputs.append(StageOutput(depth=depth, confidence=confidence, hypotheses=hypotheses,
                                       probability=probability))
        return outputs


def check_network_inputs(images: Tensor, proj_matrices: Sequence[Tensor], depth_min: Tensor, depth_max: Tensor,
                         num_stages: int, size_multiple: int) -> None:
    """Raise :class:`InputError` unless the inputs of a cascade network fit each other: images
    (B, V, 3, H, W) with V >= 2 and H, W multiples of ``size_multiple``, ``num_stages``
    projection stacks (B, V, 2, 4, 4), and (B,) depth bounds."""
    if images.dim() != 5 or images.shape[2] != 3:
        raise InputError(f"images must be (B, V, 3, H, W), got {tuple(images.shape)}")
    batch, num_views, _, height, width = images.shape
    if num_views < 2:
        raise InputError("at least one source view is needed")
    if height % size_multiple or width % size_multiple:
        raise InputError(f"image height and width must be multiples of {size_multiple}, got {height} x {width}")
    if len(proj_matrices) != num_stages:
        raise InputError(f"proj_matrices needs {num_stages} tensors, got {len(proj_matrices)}")
    for stage, proj in enumerate(proj_matrices):
        if tuple(proj.shape) != (batch, num_views, 2, 4, 4):
            raise InputError(f"proj_matrices[{stage}] must be ({batch}, {num_views}, 2, 4, 4), "
                             f"got {tuple(proj.shape)}")
    for name, value in (("depth_min", depth_min), ("depth_max", depth_max)):
        if tuple(value.shape) != (batch,):
            raise InputError(f"{name} must be ({batch},), got {tuple(value.shape)}")
