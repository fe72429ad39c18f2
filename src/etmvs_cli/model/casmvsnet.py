"""CasMVSNet (Gu et al., CVPR 2020, "Cascade Cost Volume for High-Resolution Multi-View Stereo"),
and CasMVSNet+ET: the same network with ET-MVSNet's Epipolar Transformer at its coarsest FPN
level, as ET-MVSNet's compatibility table puts it.

Three stages, at 1/4, 1/2 and 1/1 of the input. Stage 1 sweeps 48 planes uniformly over the
depth range; stages 2 and 3 sweep 32 and 8 planes around the previous stage's depth, 2 and 1
times the range's plane interval apart (the range / 192, ``depth_ratios``). Each stage builds a
variance cost volume over its planes (:func:`etmvs_cli.model.cost_volume.variance_cost_volume`),
regularises it with a 3D U-Net (:class:`CostRegularizer` with ``volumetric``), and regresses
depth as the expectation over the planes. The confidence is the probability of the four planes
around the expected one (the authors' "photometric confidence").

This computes what the authors' code (alibaba/cascade-stereo, test mode) computes, with its
details: the planes are laid out at the input resolution and resized trilinearly to the stage's
(``align_corners=False``), the previous depth is upsampled bilinearly to the input resolution
first, and the source features are sampled with ``align_corners=False`` at coordinates
normalised by ``(W - 1) / 2``. Checkpoints in the authors' layout (``{"model": state_dict}``,
their module names) load through :mod:`etmvs_cli.model.checkpoint`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from etmvs_cli.model.cost_volume import variance_cost_volume
from etmvs_cli.model.epipolar_transformer import EpipolarTransformer, sine_position_encoding
from etmvs_cli.model.etmvsnet import EpipolarLabels, StageOutput, check_network_inputs, resolve_epipolar_labels
from etmvs_cli.model.features import BASE_CHANNELS, encoder_level
from etmvs_cli.model.regularizer import CostRegularizer

NUM_STAGES = 3
#: Input height and width must be multiples of this (the regulariser halves the 1/4 grid 3 times).
SIZE_MULTIPLE = 32
#: Stage s works at 1 / STAGE_DOWNSCALE[s] of the input.
STAGE_DOWNSCALE = (4, 2, 1)
#: Feature channels handed to stage 1..3.
STAGE_CHANNELS = (32, 16, 8)
#: The authors' DTU setting: planes per stage and the half-widths of stages 2 and 3 (and 1's
#: unused one) in plane intervals of the whole range (their ``--ndepths``, ``--depth_inter_r``).
AUTHORS_NDEPTHS = (48, 32, 8)
AUTHORS_DEPTH_RATIOS = (4.0, 2.0, 1.0)
#: The planes of the depth range the interval is measured in (the test loader's 192).
RANGE_PLANES = 192


class CascadeFeatures(nn.Module):
    """CasMVSNet's feature pyramid: three encoder levels (8, 16, 32 channels at 1, 1/2, 1/4) and
    a top-down path with 32-channel laterals and nearest-neighbour upsampling:

        level2 (32 @ 1/4) -> output2 (1x1, 32 ch) -> stage 1
        up2 + lateral1    -> output1 (3x3, 16 ch) -> stage 2
        up2 + lateral0    -> output0 (3x3,  8 ch) -> stage 3

    With ``epipolar_transformer`` a source view's coarsest level is first augmented by the
    Epipolar Transformer (attending to the reference view's), as in ET-MVSNet.
    """

    def __init__(self, epipolar_transformer: bool = False) -> None:
        super().__init__()
        base = BASE_CHANNELS
        top = 4 * base
        self.level0 = encoder_level(3, base, first_stride=1, repeats=2)
        self.level1 = encoder_level(base, 2 * base, first_stride=2, repeats=3)
        self.level2 = encoder_level(2 * base, top, first_stride=2, repeats=3)
        self.epipolar_transformer = EpipolarTransformer(top) if epipolar_transformer else None
        self.output2 = nn.Conv2d(top, STAGE_CHANNELS[0], 1, bias=False)
        self.lateral1 = nn.Conv2d(2 * base, top, 1, bias=True)
        self.lateral0 = nn.Conv2d(base, top, 1, bias=True)
        self.output1 = nn.Conv2d(top, STAGE_CHANNELS[1], 3, padding=1, bias=False)
        self.output0 = nn.Conv2d(top, STAGE_CHANNELS[2], 3, padding=1, bias=False)

    def forward(self, images: Tensor, epipolar_labels: EpipolarLabels | None) -> list[list[Tensor]]:
        """Features of every view, per stage.

        Args:
            images: (B, V, 3, H, W), reference view first.
            epipolar_labels: per source view a ``(ref_labels, src_labels)`` pair of (B, H/4, W/4)
                integer tensors on the images' device, or None to skip the epipolar transformer.

        Returns:
            ``features[s][v]``: (B, C_s, H_s, W_s), C_s = 32, 16, 8 and H_s = H/4, H/2, H.
        """
        per_stage: list[list[Tensor]] = [[] for _ in STAGE_CHANNELS]
        reference = position = None
        for view in range(images.shape[1]):
            level0 = self.level0(images[:, view])
            level1 = self.level1(level0)
            level2 = self.level2(level1)
            if self.epipolar_transformer is not None and epipolar_labels is not None:
                if view == 0:
                    reference = level2
                    position = sine_position_encoding(*level2.shape[1:]).to(level2.device)
                else:
                    ref_labels, src_labels = epipolar_labels[view - 1]
                    level2 = self.epipolar_transformer(reference, level2, ref_labels, src_labels, position)
            per_stage[0].append(self.output2(level2))
            x = F.interpolate(level2, scale_factor=2, mode="nearest") + self.lateral1(level1)
            per_stage[1].append(self.output1(x))
            x = F.interpolate(x, scale_factor=2, mode="nearest") + self.lateral0(level0)
            per_stage[2].append(self.output0(x))
        return per_stage


def stage_planes(depth_min: Tensor, depth_max: Tensor, previous_depth: Tensor | None, num_planes: int,
                 spacing: float, input_size: tuple[int, int], stage_size: tuple[int, int]) -> Tensor:
    """One stage's depth planes, as the authors lay them out.

    Stage 1 (``previous_depth`` None): ``num_planes`` planes from ``depth_min`` to ``depth_max``.
    Later stages: ``num_planes`` planes from ``d - num_planes / 2 * spacing`` to ``d + num_planes
    / 2 * spacing`` around the previous stage's depth ``d``, upsampled bilinearly to the input
    size first. The planes are laid out at the input size and resized trilinearly to the stage's.

    Args:
        depth_min, depth_max: (B,). previous_depth: (B, h, w) or None.
        spacing: in depth units (a Python float, as the authors compute it).
        input_size, stage_size: (H, W) of the input and of the stage.

    Returns:
        (B, num_planes, *stage_size).
    """
    height, width = input_size
    steps = torch.arange(0, num_planes, device=depth_min.device, dtype=depth_min.dtype)
    if previous_depth is None:
        interval = (depth_max - depth_min) / (num_planes - 1)
        planes = depth_min.unsqueeze(1) + steps.reshape(1, -1) * interval.unsqueeze(1)
        planes = planes.unsqueeze(-1).unsqueeze(-1).repeat(1, 1, height, width)
    else:
        centre = F.interpolate(previous_depth.unsqueeze(1), [height, width], mode="bilinear",
                               align_corners=False).squeeze(1)
        near = centre - num_planes / 2 * spacing
        far = centre + num_planes / 2 * spacing
        interval = (far - near) / (num_planes - 1)
        planes = near.unsqueeze(1) + steps.reshape(1, -1, 1, 1) * interval.unsqueeze(1)
    return F.interpolate(planes.unsqueeze(1), [num_planes, *stage_size], mode="trilinear",
                         align_corners=False).squeeze(1)


def expected_depth(probability: Tensor, planes: Tensor) -> Tensor:
    """``sum_i p_i d_i``: (B, D, h, w) probabilities and planes (or (B, D) / (D,) values) -> (B, h, w)."""
    if planes.dim() <= 2:
        planes = planes.reshape(*planes.shape, 1, 1)
    return torch.sum(probability * planes, 1)


def photometric_confidence(probability: Tensor) -> Tensor:
    """The probability of the 4 planes around the expected plane index: (B, D, h, w) -> (B, h, w)."""
    num_planes = probability.shape[1]
    window = 4 * F.avg_pool3d(F.pad(probability.unsqueeze(1), pad=(0, 0, 0, 0, 1, 2)), (4, 1, 1), stride=1,
                              padding=0).squeeze(1)
    index = expected_depth(probability, torch.arange(num_planes, device=probability.device,
                                                     dtype=torch.float)).long().clamp(min=0, max=num_planes - 1)
    return torch.gather(window, 1, index.unsqueeze(1)).squeeze(1)


class CasMVSNet(nn.Module):
    """CasMVSNet with the authors' test-time configuration, or CasMVSNet+ET.

    Args:
        ndepths: planes per stage.
        depth_ratios: stage s's planes are ``depth_ratios[s]`` plane intervals of the whole range
            apart (s >= 1; the first value is not used).
        regularizer_channels: base channels of each stage's regulariser.
        epipolar_transformer: CasMVSNet+ET (the Epipolar Transformer at the 1/4 level).
    """

    def __init__(self, ndepths: Sequence[int] = AUTHORS_NDEPTHS, depth_ratios: Sequence[float] = AUTHORS_DEPTH_RATIOS,
                 regularizer_channels: Sequence[int] = (8, 8, 8), epipolar_transformer: bool = False):
        super().__init__()
        if len(ndepths) != NUM_STAGES or len(depth_ratios) != NUM_STAGES or len(regularizer_channels) != NUM_STAGES:
            raise ValueError(f"ndepths, depth_ratios and regularizer_channels need {NUM_STAGES} values each")
        if any(int(d) % 8 or int(d) < 8 for d in ndepths):
            raise ValueError(f"every stage needs a multiple of 8 planes (its regulariser halves them 3 times), "
                             f"got {tuple(ndepths)}")
        self.ndepths = tuple(int(d) for d in ndepths)
        self.depth_ratios = tuple(float(r) for r in depth_ratios)
        self.use_epipolar_transformer = bool(epipolar_transformer)
        self.features = CascadeFeatures(self.use_epipolar_transformer)
        self.regularizers = nn.ModuleList(CostRegularizer(channels, base, volumetric=True)
                                          for channels, base in zip(STAGE_CHANNELS, regularizer_channels))

    @property
    def architecture(self) -> str:
        return "casmvsnet+et" if self.use_epipolar_transformer else "casmvsnet"

    def forward(self, images: Tensor, proj_matrices: Sequence[Tensor], depth_min: Tensor, depth_max: Tensor,
                epipolar_labels: EpipolarLabels | None = None) -> list[StageOutput]:
        """Depth maps of the reference view (view 0).

        Args:
            images: (B, V, 3, H, W) float in [0, 1], reference first; H, W multiples of 32.
            proj_matrices: 3 tensors (B, V, 2, 4, 4), stage 1 first: ``[:, :, 0]`` extrinsic,
                ``[:, :, 1, :3, :3]`` that stage's intrinsic.
            depth_min, depth_max: (B,) the first and last of the range's 192 planes.
            epipolar_labels: for CasMVSNet+ET, per source view a ``(ref_labels, src_labels)`` pair
                of (B, H/4, W/4) integer tensors; None computes them from ``proj_matrices[0]``.

        Returns:
            3 StageOutput, stage 1 first (``confidence`` resized to the input resolution).
        """
        check_network_inputs(images, proj_matrices, depth_min, depth_max, NUM_STAGES, SIZE_MULTIPLE)
        batch, num_views, _, height, width = images.shape
        device, dtype = images.device, images.dtype
        labels = None
        if self.use_epipolar_transformer:
            labels = resolve_epipolar_labels(epipolar_labels, proj_matrices[0], (height // 4, width // 4), num_views,
                                             device)
        stage_features = self.features(images, labels)
        depth_min = depth_min.to(device, dtype)
        depth_max = depth_max.to(device, dtype)
        # the authors take the range's interval from the first batch item, in Python floats
        range_interval = (float(depth_max[0]) - float(depth_min[0])) / RANGE_PLANES

        outputs: list[StageOutput] = []
        for stage in range(NUM_STAGES):
            features = stage_features[stage]
            stage_features[stage] = []
            proj = proj_matrices[stage].to(device, dtype)
            previous = outputs[-1].depth.detach() if outputs else None
            planes = stage_planes(depth_min, depth_max, previous, self.ndepths[stage],
                                  self.depth_ratios[stage] * range_interval, (height, width),
                                  (height // STAGE_DOWNSCALE[stage], width // STAGE_DOWNSCALE[stage]))
            cost = variance_cost_volume(features[0], features[1:], proj[:, 0], proj[:, 1:], planes)
            del features
            logits = self.regularizers[stage](cost)
            del cost
            probability = F.softmax(logits, dim=1)
            depth = expected_depth(probability, planes)
            with torch.no_grad():
                confidence = photometric_confidence(probability.detach())
                if confidence.shape[-2:] != (height, width):
                    confidence = F.interpolate(confidence.unsqueeze(1), size=(height, width), mode="bilinear",
                                               align_corners=False).squeeze(1)
            outputs.append(StageOutput(depth=depth, confidence=confidence, hypotheses=planes,
                                       probability=probability))
        return outputs
