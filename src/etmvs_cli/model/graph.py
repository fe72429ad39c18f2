"""ET-MVSNet as one traceable graph, for ONNX export and the runtimes that run it.

:class:`ETMVSNet` depends on its data in two places: the epipolar pair search (which pixels
lie on which matching line, section 2) and the inversion of the reference projection. Both run
outside this graph (:func:`graph_inputs`, in PyTorch and numpy as the network itself runs them)
and come in as tensors:

- ``rotations`` / ``translations``: ``M = P_src @ inv(P_ref)`` of every stage and source view;
- ``position``: the sine encoding of the coarse grid;
- ``ref_index`` / ``src_index`` / ``scatter_index``: where every epipolar line's pixels are.
  The lines of all source views are packed into one batch of sequences (zero-padded to the
  longest line), so one attention call serves every view, whatever their number.

Everything else (features, the epipolar transformer's attention, the cost volumes of all source
views at once, the regularisers, the cascade's hypotheses) is in the graph, with the network's
own modules, so the graph loads the same checkpoints. It computes what :class:`ETMVSNet`
computes, in another summation order: the views' costs are summed as one reduction instead of
one by one. One batch item; height and width multiples of 64, number of views, and the line
counts and lengths are dynamic.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from etmvs_cli.model.cost_volume import (
    VIEW_WEIGHT_EPS,
    combined_projection,
    group_correlation,
    pixel_grid,
    sampling_grid,
    view_weight,
)
from etmvs_cli.model.epipolar_transformer import LineLayout, common_labels, sine_position_encoding
from etmvs_cli.model.etmvsnet import NUM_STAGES, ETMVSNet, compute_epipolar_labels
from etmvs_cli.model.hypotheses import initial_hypotheses, inverse_depth_bounds, refined_hypotheses

#: The graph's inputs and outputs, in order.
INPUT_NAMES = ("images", "rotations", "translations", "depth_range", "position",
               "ref_index", "src_index", "scatter_index")
OUTPUT_NAMES = ("depth", "confidence", "probability1")


@dataclass(frozen=True)
class EpipolarIndex:
    """The packed epipolar lines of one reference view and its S sources on an h x w grid.

    Attributes:
        ref_index: (N, L_r) int64, the reference pixel of each line's slot; ``h*w`` on padding.
        src_index: (N, L_s) int64, ``view * h*w + pixel`` of each source slot; ``S*h*w`` on padding.
        scatter_index: (S, h, w) int64, the slot ``line * L_s + slot`` each source pixel is
            augmented from; ``N*L_s`` for pixels on no line.
    """

    ref_index: np.ndarray
    src_index: np.ndarray
    scatter_index: np.ndarray

    @staticmethod
    def pack(labels: Sequence[tuple[Tensor, Tensor]], round_to: int = 1) -> "EpipolarIndex":
        """From the per-source ``(ref_labels, src_labels)`` maps (1, h, w) of
        :func:`compute_epipolar_labels`. A source with at most one common line gets none (the
        network leaves its features unchanged). Dummy lines that nothing is scattered from
        (one slot, on pixel 0) keep the sequences non-empty and round the number of lines up
        to a multiple of ``round_to``; the lengths are rounded up likewise, with padding, so
        that a runtime compiling the graph per input shape meets few shapes (the outputs
        move by float rounding only)."""
        num_sources = len(labels)
        num_pixels = labels[0][0].numel()
        layouts = []
        for view, (ref_labels, src_labels) in enumerate(labels):
            ref_flat, src_flat = ref_labels.reshape(-1).long(), src_labels.reshape(-1).long()
            common = common_labels(ref_flat, src_flat)
            if common.numel() > 1:
                layouts.append((view, common.numel(), LineLayout.build(ref_flat, common),
                                LineLayout.build(src_flat, common)))
        def rounded(value: int) -> int:
            return -(-max(value, 1) // round_to) * round_to

        num_lines = sum(item[1] for item in layouts)
        rows = rounded(num_lines)
        ref_length = rounded(max([item[2].length for item in layouts], default=1))
        src_length = rounded(max([item[3].length for item in layouts], default=1))
        ref_index = np.full((rows, ref_length), num_pixels, dtype=np.int64)
        src_index = np.full((rows, src_length), num_sources * num_pixels, dtype=np.int64)
        scatter_index = np.full(num_sources * num_pixels, rows * src_length, dtype=np.int64)
        ref_index[num_lines:, 0] = src_index[num_lines:, 0] = 0
        first_line = 0
        for view, count, ref_layout, src_layout in layouts:
            ref_index[first_line + ref_layout.line.numpy(), ref_layout.slot.numpy()] = ref_layout.pixels.numpy()
            src_pixels = view * num_pixels + src_layout.pixels.numpy()
            src_lines = first_line + src_layout.line.numpy()
            src_index[src_lines, src_layout.slot.numpy()] = src_pixels
            scatter_index[src_pixels] = src_lines * src_length + src_layout.slot.numpy()
            first_line += count
        height, width = labels[0][0].shape[-2:]
        return EpipolarIndex(ref_index, src_index, scatter_index.reshape(num_sources, height, width))


def graph_inputs(images: np.ndarray, proj_matrices: Sequence[np.ndarray], depth_min: float,
                 depth_max: float, line_round_to: int = 1) -> dict[str, np.ndarray]:
    """The inputs of :class:`ETMVSNetGraph` for one view set.

    Args:
        images: (V, 3, H, W) float32 in [0, 1], reference first.
        proj_matrices: 4 arrays (V, 2, 4, 4), stage 1 first (as :meth:`Scene.load_views` gives them).
        depth_min, depth_max: the depth range.
        line_round_to: the line count and lengths rounded up to a multiple of this
            (:meth:`EpipolarIndex.pack`).

    Returns:
        numpy arrays by :data:`INPUT_NAMES`: images (V, 3, H, W), rotations (4, S, 3, 3),
        translations (4, S, 3, 1), depth_range (2,), position (64, H/8, W/8), and the
        :class:`EpipolarIndex` arrays.
    """
    height, width = images.shape[-2:]
    rotations, translations = [], []
    with torch.no_grad():
        for proj in proj_matrices:
            proj = torch.from_numpy(np.ascontiguousarray(proj, dtype=np.float32))
            inverse_ref = torch.inverse(combined_projection(proj[:1]))
            relative = torch.matmul(combined_projection(proj[1:]), inverse_ref)
            rotations.append(relative[:, :3, :3])
            translations.append(relative[:, :3, 3:4])
        stage1 = torch.from_numpy(np.ascontiguousarray(proj_matrices[0], dtype=np.float32)).unsqueeze(0)
        labels = compute_epipolar_labels(stage1, height // 8, width // 8)
    index = EpipolarIndex.pack(labels, line_round_to)
    return {
        "images": np.ascontiguousarray(images, dtype=np.float32),
        "rotations": torch.stack(rotations).numpy(),
        "translations": torch.stack(translations).numpy(),
        "depth_range": np.array([depth_min, depth_max], dtype=np.float32),
        "position": sine_position_encoding(64, height // 8, width // 8).numpy(),
        "ref_index": index.ref_index,
        "src_index": index.src_index,
        "scatter_index": index.scatter_index,
    }


class ETMVSNetGraph(nn.Module):
    """A loaded :class:`ETMVSNet` (batch norm folded or not) with tensor inputs only.

    The network's modules are shared, not copied: the graph is the network seen another way.
    """

    def __init__(self, network: ETMVSNet):
        super().__init__()
        if not network.use_epipolar_transformer:
            raise ValueError("the graph is of ET-MVSNet with its epipolar transformer")
        self.network = network

    def forward(self, images: Tensor, rotations: Tensor, translations: Tensor, depth_range: Tensor,
                position: Tensor, ref_index: Tensor, src_index: Tensor,
                scatter_index: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Depth of the reference view (view 0), as :func:`graph_inputs` describes the inputs.

        Returns:
            depth (H, W) of the last stage; confidence (4, H, W), each stage's at the input
            resolution; probability1 (D_1, H/8, W/8), the first stage's probabilities.
        """
        network = self.network
        height, width = images.shape[-2:]
        levels = list(network.features.encode(images))
        levels[3] = self._epipolar_augmented(levels[3], position, ref_index, src_index, scatter_index)
        stage_features = network.features.decode(*levels, by_taps=True)
        depth_min, depth_max = depth_range[0:1], depth_range[1:2]
        depth = hypotheses = probability1 = None
        confidences = []
        for stage in range(NUM_STAGES):
            features = stage_features[stage]
            h, w = features.shape[-2:]
            if stage == 0:
                hypotheses = initial_hypotheses(depth_min, depth_max, network.ndepths[0], h, w)
            else:
                near, far = inverse_depth_bounds(depth, hypotheses, network.depth_ratios[stage - 1])
                hypotheses = refined_hypotheses(near, far, network.ndepths[stage], h, w)
            cost = self._cost_volume(features, rotations[stage], translations[stage], hypotheses,
                                     network.groups[stage])
            probability = F.softmax(network.regularizers[stage](cost), dim=1)
            peak, best = probability.max(1, keepdim=True)
            depth = torch.gather(hypotheses, 1, best).squeeze(1)
            if stage == 0:
                probability1 = probability[0]
            if stage < NUM_STAGES - 1:
                peak = F.interpolate(peak, size=(height, width), mode="bilinear", align_corners=True)
            confidences.append(peak[:, 0])
        return depth[0], torch.cat(confidences), probability1

    def _epipolar_augmented(self, coarse: Tensor, position: Tensor, ref_index: Tensor, src_index: Tensor,
                            scatter_index: Tensor) -> Tensor:
        """(V, C, h, w) coarse features with every source's augmented along its epipolar lines."""
        transformer = self.network.features.epipolar_transformer
        num_views, channels, h, w = coarse.shape
        ref_flat = F.pad(coarse[0].reshape(channels, h * w), (0, 1))
        src = coarse[1:]
        src_flat = F.pad(src.transpose(0, 1).reshape(channels, -1), (0, 1))
        position = position.reshape(channels, h * w)
        ref_position = F.pad(position, (0, 1))
        src_position = F.pad(position.repeat(1, num_views - 1), (0, 1))
        ref_padding = ref_index == h * w
        src_padding = src_index == (num_views - 1) * h * w

        def sequences(values: Tensor, index: Tensor) -> Tensor:  # (C, n + 1), (N, L) -> (L, N, C)
            return values[:, index].permute(2, 1, 0)

        augmented = transformer.attention_layer(
            sequences(ref_flat, ref_index), sequences(src_flat, src_index), ref_padding.to(torch.bool),
            src_padding.to(torch.bool), sequences(ref_position, ref_index), sequences(src_position, src_index))
        slots = F.pad(augmented.permute(2, 1, 0).reshape(channels, -1), (0, 1))
        lines_map = slots[:, scatter_index.reshape(-1)].reshape(channels, num_views - 1, h, w).transpose(0, 1)
        off_lines = (lines_map == 0).all(dim=1, keepdim=True)
        lines_map = torch.where(off_lines, transformer.local_augmentation(lines_map), lines_map)
        return torch.cat((coarse[:1], src + transformer.residual(lines_map)))

    @staticmethod
    def _cost_volume(features: Tensor, rotations: Tensor, translations: Tensor, hypotheses: Tensor,
                     groups: int) -> Tensor:
        """The aggregated group-correlation cost of all sources at once.

        Args:
            features: (V, C, h, w), reference first; rotations (S, 3, 3), translations (S, 3, 1);
            hypotheses: (1, D, h, w).

        Returns:
            (1, G, D, h, w).
        """
        num_views, channels, h, w = features.shape
        num_sources, num_depths = num_views - 1, hypotheses.shape[1]
        pixels = pixel_grid(h, w, features.device)
        rot_pixels = torch.matmul(rotations, pixels)
        grid = sampling_grid(rot_pixels, translations, hypotheses.expand(num_sources, -1, -1, -1), h, w)
        warped = F.grid_sample(features[1:], grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        cost = group_correlation(features[:1], warped.reshape(num_sources, channels, num_depths, h, w), groups)
        weight = view_weight(cost, channels)  # (S, D, h, w)
        weighted = (weight.unsqueeze(1) * cost).sum(0, keepdim=True)
        return weighted / (VIEW_WEIGHT_EPS + weight.sum(0, keepdim=True)).unsqueeze(1)

