"""Per-view diagnostics a user can act on: flat probability volumes, doubtful depth ranges, views
that fusion nearly empties.

The plane sweep's first stage spans the whole depth range of a view with a few hypotheses. Where
the poses or the range are wrong, no hypothesis matches and its probability volume is nearly
flat: the most probable hypothesis gets little more than the uniform share ``1 / D``. The share
of such pixels is measured on the first stage's probability (a (D, h/8, w/8) tensor the network
computes anyway), so the depth maps themselves are untouched. Each view's diagnosis is kept in
``OUT/diagnostics/%08d.json`` beside its depth map, so that a resumed run still reports it.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from etmvs_cli.checks import check_map_values
from etmvs_cli.io.atomic import write_text_atomic

if TYPE_CHECKING:
    from torch import Tensor

log = logging.getLogger(__name__)

#: A pixel's probability volume is "flat" when its most probable hypothesis has less than this
#: multiple of the uniform share 1 / D. (On the dino fixture with its own weights: 6 % of the
#: pixels with the right cameras, 19 % with swapped source poses, 65 % with a wrong range.)
FLAT_PEAK_FACTOR = 2.5
#: A view is reported when more than this share of its pixels is flat.
FLAT_VIEW_SHARE = 0.5
#: Fusion explains the views that keep less than this share of their pixels.
LOW_KEEP_SHARE = 0.03
#: A sweep range is doubtful when more than this share of the sparse points a view sees lies outside it.
OUTSIDE_POINTS_SHARE = 0.1


def flat_share(probability: Tensor) -> float:
    """Share of pixels whose probability volume is flat; ``probability`` (D, h, w) or (1, D, h, w)."""
    probability = probability.reshape(-1, *probability.shape[-2:])
    peak = probability.max(0)[0]
    return float((peak < FLAT_PEAK_FACTOR / probability.shape[0]).float().mean())


@dataclass
class ViewDiagnosis:
    """``flat``: share of pixels with a flat first-stage probability volume; ``depth_min``,
    ``depth_max``: the sweep range; ``valid``: share of pixels with a finite positive depth."""

    view: int
    flat: float
    depth_min: float
    depth_max: float
    valid: float

    @property
    def is_flat(self) -> bool:
        return self.flat > FLAT_VIEW_SHARE


def diagnosis_path(out_dir: str | Path, view: int) -> Path:
    return Path(out_dir) / "diagnostics" / f"{view:08d}.json"


def diagnose_view(out_dir: str | Path, view: int, depth: np.ndarray, confidence: np.ndarray, flat: float,
                  depth_min: float, depth_max: float, cam_path: str | Path) -> ViewDiagnosis:
    """Check one view's network output (``depth``, ``confidence`` (H, W)), warn when its volume is
    flat, and keep the diagnosis beside the depth map.

    Raises :class:`~etmvs_cli.errors.InputError` naming ``cam_path`` when the depth map holds no
    finite value, before anything of the view is written.
    """
    check_map_values(depth, confidence, cam_path)
    diagnosis = ViewDiagnosis(view=view, flat=round(flat, 4), depth_min=depth_min, depth_max=depth_max,
                              valid=round(float((np.isfinite(depth) & (depth > 0)).mean()), 4))
    if diagnosis.is_flat:
        log.warning("view %d: the probability volume is nearly flat on %.0f%% of the image; the depth range "
                    "%g .. %g of %s or the poses are likely wrong", view, 100 * flat, depth_min, depth_max, cam_path)
    write_text_atomic(diagnosis_path(out_dir, view), json.dumps(asdict(diagnosis)) + "\n")
    return diagnosis


def read_diagnoses(out_dir: str | Path, views: Sequence[int] | None = None) -> list[ViewDiagnosis]:
    """The diagnoses kept in ``out_dir`` (of ``views`` when given); unreadable ones are skipped."""
    folder = Path(out_dir) / "diagnostics"
    paths = sorted(folder.glob("*.json")) if views is None else [diagnosis_path(out_dir, v) for v in views]
    diagnoses = []
    for path in paths:
        try:
            diagnoses.append(ViewDiagnosis(**json.loads(path.read_text())))
        except (OSError, ValueError, TypeError):
            continue
    return diagnoses


def flat_views(out_dir: str | Path, views: Sequence[int] | None = None) -> dict[int, float]:
    """View id -> flat share, for the views of ``out_dir`` whose probability volume is flat."""
    return {d.view: d.flat for d in read_diagnoses(out_dir, views) if d.is_flat}


def describe_flat_views(flat: dict[int, float], limit: int = 8) -> str:
    """One line listing flat views, e.g. ``2 view(s) with a nearly flat probability volume: 3 (72%), 5 (60%)``."""
    items = ", ".join(f"{v} ({100 * s:.0f}%)" for v, s in list(flat.items())[:limit])
    more = " ..." if len(flat) > limit else ""
    return (f"{len(flat)} view(s) with a nearly flat probability volume: {items}{more}; check their depth "
            "ranges (cams/) and poses")


# --- depth ranges ---------------------------------------------------------------------------


def depth_range_notes(model, options, report) -> list[str]:
    """What to tell about the depth ranges a scene got from :func:`etmvs_cli.poses.scene_writer.write_scene`.

    ``model`` the :class:`~etmvs_cli.poses.model.SparseModel`, ``options`` the
    :class:`~etmvs_cli.poses.scene_writer.SceneOptions`, ``report`` the :class:`SceneReport`. Says how the
    ranges were chosen, which views' ranges were clamped (the near end at half the nearest point),
    and which look wrong (many of the view's own sparse points outside the range).
    """
    from etmvs_cli.geometry.view_selection import point_depths

    index = {name: i for i, name in enumerate(model.names)}
    if options.depth_range is not None:
        how = "given by --depth-range"
    elif options.bbox is not None:
        how = "from the corners of --bbox"
    elif model.depth_ranges is not None:
        how = "from the imported cameras"
    else:
        how = "from the sparse points each view sees (1st to 99th percentile, widened by half the extent)"
    clamped, doubtful = [], []
    for view, (d_min, d_max) in report.depth_ranges.items():
        i = index[report.views[view]]
        depths = point_depths(model.extrinsics[i], model.points[model.observations[i]]) if len(model.points) else []
        depths = np.asarray(depths, dtype=np.float64)
        depths = depths[np.isfinite(depths) & (depths > 0)]
        if how.startswith("from the sparse") and len(depths) and np.isclose(d_min, np.percentile(depths, 1) / 2):
            clamped.append(view)
        if len(depths) >= 10:
            outside = float(((depths < d_min) | (depths > d_max)).mean())
            if outside > OUTSIDE_POINTS_SHARE:
                doubtful.append((view, outside, d_min, d_max))
    notes = []
    if clamped:
        shown = ", ".join(map(str, clamped[:12])) + (" ..." if len(clamped) > 12 else "")
        notes.append(f"views: the near end of the depth range was clamped at half the nearest point's depth for "
                     f"{len(clamped)} view(s) ({shown}); ranges were chosen {how}; --depth-range or --bbox sets "
                     "them by hand")
    for view, outside, d_min, d_max in doubtful[:8]:
        notes.append(f"views: the depth range {d_min:.4g} .. {d_max:.4g} of view {view} ({how}) leaves "
                     f"{100 * outside:.0f}% of the sparse points it sees outside; check --depth-range / --bbox")
    if len(doubtful) > 8:
        notes.append(f"views: {len(doubtful) - 8} more view(s) have doubtful depth ranges")
    return notes


# --- fusion ---------------------------------------------------------------------------------


def low_keep_notes(views: Sequence, conf: float, method: str, limit: int = 8) -> list[str]:
    """One line for each fused view (:class:`~etmvs_cli.fusion.ViewStats`) that kept under
    ``LOW_KEEP_SHARE`` of its pixels, saying which test removed what."""
    low = [v for v in views if v.final < LOW_KEEP_SHARE]
    notes = []
    for stats in low[:limit]:
        removed_photo = 1.0 - stats.photometric
        removed_geo = 1.0 - stats.geometric
        notes.append(f"fusion: view {stats.view} keeps {100 * stats.final:.1f}% of its pixels: the photometric test "
                     f"(confidence > {conf:g}, or no positive depth) removed {100 * removed_photo:.0f}%, the "
                     f"geometric test ({method}, {stats.sources} sources) {100 * removed_geo:.0f}% of the rest")
    if len(low) > limit:
        notes.append(f"fusion: {len(low) - limit} more view(s) keep under {100 * LOW_KEEP_SHARE:g}% of their pixels")
    return notes

