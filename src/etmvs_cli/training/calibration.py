"""What a confidence value means: the share of pixels within 1 % of the truth per confidence bin.

ET-MVSNet's confidence is the probability mass of the final stage around its depth estimate.
Whether a pixel with confidence 0.4 is usually right depends on the weights, so the fusion
threshold of one set of weights (the DTU preset, 0.55, for the authors') is no guide for
another. A :class:`CalibrationTable` measures it on held-out views with exact depth;
:func:`choose_threshold` picks the lowest confidence that keeps pixels at least as often
right (within 1 %) as the DTU preset does: as many pixels as possible, no less precise. The
chosen value travels in the weights' card (``"fusion_conf"``) and from there into every depth
workspace those weights make (``weights.json``), where fusion reads it (:meth:`etmvs_cli.fusion.FusionOptions.for_workspace`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

#: Confidence bin edges: finer at the low end, where most pixels of real photos fall.
BIN_EDGES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0 + 1e-6)
#: The DTU preset of the dynamic rule, the threshold a chosen one must not be less precise than.
PRESET_THRESHOLD = 0.55
#: Pixels fewer than this in a bin make its share too noisy to choose a threshold from.
MIN_BIN_PIXELS = 200


@dataclass
class CalibrationTable:
    """Per confidence bin ``[edges[i], edges[i + 1])``: ``pixels`` counted and how many of them
    are ``within`` 1 % of the true depth. Tables of several views add up (:meth:`add`)."""

    edges: tuple[float, ...] = BIN_EDGES
    pixels: np.ndarray | None = None
    within: np.ndarray | None = None

    def __post_init__(self) -> None:
        bins = len(self.edges) - 1
        self.pixels = np.zeros(bins, dtype=np.int64) if self.pixels is None else self.pixels
        self.within = np.zeros(bins, dtype=np.int64) if self.within is None else self.within

    def add(self, confidence: torch.Tensor, depth: torch.Tensor, depth_gt: torch.Tensor, mask: torch.Tensor,
            tolerance: float = 0.01) -> None:
        """Count one view: ``confidence``, ``depth``, ``depth_gt``, ``mask`` (H, W) each; only
        pixels with ``mask`` and a positive true depth count."""
        valid = mask.bool() & (depth_gt > 0)
        conf = confidence[valid].double().cpu().numpy()
        good = ((depth[valid] - depth_gt[valid]).abs() <= tolerance * depth_gt[valid]).cpu().numpy()
        index = np.clip(np.searchsorted(self.edges, conf, side="right") - 1, 0, len(self.edges) - 2)
        self.pixels += np.bincount(index, minlength=len(self.pixels))
        self.within += np.bincount(index, weights=good, minlength=len(self.pixels)).astype(np.int64)

    @property
    def share_within(self) -> np.ndarray:
        """(bins,) share within 1 % per bin (NaN for an empty bin)."""
        return np.where(self.pixels > 0, self.within / np.maximum(self.pixels, 1), np.nan)

    def kept_above(self, threshold: float) -> tuple[float, float]:
        """``(share of pixels kept, share of those within 1 %)`` when keeping confidence >= the
        bin edge ``threshold``."""
        keep = np.asarray(self.edges[:-1]) >= threshold - 1e-9
        kept = int(self.pixels[keep].sum())
        return kept / max(int(self.pixels.sum()), 1), int(self.within[keep].sum()) / max(kept, 1)

    def rows(self) -> list[tuple[str, float, float]]:
        """``(bin label, share of all pixels, share within 1 %)`` per bin."""
        total = max(int(self.pixels.sum()), 1)
        return [(f"{lo:.1f}-{min(hi, 1.0):.1f}", count / total, share)
                for lo, hi, count, share in zip(self.edges[:-1], self.edges[1:], self.pixels, self.share_within)]

    def format(self) -> str:
        """The table as text lines: bin, share of pixels, share within 1 %."""
        lines = [f"{'confidence':<11} {'pixels':>7} {'within 1%':>10}"]
        for label, share, within in self.rows():
            lines.append(f"{label:<11} {share:>7.3f} {within:>10.3f}")
        return "\n".join(lines)


def choose_threshold(table: CalibrationTable, preset: float = PRESET_THRESHOLD) -> float:
    """The lowest bin edge, from the first bin holding at least :data:`MIN_BIN_PIXELS` pixels
    up, whose kept pixels (confidence above it) are within 1 % at least as often as those the
    ``preset`` keeps (the bins from the one holding ``preset``). Weights whose confidence rises
    with accuracy get about the preset; weights whose lower bins are as often right get a lower
    threshold and keep more."""
    edges = np.asarray(table.edges[:-1])
    preset_edge = float(edges[edges <= preset + 1e-9].max())
    _, preset_precision = table.kept_above(preset_edge)
    for index in np.flatnonzero(table.pixels >= MIN_BIN_PIXELS):
        if table.kept_above(float(edges[index]))[1] >= preset_precision - 1e-9:
            return float(edges[index])
    return preset_edge


def calibrate(model: torch.nn.Module, samples, device: torch.device | str = "cpu") -> CalibrationTable:
    """The calibration table of ``model`` (in eval mode) over ``samples``: training-loader
    samples with exact depth (``images``, ``proj_matrices``, ``depth_min``, ``depth_max``,
    ``depth``, ``mask``, ``epipolar_labels``), e.g. a :class:`MVSTrainingDataset` of held-out
    synthetic views built with ``robust=False``."""
    table = CalibrationTable()
    for sample in samples:
        depth, confidence = predict_sample(model, sample, torch.device(device))
        table.add(confidence, depth, sample["depth"][3], sample["mask"][3] > 0.5)
    return table


def predict_stages(model: torch.nn.Module, sample: dict, device: torch.device) -> list:
    """The :class:`~etmvs_cli.model.etmvsnet.StageOutput` list (batch of one, on ``device``,
    stage 1 first) of ``model`` on one training-loader sample (ET-MVSNet's four stages, with its
    epipolar labels). A CasMVSNet gets its three stages' projections made from the sample's
    full-resolution one (and computes its own epipolar labels)."""
    from etmvs_cli.geometry.cameras import CASMVSNET_LAYOUT, stage_projections
    from etmvs_cli.model import CasMVSNet

    projections, labels = sample["proj_matrices"], [[r[None], s[None]] for r, s in sample["epipolar_labels"]]
    if isinstance(model, CasMVSNet):
        full = projections[-1].numpy()
        projections = [torch.from_numpy(p) for p in
                       stage_projections(full[:, 0], full[:, 1, :3, :3], CASMVSNET_LAYOUT.stage_scales)]
        labels = None
    with torch.inference_mode():
        return model(sample["images"][None].to(device), [p[None].to(device) for p in projections],
                     sample["depth_min"].reshape(1).to(device), sample["depth_max"].reshape(1).to(device),
                     epipolar_labels=labels)


def predict_sample(model: torch.nn.Module, sample: dict, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Final-stage depth and confidence, (H, W) each on the CPU, of ``model`` on one
    training-loader sample (with its epipolar labels)."""
    final = predict_stages(model, sample, device)[-1]
    return final.depth[0].float().cpu(), final.confidence[0].float().cpu()
