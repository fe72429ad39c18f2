"""Self-supervised losses for posed photographs without depth: the losses of unsupervised MVS.

The network's depth is the most probable hypothesis (not differentiable), so these losses
act on the *expected* depth of each stage, ``sum_d p_d h_d``. For every stage, at that
stage's resolution:

- **photometric consistency**: each source image is warped into the reference by the depth
  (:func:`warp_sources`) and compared with the reference by ``0.85 (1 - SSIM) / 2 + 0.15 L1``
  (SSIM over 3 x 3 windows); per pixel only the ``best_k`` lowest errors over the sources
  count, so a source that does not see the point (occlusion, leaving the image) does not
  punish the right depth;
- **edge-aware smoothness** of the depth divided by its mean: first differences weighted by
  ``exp(-|image gradient|)``, so depth may jump where the image has an edge;
- **multi-view depth consistency** between two reference views estimated in the same batch
  (samples ``a`` and ``b`` of :class:`PairedViews`): ``a``'s depth lifted to 3-D and seen from
  ``b`` must agree with ``b``'s depth there (relative difference, where it projects inside,
  truncated so that occlusions do not pull).

Shapes: images (B, V, 3, H, W) in [0, 1]; projection stacks (B, V, 2, 4, 4) (extrinsic,
intrinsic) at the depth's resolution; depth (B, H, W).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

from etmvs_cli.errors import InputError
from etmvs_cli.io.mvsnet import CamFile
from etmvs_cli.scene import Scene
from etmvs_cli.training.datasets.core import (
    MVSTrainingDataset,
    ReferenceDepth,
    SampleOptions,
    SampleSpec,
    specs_from_pairs,
)
from etmvs_cli.training.datasets.mvsnet import MVSNetLayout

#: The depth planes and interval scale of the test preset, as MVSNetLayout's defaults.
NUM_PLANES, INTERVAL_SCALE = 192, 1.06

#: A source error that cannot be measured (the point leaves the image) counts as this.
UNSEEN_ERROR = 10.0
#: Depth consistency is a truncated L1: a relative difference beyond this is taken for an
#: occlusion (the other view sees something in front) and adds a constant, no gradient.
OCCLUDED_DIFFERENCE = 0.1


@dataclass(frozen=True)
class SelfSupervisedWeights:
    """Weights of the terms: ``photometric``, ``smoothness``, ``consistency``; ``best_k``
    sources per pixel; ``stages``: weight of each cascade stage, coarse first."""

    photometric: float = 1.0
    smoothness: float = 0.05
    consistency: float = 0.1
    best_k: int = 2
    stages: tuple[float, ...] = (0.25, 0.25, 0.5, 1.0)


def full_projection(proj: Tensor) -> Tensor:
    """(..., 4, 4) ``[[K E_3x4], [0 0 0 1]]`` from (..., 2, 4, 4) extrinsic / intrinsic stacks."""
    full = proj[..., 0, :, :].clone()
    full[..., :3, :4] = proj[..., 1, :3, :3] @ proj[..., 0, :3, :4]
    return full


def _project(depth: Tensor, ref_to_src: Tensor) -> tuple[Tensor, Tensor]:
    """Pixels of a (B, H, W) ``depth`` map moved by (B, 4, 4) ``ref_to_src``: the (B, H, W, 2)
    grid_sample coordinates in [-1, 1] and the (B, H, W) depth in the other view."""
    batch, height, width = depth.shape
    ys, xs = torch.meshgrid(torch.arange(height, device=depth.device, dtype=depth.dtype),
                            torch.arange(width, device=depth.device, dtype=depth.dtype), indexing="ij")
    pixels = torch.stack([xs, ys, torch.ones_like(xs)]).reshape(1, 3, -1)  # (1, 3, HW)
    points = ref_to_src[:, :3, :3] @ (pixels * depth.reshape(batch, 1, -1)) + ref_to_src[:, :3, 3:]
    z = points[:, 2]
    safe = z.clamp(min=1e-6)
    grid = torch.stack([points[:, 0] / safe / max(width - 1, 1) * 2 - 1,
                        points[:, 1] / safe / max(height - 1, 1) * 2 - 1], dim=-1)
    return grid.reshape(batch, height, width, 2), z.reshape(batch, height, width)


def warp_sources(images: Tensor, proj: Tensor, depth: Tensor) -> tuple[Tensor, Tensor]:
    """Each source image seen from the reference through ``depth``.

    Args:
        images: (B, V, 3, H, W), view 0 the reference.
        proj: (B, V, 2, 4, 4) at the resolution of ``depth``.
        depth: (B, H, W).

    Returns:
        ``(warped, seen)``: (B, V-1, 3, H, W) and (B, V-1, H, W) bool, True where the point
        lies in front of the source and inside its image.
    """
    full = full_projection(proj.to(depth.dtype))
    reference_inverse = torch.linalg.inv(full[:, 0])
    warped, seen = [], []
    for src in range(1, images.shape[1]):
        grid, z = _project(depth, full[:, src] @ reference_inverse)
        warped.append(F.grid_sample(images[:, src].to(depth.dtype), grid, mode="bilinear", padding_mode="border",
                                    align_corners=True))
        seen.append((grid.abs() <= 1).all(dim=-1) & (z > 0))
    return torch.stack(warped, dim=1), torch.stack(seen, dim=1)


def ssim_dissimilarity(x: Tensor, y: Tensor) -> Tensor:
    """(N, 3, H, W) ``(1 - SSIM) / 2`` in [0, 1] over 3 x 3 windows of (N, 3, H, W) images."""
    c1, c2 = 0.01**2, 0.03**2
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    ssim = ((2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sigma_x + sigma_y + c2))
    return ((1 - ssim) / 2).clamp(0, 1)


def photometric_loss(images: Tensor, proj: Tensor, depth: Tensor, best_k: int = 2) -> Tensor:
    """() mean over pixels of the ``best_k`` lowest per-source errors ``0.85 (1 - SSIM) / 2 +
    0.15 |I_ref - I_src->ref|`` (channel means); shapes as in :func:`warp_sources`."""
    warped, seen = warp_sources(images, proj, depth)
    batch, sources = warped.shape[:2]
    reference = images[:, :1].to(depth.dtype).expand_as(warped).reshape(batch * sources, *warped.shape[2:])
    flat = warped.reshape(batch * sources, *warped.shape[2:])
    error = 0.85 * ssim_dissimilarity(reference, flat).mean(1) + 0.15 * (reference - flat).abs().mean(1)
    error = error.reshape(batch, sources, *error.shape[1:])
    error = torch.where(seen, error, torch.full_like(error, UNSEEN_ERROR))
    best = torch.topk(error, min(best_k, sources), dim=1, largest=False).values  # (B, k, H, W)
    counted = best < UNSEEN_ERROR
    return (best * counted).sum() / counted.sum().clamp(min=1)


def smoothness_loss(depth: Tensor, image: Tensor) -> Tensor:
    """() edge-aware smoothness of (B, H, W) ``depth`` divided by its per-image mean, weighted
    by ``exp(-|grad image|)`` of the (B, 3, H, W) reference ``image``."""
    normalised = depth / depth.mean(dim=(1, 2), keepdim=True).clamp(min=1e-6)
    dx = (normalised[:, :, 1:] - normalised[:, :, :-1]).abs()
    dy = (normalised[:, 1:] - normalised[:, :-1]).abs()
    image = image.to(depth.dtype)
    wx = torch.exp(-(image[..., :, 1:] - image[..., :, :-1]).abs().mean(1))
    wy = torch.exp(-(image[..., 1:, :] - image[..., :-1, :]).abs().mean(1))
    return (dx * wx).mean() + (dy * wy).mean()


def depth_consistency_loss(depth_a: Tensor, proj_a: Tensor, depth_b: Tensor, proj_b: Tensor) -> Tensor:
    """() mean relative difference between ``depth_a`` (B, H, W) moved into view ``b`` and
    ``depth_b`` (B, H, W) read there, over pixels of ``a`` that land inside ``b``, truncated at
    :data:`OCCLUDED_DIFFERENCE`.
    ``proj_a``, ``proj_b``: (B, 2, 4, 4) of the two views at that resolution."""
    full_a, full_b = full_projection(proj_a.to(depth_a.dtype)), full_projection(proj_b.to(depth_a.dtype))
    grid, z = _project(depth_a, full_b @ torch.linalg.inv(full_a))
    seen = (grid.abs() <= 1).all(dim=-1) & (z > 0)
    sampled = F.grid_sample(depth_b.unsqueeze(1), grid, mode="bilinear", padding_mode="border",
                            align_corners=True).squeeze(1)
    difference = (z - sampled).abs() / z.abs().clamp(min=1e-6)
    return (difference.clamp(max=OCCLUDED_DIFFERENCE) * seen).sum() / seen.sum().clamp(min=1)


def expected_depth(output) -> Tensor:
    """(B, h, w) differentiable depth of a stage: ``sum_d p_d h_d``."""
    return (output.probability.float() * output.hypotheses.float()).sum(dim=1)


def _resize(images: Tensor, size: tuple[int, int]) -> Tensor:
    batch, views = images.shape[:2]
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    flat = F.interpolate(images.reshape(batch * views, *images.shape[2:]).float(), size=size, mode="bilinear",
                         align_corners=False)
    return flat.reshape(batch, views, *flat.shape[1:])


def self_supervised_loss(outputs: Sequence, images: Tensor, proj_matrices: Sequence[Tensor],
                         weights: SelfSupervisedWeights = SelfSupervisedWeights(),
                         pairs: int = 0) -> tuple[Tensor, dict[str, Tensor]]:
    """The weighted sum over stages of the three terms, and each term summed over stages.

    ``outputs``: the model's StageOutput list; ``images`` (B, V, 3, H, W); ``proj_matrices``:
    4 stage stacks (B, V, 2, 4, 4). ``pairs`` > 0: the first ``pairs`` samples of the batch and
    the next ``pairs`` are pairs of views of one scene (:class:`PairedViews`), whose depths are
    also held to each other (consistency); 0 leaves that term out.
    """
    terms = {"photometric": images.new_zeros(()), "smoothness": images.new_zeros(()),
             "consistency": images.new_zeros(())}
    for stage, (output, proj) in enumerate(zip(outputs, proj_matrices)):
        stage_weight = weights.stages[stage]
        depth = expected_depth(output)
        scaled = _resize(images, tuple(depth.shape[-2:]))
        proj = proj.to(depth.device)
        terms["photometric"] = terms["photometric"] + stage_weight * photometric_loss(scaled, proj, depth,
                                                                                      weights.best_k)
        terms["smoothness"] = terms["smoothness"] + stage_weight * smoothness_loss(depth, scaled[:, 0])
        if pairs:
            a, b = slice(0, pairs), slice(pairs, 2 * pairs)
            both = (depth_consistency_loss(depth[a], proj[a, 0], depth[b], proj[b, 0])
                    + depth_consistency_loss(depth[b], proj[b, 0], depth[a], proj[a, 0]))
            terms["consistency"] = terms["consistency"] + stage_weight * both / 2
    total = (weights.photometric * terms["photometric"] + weights.smoothness * terms["smoothness"]
             + weights.consistency * terms["consistency"])
    return total, terms


class PosedLayout(MVSNetLayout):
    """Posed MVSNet-layout scenes without depth (``images/``, ``cams/``, ``pair.txt``): what
    ``etmvs sfm`` or ``etmvs import`` write, each given by its folder. Every reference's mask
    is empty; images, cameras and depth ranges are read as :class:`MVSNetLayout` reads them."""

    name = "posed (no depth)"

    def __init__(self, roots: Sequence[str | Path]):
        self.root = Path(roots[0]) if roots else Path(".")
        self.num_planes, self.interval_scale = NUM_PLANES, INTERVAL_SCALE
        self.scenes: dict[str, Scene] = {}
        self._specs: list[SampleSpec] = []
        for index, root in enumerate(roots):
            name = f"{index}:{Path(root).name}"
            self.scenes[name] = Scene(root)
            self._specs += specs_from_pairs(name, list(self.scenes[name].pairs.values()))
        if not self._specs:
            raise InputError("--self-supervised: the scenes list no reference view with a source view")

    def reference_depth(self, spec: SampleSpec, ref_cam: CamFile) -> ReferenceDepth:
        height, width = self.image(spec, spec.ref).shape[:2]
        return ReferenceDepth(np.zeros((height, width), np.float32), np.zeros((height, width), bool))


class PairedViews(Dataset):
    """Items of two samples of one posed scene, ``{"a": ..., "b": ...}``: a reference view and
    its best source as a reference in turn, so that their depths can be held to each other.
    Samples are built without the random scene scale (both must share units), with the
    first ``options.num_views - 1`` sources."""

    def __init__(self, layout: PosedLayout, options: SampleOptions):
        fixed = SampleOptions(num_views=options.num_views, height=options.height, width=options.width,
                              robust=False, colour_jitter=0.0, seed=options.seed)
        self.samples = MVSTrainingDataset(layout, fixed)
        index = {(s.scene, s.ref): i for i, s in enumerate(self.samples.specs)}
        self.partner = [index.get((s.scene, s.sources[0]), i) if s.sources else i
                        for i, s in enumerate(self.samples.specs)]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, key: int | tuple[int, int]) -> dict:
        index = key[1] if isinstance(key, tuple) else key
        return {"a": self.samples[index], "b": self.samples[self.partner[index]]}


def join_pair_batch(batch: dict) -> dict:
    """A collated :class:`PairedViews` batch as one batch: samples ``a`` then samples ``b``
    (tensors concatenated along the batch, in every nested list)."""

    def join(a, b):
        if isinstance(a, Tensor):
            return torch.cat([a, b])
        if isinstance(a, dict):
            return {k: join(a[k], b[k]) for k in a}
        if isinstance(a, (list, tuple)):
            if a and all(isinstance(x, (Tensor, list, tuple, dict)) for x in a):
                return [join(x, y) for x, y in zip(a, b)]
            return list(a) + list(b)
        return a

    return join(batch["a"], batch["b"])
