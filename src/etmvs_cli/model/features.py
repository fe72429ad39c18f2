"""Feature pyramid network shared by every view, with the epipolar transformer on source views.

Four encoder levels (full, 1/2, 1/4, 1/8 resolution; 8, 16, 32, 64 channels), then a top-down
path with 64-channel lateral connections and one output head per cascade stage:

    level3 (64 @ 1/8)  -> output3 (1x1, 64 ch)  -> stage 1
    up2 + lateral2     -> output2 (3x3, 32 ch)  -> stage 2
    up2 + lateral1     -> output1 (3x3, 16 ch)  -> stage 3
    up2 + lateral0     -> output0 (3x3,  8 ch)  -> stage 4

For a source view the coarsest encoder output is first augmented by the epipolar transformer
(attending to the reference view's coarsest encoder output), before the top-down path.
Views are processed one at a time, and at CPU inference the full-resolution level adds its
lateral and applies ``output0`` in bands of rows (same bits: both are convolutions, cut with a
one-row halo), so a single 64-channel full-resolution map exists at a time.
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
#: Bytes of 64-channel full-resolution map per band of rows at inference.
BAND_BYTES = 64 << 20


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


def _encoder_level(in_channels: int, out_channels: int, first_stride: int, repeats: int) -> nn.Sequential:
    first_kernel = 5 if first_stride == 2 else 3
    blocks = [ConvBnReLU2d(in_channels, out_channels, first_kernel, first_stride)]
    blocks += [ConvBnReLU2d(out_channels, out_channels) for _ in range(repeats - 1)]
    return nn.Sequential(*blocks)


def _upsample2(x: Tensor) -> Tensor:
    """Bilinear x2 with ``align_corners=True``: (B, C, h, w) -> (B, C, 2h, 2w)."""
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class FeaturePyramid(nn.Module):
    """The FPN of section 4, plus the epipolar transformer of section 3 on source views."""

    def __init__(self) -> None:
        super().__init__()
        base = BASE_CHANNELS
        top = 8 * base
        self.level0 = _encoder_level(3, base, first_stride=1, repeats=2)
        self.level1 = _encoder_level(base, 2 * base, first_stride=2, repeats=3)
        self.level2 = _encoder_level(2 * base, 4 * base, first_stride=2, repeats=3)
        self.level3 = _encoder_level(4 * base, 8 * base, first_stride=2, repeats=3)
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

    def decode(self, level0: Tensor, level1: Tensor, level2: Tensor, level3: Tensor) -> list[Tensor]:
        """Top-down path: encoder levels -> stage features, stage 1 (B, 64, H/8, W/8) first.

        Each upsampled map is summed with its lateral in place, so at most two full-resolution
        64-channel maps exist at once.
        """
        stage1 = self.output3(level3)
        x = _upsample2(level3).add_(self.lateral2(level2))
        stage2 = self.output2(x)
        x = _upsample2(x).add_(self.lateral1(level1))
        stage3 = self.output1(x)
        x = _upsample2(x)
        if torch.is_grad_enabled() or x.device.type != "cpu":
            stage4 = self.output0(x.add_(self.lateral0(level0)))
        else:
            stage4 = self._full_resolution_in_bands(x, level0)
        return [stage1, stage2, stage3, stage4]

    def _full_resolution_in_bands(self, upsampled: Tensor, level0: Tensor) -> Tensor:
        """``output0(upsampled + lateral0(level0))`` computed in bands of rows.

        Each band carries one halo row on either side and is convolved with the usual padding;
        the first and last output rows of an inner band (which saw padding instead of the halo)
        are dropped. Every kept output sums the same taps as the unbanded convolution.

        Args:
            upsampled: (B, 64, H, W); level0: (B, 8, H, W).

        Returns:
            (B, 8, H, W), equal to the unbanded result.
        """
        height = upsampled.shape[2]
        row_bytes = upsampled.element_size() * upsampled.shape[0] * upsampled.shape[1] * upsampled.shape[3]
        band_rows = max(8, BAND_BYTES // row_bytes)
        out = upsampled.new_empty((upsampled.shape[0], self.output0.out_channels) + tuple(upsampled.shape[2:]))
        for top in range(0, height, band_rows):
            bottom = min(height, top + band_rows)
            first, last = max(0, top - 1), min(height, bottom + 1)
            band = self.lateral0(level0[:, :, first:last]).add_(upsampled[:, :, first:last])
            out[:, :, top:bottom] = self.output0(band)[:, :, top - first:bottom - first]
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
