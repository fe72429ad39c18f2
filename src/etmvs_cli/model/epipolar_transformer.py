"""Epipolar Transformer: non-local attention along matching epipolar lines (section 3).

For one reference / source view pair, each epipolar line label present in both label maps
(section 2) gives one reference sequence and one source sequence: the coarse features of the
pixels carrying that label, in row-major order. All lines of a pair form one zero-padded batch
with key-padding masks and go through a single post-norm attention layer:

    s = norm_self(s + IEA(q = k = s + pos_s, v = s))            intra-epipolar (source only)
    s = norm_cross(s + CEA(q = s + pos_s, k = r + pos_r, v = r)) cross-epipolar
    s = norm_feedforward(s + W2 relu(W1 s))

The augmented source sequences are scattered back onto an all-zero map; pixels on no line take
a 3x3 convolution of that map (local augmentation), and a 1x1 convolution of the result is
added to the source's coarse features.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

NUM_HEADS = 4
FEEDFORWARD_FACTOR = 4
DROPOUT = 0.1
POSITION_TEMPERATURE = 10000


def sine_position_encoding(channels: int, height: int, width: int) -> Tensor:
    """DETR's sine encoding without normalisation of an ``height x width`` grid.

    Computed in float32 on the CPU (the values the reference uses on every device): for 1-based
    row y and column x and j < channels/2, ``dim_j = 10000^(2 floor(j/2) / (channels/2))``;
    channels are ``sin(y/dim_0), cos(y/dim_1), ...`` then the same for x.

    Returns:
        (channels, height, width) float32 CPU tensor.
    """
    half = channels // 2
    rows = torch.arange(1, height + 1, dtype=torch.float32).reshape(height, 1).expand(height, width)
    cols = torch.arange(1, width + 1, dtype=torch.float32).reshape(1, width).expand(height, width)
    dim = torch.arange(half, dtype=torch.float32)
    dim = POSITION_TEMPERATURE ** (2 * (dim // 2) / half)

    def encode(coordinate: Tensor) -> Tensor:
        angles = coordinate[:, :, None] / dim  # (H, W, half)
        return torch.stack((angles[:, :, 0::2].sin(), angles[:, :, 1::2].cos()), dim=3).flatten(2)

    return torch.cat((encode(rows), encode(cols)), dim=2).permute(2, 0, 1).contiguous()


def common_labels(ref_labels: Tensor, src_labels: Tensor) -> Tensor:
    """The line labels (ascending, 0 = on no line excluded) that both (h*w,) label maps carry."""
    common = torch.unique(ref_labels[ref_labels != 0])
    return common[torch.isin(common, src_labels[src_labels != 0])]


@dataclass(frozen=True)
class LineLayout:
    """Where the pixels of one view sit in the padded line sequences.

    ``pixels`` (n,) flat pixel indices, grouped by line and row-major inside a line; ``line``
    and ``slot`` (n,) their line index and position in the sequence; ``length`` the longest line.
    """

    pixels: Tensor
    line: Tensor
    slot: Tensor
    length: int

    @staticmethod
    def build(labels: Tensor, common: Tensor) -> "LineLayout":
        """Layout of the pixels of ``labels`` (h*w,) whose label is in ``common`` (N,) ascending."""
        pixels = torch.isin(labels, common).nonzero().squeeze(1)
        line = torch.searchsorted(common, labels[pixels])
        line, order = torch.sort(line, stable=True)
        pixels = pixels[order]
        counts = torch.bincount(line, minlength=common.numel())
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.arange(line.numel(), device=line.device) - starts[line]
        return LineLayout(pixels, line, slot, int(counts.max()))

    def gather(self, values: Tensor, num_lines: int) -> Tensor:
        """(C, h*w) -> zero-padded sequences (length, num_lines, C)."""
        channels = values.shape[0]
        seq = values.new_zeros((channels, num_lines, self.length))
        seq[:, self.line, self.slot] = values[:, self.pixels]
        return seq.permute(2, 1, 0)

    def padding_mask(self, num_lines: int) -> Tensor:
        """(num_lines, length) bool, True where a sequence is padding."""
        mask = torch.ones((num_lines, self.length), dtype=torch.bool, device=self.pixels.device)
        mask[self.line, self.slot] = False
        return mask

    def scatter(self, sequences: Tensor, num_pixels: int) -> Tensor:
        """(length, num_lines, C) -> (C, num_pixels) map, zero off the lines."""
        seq = sequences.permute(2, 1, 0)
        out = sequences.new_zeros((seq.shape[0], num_pixels))
        out[:, self.pixels] = seq[:, self.line, self.slot]
        return out


class EpipolarAttentionLayer(nn.Module):
    """One post-norm layer: intra-epipolar self-attention, cross-epipolar attention, FFN.

    The attention modules are ``nn.MultiheadAttention`` (packed in-projection), sequence-first.
    """

    def __init__(self, d_model: int, num_heads: int = NUM_HEADS, dropout: float = DROPOUT):
        super().__init__()
        self.self_attention = nn.MultiheadAttention(d_model, num_heads, dropout=dropout)
        self.cross_attention = nn.MultiheadAttention(d_model, num_heads, dropout=dropout)
        self.norm_self = nn.LayerNorm(d_model)
        self.norm_cross = nn.LayerNorm(d_model)
        self.norm_feedforward = nn.LayerNorm(d_model)
        self.feedforward_in = nn.Linear(d_model, FEEDFORWARD_FACTOR * d_model)
        self.feedforward_out = nn.Linear(FEEDFORWARD_FACTOR * d_model, d_model)
        self.dropout = nn.Dropout(dropout)

    def forward(self, ref: Tensor, src: Tensor, ref_padding: Tensor, src_padding: Tensor,
                ref_position: Tensor, src_position: Tensor) -> Tensor:
        """Augmented source sequences.

        Args:
            ref, src: (L_r, N, C) and (L_s, N, C) sequences, N lines.
            ref_padding, src_padding: (N, L_r) and (N, L_s), True on padding.
            ref_position, src_position: positional encodings shaped like ``ref`` and ``src``.

        Returns:
            (L_s, N, C).
        """
        query = src + src_position
        # need_weights=False: no head-averaged weight matrix, and PyTorch's fused attention kernel
        attended = self.self_attention(query, query, value=src, key_padding_mask=src_padding, need_weights=False)[0]
        src = self.norm_self(src + self.dropout(attended))
        attended = self.cross_attention(src + src_position, ref + ref_position, value=ref,
                                        key_padding_mask=ref_padding, need_weights=False)[0]
        src = self.norm_cross(src + self.dropout(attended))
        update = self.feedforward_out(self.dropout(F.relu(self.feedforward_in(src))))
        return self.norm_feedforward(src + self.dropout(update))


class EpipolarTransformer(nn.Module):
    """Augments a source view's coarse features along the epipolar lines it shares with the reference."""

    def __init__(self, channels: int):
        super().__init__()
        self.channels = channels
        self.attention_layer = EpipolarAttentionLayer(channels)
        self.local_augmentation = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.residual = nn.Conv2d(channels, channels, 1, bias=False)

    def forward(self, ref_coarse: Tensor, src_coarse: Tensor, ref_labels: Tensor, src_labels: Tensor,
                position: Tensor | None = None) -> Tensor:
        """Augmented source coarse features.

        Args:
            ref_coarse, src_coarse: (B, C, h, w) coarsest encoder outputs.
            ref_labels, src_labels: (B, h, w) integer line labels (0 = on no line) of this pair.
            position: (C, h, w) :func:`sine_position_encoding` on the features' device, when the
                caller has it for several pairs (computed here otherwise).

        Returns:
            (B, C, h, w); a batch item with at most one common label is returned unchanged.
        """
        batch, channels, height, width = src_coarse.shape
        if position is None:
            position = sine_position_encoding(channels, height, width).to(src_coarse.device)
        position = position.reshape(channels, -1)
        ref_labels = ref_labels.to(src_coarse.device, torch.long).reshape(batch, -1)
        src_labels = src_labels.to(src_coarse.device, torch.long).reshape(batch, -1)
        items = []
        for b in range(batch):
            augmented = self._augment_one(ref_coarse[b], src_coarse[b], ref_labels[b], src_labels[b], position)
            items.append(src_coarse[b] if augmented is None else augmented)
        return torch.stack(items)

    def _augment_one(self, ref: Tensor, src: Tensor, ref_labels: Tensor, src_labels: Tensor,
                     position: Tensor) -> Tensor | None:
        """One pair: (C, h, w) features, (h*w,) labels, (C, h*w) encoding -> (C, h, w) or None."""
        channels, height, width = src.shape
        common = common_labels(ref_labels, src_labels)
        num_lines = common.numel()
        if num_lines <= 1:
            return None
        ref_layout = LineLayout.build(ref_labels, common)
        src_layout = LineLayout.build(src_labels, common)
        ref_flat = ref.reshape(channels, -1)
        src_flat = src.reshape(channels, -1)
        augmented = self.attention_layer(
            ref_layout.gather(ref_flat, num_lines), src_layout.gather(src_flat, num_lines),
            ref_layout.padding_mask(num_lines), src_layout.padding_mask(num_lines),
            ref_layout.gather(position, num_lines), src_layout.gather(position, num_lines))
        lines_map = src_layout.scatter(augmented, height * width).reshape(1, channels, height, width)
        off_lines = (lines_map == 0).all(dim=1, keepdim=True)
        lines_map = torch.where(off_lines, self.local_augmentation(lines_map), lines_map)
        return src + self.residual(lines_map)[0]
