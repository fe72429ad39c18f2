"""The one sample builder behind every training layout.

A layout (DTU, BlendedMVS, plain MVSNet) only says where things are: it lists
:class:`SampleSpec` entries (a reference view, its ranked sources) and reads one view's image and
cam file and the reference's depth and mask. Everything else happens here, the same way for
all of them: the choice of sources, the "robust training" scene scale, colour jitter, bringing
the views to the training size, the per-stage projection matrices, the per-stage depth targets
and the epipolar line labels of the Epipolar Transformer (computed here, in the loader workers,
so the training step does not wait for the CPU search).
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from etmvs_cli.errors import InputError
from etmvs_cli.geometry.cameras import (
    ETMVSNET_LAYOUT,
    SIZE_BASE,
    STAGE_SCALES,
    InputLayout,
    scale_intrinsic,
    stage_projections,
)
from etmvs_cli.io.mvsnet import CamFile, PairEntry


@dataclass(frozen=True)
class SampleSpec:
    """One training sample: ``ref`` of ``scene`` with its ranked candidate ``sources``.

    ``light`` picks one of several images of the same view (DTU's 7 lights), else ``None``.
    """

    scene: str
    ref: int
    sources: tuple[int, ...]
    light: int | None = None


@dataclass
class ReferenceDepth:
    """The reference view's ground truth on its image grid: ``depth`` (H, W) float32 and
    ``mask`` (H, W) bool (True = supervise)."""

    depth: np.ndarray
    mask: np.ndarray


class Layout(abc.ABC):
    """Where a data set keeps its files. Subclasses validate the folder on construction and
    raise :class:`InputError` naming the file expected and where."""

    name = "layout"

    @abc.abstractmethod
    def specs(self) -> list[SampleSpec]:
        """Every sample of the data set, in a fixed order."""

    @abc.abstractmethod
    def image(self, spec: SampleSpec, view: int) -> np.ndarray:
        """(H, W, 3) float32 RGB in [0, 1] of ``view`` (under ``spec.light``)."""

    @abc.abstractmethod
    def camera(self, spec: SampleSpec, view: int) -> CamFile:
        """``view``'s cam file, its intrinsic for the image :meth:`image` returns."""

    @abc.abstractmethod
    def reference_depth(self, spec: SampleSpec, ref_cam: CamFile) -> ReferenceDepth:
        """The reference's depth and mask on the image grid, in the cam file's units."""

    @abc.abstractmethod
    def depth_bounds(self, spec: SampleSpec, ref_cam: CamFile) -> tuple[float, float]:
        """``(d_min, d_max)`` of the training plane sweep, in the cam file's units."""

    def unit_scale(self, spec: SampleSpec, ref_cam: CamFile) -> float:
        """A fixed factor bringing the scene to the layout's working units (1 unless overridden)."""
        return 1.0


#: How a view is brought to the training size: scaled to it, or a window cut at the stored resolution.
CROP_MODES = ("scaled", "native")


@dataclass
class SampleOptions:
    """How samples are built.

    ``num_views``: reference plus sources. ``height``/``width``: the training size (multiples
    of 64); ``None`` takes the stored size rounded down to 64. Views are scaled to cover that
    size and centre-cropped (``crop="scaled"``), or, with ``crop="native"``, a window of that
    size is cut from the views at their stored resolution, at one random place per sample when
    ``robust`` (the same fractional place in every view) and at the centre otherwise; views
    smaller than the window are scaled up to cover it. ``robust``: random sources among the
    pair line and a random scene scale in ``scale_range`` (else the first sources, scale 1).
    ``colour_jitter``: brightness and contrast factors drawn in ``[1 - j, 1 + j]`` per view,
    applied in random order. ``layout``: the network's stages (projections and depth targets
    per stage, ET-MVSNet's four by default); ``epipolar_labels`` on the first stage's grid.
    """

    num_views: int = 5
    height: int | None = None
    width: int | None = None
    robust: bool = True
    scale_range: tuple[float, float] = (0.8, 1.25)
    colour_jitter: float = 0.5
    epipolar_labels: bool = True
    seed: int = 0
    crop: str = "scaled"
    layout: InputLayout = ETMVSNET_LAYOUT

    def __post_init__(self) -> None:
        if self.crop not in CROP_MODES:
            raise InputError(f"--crop must be one of {', '.join(CROP_MODES)}, got {self.crop!r}")
        if self.num_views < 2:
            raise InputError(f"--views must be at least 2 (a reference and a source), got {self.num_views}")
        for name in ("height", "width"):
            value = getattr(self, name)
            if value is not None and (value < SIZE_BASE or value % SIZE_BASE):
                raise InputError(f"the training {name} must be a multiple of {SIZE_BASE}, got {value}")


def choose_sources(candidates: Sequence[int], count: int, rng: np.random.Generator | None) -> list[int]:
    """``count`` sources from ranked ``candidates``: random ones without repetition when ``rng``
    is given (robust training), else the first ones; padded by repeating the first."""
    candidates = list(candidates)
    if rng is not None and len(candidates) > count:
        picked = rng.choice(len(candidates), size=count, replace=False)
        chosen = [candidates[i] for i in picked]
    else:
        chosen = candidates[:count]
    return chosen + [candidates[0]] * (count - len(chosen))


def jitter_colour(image: np.ndarray, rng: np.random.Generator, amount: float) -> np.ndarray:
    """Brightness and contrast jitter of an (H, W, 3) float image in [0, 1].

    Brightness multiplies by ``b``; contrast blends with the mean grey level by ``c``
    (``c * x + (1 - c) * mean``); ``b, c`` uniform in ``[1 - amount, 1 + amount]``, applied in a
    random order, clipped to [0, 1] after each.
    """
    factors = rng.uniform(1.0 - amount, 1.0 + amount, 2)
    order = rng.permutation(2)
    for op in order:
        if op == 0:
            image = np.clip(image * factors[0], 0.0, 1.0)
        else:
            grey = float((image @ np.array([0.299, 0.587, 0.114], dtype=np.float32)).mean())
            image = np.clip(factors[1] * image + (1.0 - factors[1]) * grey, 0.0, 1.0)
    return image.astype(np.float32)


def training_size(height: int, width: int, options: SampleOptions) -> tuple[int, int]:
    """The (H, W) samples are brought to for a stored image of ``height x width``."""
    out_h = options.height or (height // SIZE_BASE) * SIZE_BASE
    out_w = options.width or (width // SIZE_BASE) * SIZE_BASE
    if out_h < SIZE_BASE or out_w < SIZE_BASE:
        raise InputError(f"images of {width} x {height} are smaller than the {SIZE_BASE} x {SIZE_BASE} minimum")
    return out_h, out_w


def fit_to_size(image: np.ndarray, intrinsic: np.ndarray, size: tuple[int, int], nearest: bool = False,
                native: bool = False, anchor: tuple[float, float] = (0.5, 0.5)) -> tuple[np.ndarray, np.ndarray]:
    """Bring ``image`` (H, W[, C]) to ``size`` (h, w) and adjust the (3, 3) ``intrinsic`` the
    same way: scaled to cover ``size`` (or, with ``native``, kept at its resolution when it
    already covers it), then cropped. ``anchor``: where the crop sits, as (top, left)
    fractions of the room left (0.5, 0.5: the centre). Bilinear, or nearest-neighbour with
    ``nearest``."""
    height, width = image.shape[:2]
    out_h, out_w = size
    if (height, width) != (out_h, out_w):
        scale = max(out_h / height, out_w / width)
        if native:
            scale = max(scale, 1.0)
        new_h, new_w = max(out_h, int(round(height * scale))), max(out_w, int(round(width * scale)))
        if (new_h, new_w) != (height, width):
            method = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
            image = cv2.resize(image, (new_w, new_h), interpolation=method)
            intrinsic = scale_intrinsic(intrinsic, new_w / width, new_h / height)
        top, left = round((new_h - out_h) * anchor[0]), round((new_w - out_w) * anchor[1])
        image = image[top : top + out_h, left : left + out_w]
        intrinsic = np.array(intrinsic, copy=True)
        intrinsic[0, 2] -= left
        intrinsic[1, 2] -= top
    return np.ascontiguousarray(image), intrinsic


def stage_targets(depth: np.ndarray, mask: np.ndarray,
                  scales: tuple[float, ...] = STAGE_SCALES) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per-stage targets (at ``scales``, ET-MVSNet's 1/8, 1/4, 1/2, 1 by default) of an (H, W)
    depth and mask, nearest-neighbour."""
    height, width = depth.shape
    depths, masks = [], []
    for scale in scales:
        size = (int(width * scale), int(height * scale))
        if scale == 1.0:
            depths.append(depth)
            masks.append(mask.astype(np.float32))
        else:
            depths.append(cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST))
            masks.append(cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_NEAREST))
    return depths, masks


def epipolar_labels(proj_stage1: np.ndarray, height: int, width: int) -> list[list[torch.Tensor]]:
    """Per source view ``[ref_labels, src_labels]`` (height, width) int64 for a (V, 2, 4, 4)
    stage-1 stack, exactly as the model would compute them inside ``forward``."""
    from etmvs_cli.model.etmvsnet import compute_epipolar_labels

    labels = compute_epipolar_labels(torch.from_numpy(proj_stage1[None]), height, width)
    return [[ref[0], src[0]] for ref, src in labels]


class MVSTrainingDataset(Dataset):
    """Samples of one :class:`Layout`, built by the shared core.

    An item key is an index, or ``(epoch, index)`` (what :class:`..sampler.EpochSampler`
    yields): the random choices of a sample depend only on ``(seed, epoch, index)``, so a run is
    reproducible whatever the number of loader workers and processes.

    An item is a dict: ``images`` (V, 3, H, W) float32; ``proj_matrices`` list of one (V, 2, 4, 4)
    per stage; ``depth_min``, ``depth_max`` () float32; ``depth``, ``mask`` lists of one (H_s, W_s)
    float32 per stage, stage 1 first; ``epipolar_labels`` (with ``options.epipolar_labels``) a
    list of V-1 ``[ref, src]`` int64 maps of the first stage's grid (H/8, W/8 for ET-MVSNet);
    ``scene`` str, ``view_ids`` (V,) int64.
    """

    def __init__(self, layout: Layout, options: SampleOptions, specs: list[SampleSpec] | None = None):
        self.layout = layout
        self.options = options
        self.specs = layout.specs() if specs is None else specs
        if not self.specs:
            raise InputError(f"the {layout.name} data set holds no sample (no reference view with a source view)")

    def __len__(self) -> int:
        return len(self.specs)

    def __getitem__(self, key: int | tuple[int, int]) -> dict:
        epoch, index = key if isinstance(key, tuple) else (0, key)
        return self.build(self.specs[index], np.random.default_rng([self.options.seed, epoch, index]))

    def build(self, spec: SampleSpec, rng: np.random.Generator) -> dict:
        """The sample of ``spec`` with the random choices drawn from ``rng``."""
        options = self.options
        robust = rng if options.robust else None
        view_ids = [spec.ref, *choose_sources(spec.sources, options.num_views - 1, robust)]
        ref_cam = self.layout.camera(spec, spec.ref)
        scale = self.layout.unit_scale(spec, ref_cam)
        if options.robust:
            scale *= float(rng.uniform(*options.scale_range))
        native = options.crop == "native"
        anchor = (float(rng.uniform()), float(rng.uniform())) if native and options.robust else (0.5, 0.5)
        images, extrinsics, intrinsics = [], [], []
        size = None
        for view in view_ids:
            image = self.layout.image(spec, view)
            cam = ref_cam if view == spec.ref and not images else self.layout.camera(spec, view)
            if size is None:
                size = training_size(*image.shape[:2], options)
            image, intrinsic = fit_to_size(image, cam.intrinsic.astype(np.float32), size, native=native,
                                           anchor=anchor)
            if options.colour_jitter > 0 and options.robust:
                image = jitter_colour(image, rng, options.colour_jitter)
            extrinsic = cam.extrinsic.astype(np.float32)
            extrinsic[:3, 3] *= np.float32(scale)
            images.append(image.transpose(2, 0, 1))
            extrinsics.append(extrinsic)
            intrinsics.append(intrinsic)
        truth = self.layout.reference_depth(spec, ref_cam)
        depth, _ = fit_to_size(truth.depth.astype(np.float32), ref_cam.intrinsic, size, nearest=True, native=native,
                               anchor=anchor)
        mask, _ = fit_to_size(truth.mask.astype(np.uint8), ref_cam.intrinsic, size, nearest=True, native=native,
                              anchor=anchor)
        depth = depth * np.float32(scale)
        mask = (mask > 0) & np.isfinite(depth) & (depth > 0)
        depth = np.where(mask, depth, 0.0).astype(np.float32)
        d_min, d_max = self.layout.depth_bounds(spec, ref_cam)
        projections = stage_projections(np.stack(extrinsics), np.stack(intrinsics), options.layout.stage_scales)
        depths, masks = stage_targets(depth, mask, options.layout.stage_scales)
        sample = {
            "images": torch.from_numpy(np.ascontiguousarray(np.stack(images))),
            "proj_matrices": [torch.from_numpy(p) for p in projections],
            "depth_min": torch.tensor(d_min * scale, dtype=torch.float32),
            "depth_max": torch.tensor(d_max * scale, dtype=torch.float32),
            "depth": [torch.from_numpy(np.ascontiguousarray(d)) for d in depths],
            "mask": [torch.from_numpy(np.ascontiguousarray(m)) for m in masks],
            "scene": spec.scene,
            "view_ids": torch.tensor(view_ids, dtype=torch.int64),
        }
        if options.epipolar_labels:
            first = options.layout.stage_scales[0]
            sample["epipolar_labels"] = epipolar_labels(projections[0], int(size[0] * first), int(size[1] * first))
        return sample


def specs_from_pairs(scene: str, pairs: Sequence[PairEntry], light: int | None = None) -> list[SampleSpec]:
    """A spec per ``pair.txt`` entry that has at least one source."""
    return [SampleSpec(scene, e.ref, tuple(e.sources), light) for e in pairs if e.sources]


def require_file(path: Path, what: str, layout: str) -> Path:
    """``path`` if it is a file, else :class:`InputError` saying which file the layout expects."""
    if not path.is_file():
        raise InputError(f"{layout} layout: expected {what} here, but it is missing", path)
    return path


def read_list_file(path: str | Path) -> list[str]:
    """Scene names from a list file, one a line (blank lines and ``#`` comments skipped)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such scene list file", path)
    names = [ln.split("#")[0].strip() for ln in path.read_text().splitlines()]
    return [n for n in names if n]


__all__ = [
    "Layout",
    "MVSTrainingDataset",
    "ReferenceDepth",
    "SampleOptions",
    "SampleSpec",
    "specs_from_pairs",
    "choose_sources",
    "fit_to_size",
    "jitter_colour",
    "read_list_file",
    "require_file",
    "stage_targets",
]
