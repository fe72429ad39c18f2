"""Feature pyramid network shared by every view, with the epipolar transformer on source views.

Four encoder levels (full, 1/2, 1/4, 1/8 resolution; 8, 16, 32, 64 channels), then a top-down
path with 64-channel lateral connections and one output head per cascade stage:

    level3 (64 @ 1/8)  -> output3 (1x1, 64 ch)  -> stage 1
    up2 + lateral2     -> output2 (3x3, 32 ch)  -> stage 2
    up2 + lateral1     -> output1 (3x3, 16 ch)  -> stage 3
    up2 + lateral0     -> output0 (3x3,  8 ch)  -> stage 4

For a source view the coarsest encoder output is first augmented by the epipolar transformer
(attending to the reference view's coarsest encoder output), before the top-down path.
Views are processed one at a time. At inference the full-resolution level never builds its
64-channel map: the top-down path is linear, so ``output0(up2(x) + lateral0(level0))`` is
computed tap by tap from the half-resolution map (``FeaturePyramid._full_resolution_by_taps``),
which moves the result by float rounding only.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from etmvs_cli.model.epipolar_transformer import EpipolarTransformer, sine_position_encoding

BASE_CHANNELS = 8
#: Feature channels handed to stage 1..4.
STAGE_CHANNELS = (64, 32, 16, 8)


class ConvBnReLU2d(nn.Module):
    """Conv2d (no bias, padding ``kernel // 2``) + BatchNorm2d + ReLU."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride,
                              padding=kernel_size // 2, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, x: Tensor) -> Tensor:
        """(B, C_in, H, W) -> (B, C_out, H / stride, W / stride)."""
        return F.relu(self.bn(self.conv(x)), inplace=True)


def encoder_level(in_channels: int, out_channels: int, first_stride: int, repeats: int) -> nn.Sequential:
    first_kernel = 5 if first_stride == 2 else 3
    blocks = [ConvBnReLU2d(in_channels, out_channels, first_kernel, first_stride)]
    blocks += [ConvBnReLU2d(out_channels, out_channels) for _ in range(repeats - 1)]
    return nn.Sequential(*blocks)


def _upsample2(x: Tensor) -> Tensor:
    """Bilinear x2 with ``align_corners=True``: (B, C, h, w) -> (B, C, 2h, 2w)."""
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


def _padded_bias_response(taps: Tensor, height: int, width: int) -> Tensor:
    """A zero-padded 3 x 3 convolution of an all-ones map, from its per-tap responses.

    Args:
        taps: (O, 3, 3), the response of each tap (ky, kx) to a one.

    Returns:
        (O, height, width): the sum of the taps that fall inside the map at each pixel.
    """
    inside_rows = taps.new_ones((3, height))
    inside_rows[0, 0] = inside_rows[2, -1] = 0
    inside_columns = taps.new_ones((3, width))
    inside_columns[0, 0] = inside_columns[2, -1] = 0
    return torch.einsum("oyx,yi,xj->oij", taps, inside_rows, inside_columns)


def _sum_of_shifted_taps(taps: Tensor, channels: int, dim: int) -> Tensor:
    """``centre + before shifted forward + after shifted back`` along ``dim`` (2: rows, 3: columns).

    ``taps`` (B, 3 * channels, h, w) holds the three taps' responses, tap 0 first; tap 0 at
    pixel i - 1 and tap 2 at pixel i + 1 add to tap 1 at pixel i (zero beyond the border). The
    shifts are zero pads, not slice assignments, so that the sum exports to ONNX as pads and adds.

    Returns:
        (B, channels, h, w).
    """
    before, centre, after = taps[:, :channels], taps[:, channels:2 * channels], taps[:, 2 * channels:]
    length = taps.shape[dim]
    if dim == 3:
        return centre + F.pad(before.narrow(3, 0, length - 1), (1, 0)) + F.pad(after.narrow(3, 1, length - 1), (0, 1))
    return centre + F.pad(before.narrow(2, 0, length - 1), (0, 0, 1, 0)) \
        + F.pad(after.narrow(2, 1, length - 1), (0, 0, 0, 1))


class FeaturePyramid(nn.Module):
    """The FPN of section 4, plus the epipolar transformer of section 3 on source views."""

    def __init__(self) -> None:
        super().__init__()
        base = BASE_CHANNELS
        top = 8 * base
        self.level0 = encoder_level(3, base, first_stride=1, repeats=2)
        self.level1 = encoder_level(base, 2 * base, first_stride=2, repeats=3)
        self.level2 = encoder_level(2 * base, 4 * base, first_stride=2, repeats=3)
        self.level3 = encoder_level(4 * base, 8 * base, first_stride=2, repeats=3)
        self.epipolar_transformer = EpipolarTransformer(top)
        self.lateral2 = nn.Conv2d(4 * base, top, 1, bias=True)
        self.lateral1 = nn.Conv2d(2 * base, top, 1, bias=True)
        self.lateral0 = nn.Conv2d(base, top, 1, bias=True)
        self.output3 = nn.Conv2d(top, STAGE_CHANNELS[0], 1, bias=False)
        self.output2 = nn.Conv2d(top, STAGE_CHANNELS[1], 3, padding=1, bias=False)
        self.output1 = nn.Conv2d(top, STAGE_CHANNELS[2], 3, padding=1, bias=False)
        self.output0 = nn.Conv2d(top, STAGE_CHANNELS[3], 3, padding=1, bias=False)

    def encode(self, image: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(B, 3, H, W) -> encoder levels (B, 8, H, W), (B, 16, H/2, W/2), (B, 32, H/4, W/4), (B, 64, H/8, W/8)."""
        level0 = self.level0(image)
        level1 = self.level1(level0)
        level2 = self.level2(level1)
        level3 = self.level3(level2)
        return level0, level1, level2, level3

    def decode(self, level0: Tensor, level1: Tensor, level2: Tensor, level3: Tensor,
               by_taps: bool | None = None) -> list[Tensor]:
        """Top-down path: encoder levels -> stage features, stage 1 (B, 64, H/8, W/8) first.

        Each upsampled map is summed with its lateral in place; with ``by_taps`` (None: at
        inference) the full-resolution 64-channel map is never built (:meth:`_full_resolution_by_taps`).
        """
        stage1 = self.output3(level3)
        x = _upsample2(level3).add_(self.lateral2(level2))
        stage2 = self.output2(x)
        x = _upsample2(x).add_(self.lateral1(level1))
        stage3 = self.output1(x)
        if by_taps is None:
            by_taps = not torch.is_grad_enabled()
        if not by_taps:
            stage4 = self.output0(_upsample2(x).add_(self.lateral0(level0)))
        else:
            stage4 = self._full_resolution_by_taps(x, level0)
        return [stage1, stage2, stage3, stage4]

    def _full_resolution_by_taps(self, half: Tensor, level0: Tensor) -> Tensor:
        """``output0(up2(half) + lateral0(level0))`` without the 64-channel full-resolution map.

        Channel mixing commutes with bilinear upsampling and with shifts, and the upsampling is
        separable, so the 3 x 3 convolution of the upsampled map is: the 9 taps' (O, 64) matrices
        applied at half resolution (9 O channels), the columns upsampled, the 3 column taps
        summed with their shifts (3 O channels), the rows upsampled, the 3 row taps summed with
        their shifts. The lateral term is a 3 x 3 convolution of ``level0`` by the composed
        kernels ``output0 o lateral0``, plus the lateral bias seen through ``output0``'s zero
        padding (the in-image taps' sum, lower on the border rows and columns).

        Args:
            half: (B, 64, H/2, W/2), the map the plain path upsamples; level0: (B, 8, H, W).

        Returns:
            (B, O, H, W) contiguous, O = 8; the plain path's values up to float rounding.
        """
        weight = self.output0.weight  # (O, 64, 3, 3)
        out_channels = weight.shape[0]
        batch, channels, height, width = half.shape
        full_height, full_width = level0.shape[-2:]
        # (kx, ky, o) channel order, as one matrix product producing the plain layout
        tap_matrix = weight.permute(3, 2, 0, 1).reshape(9 * out_channels, channels)
        pixels = half.permute(0, 2, 3, 1).reshape(batch, height * width, channels).transpose(1, 2)
        taps = torch.matmul(tap_matrix, pixels).view(batch, 9 * out_channels, height, width)
        taps = F.interpolate(taps, size=(height, full_width), mode="bilinear", align_corners=True)
        rows = _sum_of_shifted_taps(taps, 3 * out_channels, dim=3)  # column taps kx = 0, 1, 2
        del taps
        rows = F.interpolate(rows, size=(full_height, full_width), mode="bilinear", align_corners=True)
        out = _sum_of_shifted_taps(rows, out_channels, dim=2)  # row taps ky = 0, 1, 2
        del rows
        lateral = self.lateral0
        out += F.conv2d(level0, torch.einsum("ocyx,ci->oiyx", weight, lateral.weight[:, :, 0, 0]), padding=1)
        out += _padded_bias_response(torch.einsum("ocyx,c->oyx", weight, lateral.bias), full_height, full_width)
        return out

    def forward(self, images: Tensor, epipolar_labels: Sequence[tuple[Tensor, Tensor]] | None) -> list[list[Tensor]]:
        """Features of every view, per stage.

        Args:
            images: (B, V, 3, H, W), reference view first.
            epipolar_labels: one ``(ref_labels, src_labels)`` pair per source view, each a
                (B, H/8, W/8) integer tensor on the images' device (section 2), or None to skip
                the epipolar transformer.

        Returns:
            ``features[s][v]``: (B, C_s, H_s, W_s) for stage s (stage 1 first) and view v
            (reference first), C_s = 64, 32, 16, 8 and H_s = H/8, H/4, H/2, H.
        """
        per_stage: list[list[Tensor]] = [[] for _ in STAGE_CHANNELS]
        ref_coarse: Tensor | None = None
        # oneDNN's 2D convolutions run 2-3x faster on channels-last maps on the CPU (no layout
        # reorder around each one); the stage features are handed on in the usual layout
        layout = torch.channels_last if images.device.type == "cpu" and not torch.is_grad_enabled() \
            else torch.contiguous_format
        for view in range(images.shape[1]):
            levels = list(self.encode(images[:, view].contiguous(memory_format=layout)))
            if view == 0:
                ref_coarse = levels[3]
                position = sine_position_encoding(*ref_coarse.shape[1:]).to(ref_coarse.device)
            elif epipolar_labels is not None:
                ref_labels, src_labels = epipolar_labels[view - 1]
                # back to the layout of the other levels: the top-down path's sums and convolutions
                # take their fast path only when both operands share it
                levels[3] = self.epipolar_transformer(ref_coarse, levels[3], ref_labels, src_labels, position) \
                    .contiguous(memory_format=layout)
            for stage, feature in enumerate(self.decode(*levels)):
                per_stage[stage].append(feature.contiguous())
            del levels
        return per_stage
