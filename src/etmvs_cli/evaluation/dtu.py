"""The DTU point-cloud metric, equal to the benchmark's MATLAB scripts.

``BaseEvalMain_web.m`` / ``PointCompareMain.m`` / ``MaxDistCP.m`` / ``reducePts_haa.m`` /
``ComputeStat_web.m``, step by step (all lengths in mm):

1. thin the prediction: random visiting order, each kept point removes the others within 0.2;
2. nearest distances prediction -> stl and stl -> thinned prediction, for points inside the grid
   of 60 mm cells that starts at ``BB[0]`` (``floor((BB[1] - BB[0]) / 60) + 1`` half-open cells
   per axis); a point outside the grid gets 60. MATLAB searches each cell's points among the
   targets in the cell grown by 60 on every side, which is the exact nearest distance whenever
   that is below 60; so one KD-tree over all targets gives the same numbers. Only distances
   below 20 count (step 3), so the search stops at 20: farther and outside the grid are ``inf``;
3. accuracy: mean distance of the thinned predicted points whose voxel
   ``round((p - BB[0]) / Res + 1)`` (1-based, halves away from zero) is set in ObsMask and whose
   distance is below 20; completeness: mean distance of the stl points above the ground plane
   (``P . (x, y, z, 1) > 0``) whose distance is below 20; overall: their mean.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from etmvs_cli.evaluation.dtu_data import (
    DTU_EVALUATION_SCANS,
    PREDICTION_PATTERN,
    DTUGroundTruth,
    DTUScanFiles,
    load_ground_truth,
    prediction_files,
    read_cloud,
)
from etmvs_cli.evaluation.neighbours import build_tree, nearest_distances
from etmvs_cli.evaluation.thinning import random_order, thin_points
from etmvs_cli.evaluation.visualize import write_error_clouds


@dataclass(frozen=True)
class DTUEvalOptions:
    """The benchmark's constants (defaults: the MATLAB scripts') and how to compute."""

    seed: int = 0  #: seeds the thinning order; scan s uses the generator seeded with (seed, s)
    thin_radius: float = 0.2  #: ``dst`` of BaseEvalMain_web.m
    cell_size: float = 60.0  #: ``MaxDist`` of PointCompareMain.m: the edge of MaxDistCP's cells
    outlier_distance: float = 20.0  #: ``MaxDist`` of ComputeStat_web.m: distances below it count
    workers: int = -1  #: KD-tree query threads (-1: all cores)

    def __post_init__(self):
        if not 0 < self.outlier_distance <= self.cell_size:
            # beyond the cell size MATLAB's cell search is no longer an exact nearest search
            raise ValueError("the outlier distance must be positive and at most the cell size")


@dataclass
class ScanMetrics:
    """One scan's result: distances in mm, point counts at each step."""

    scan: int
    accuracy: float
    completeness: float
    overall: float
    median_accuracy: float
    median_completeness: float
    num_points: int  #: predicted points as read
    num_thinned: int  #: after the 0.2 mm thinning
    num_in_mask: int  #: thinned points in the observation mask
    num_accuracy: int  #: ... and closer than the outlier distance: the accuracy's points
    num_stl: int
    num_above_plane: int
    num_completeness: int  #: stl points above the plane closer than the outlier distance
    seconds: float  #: time of the thinning and the distances (reading the files not included)

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class ScanEvaluation:
    """A scan's metrics with the per-point distances behind them (for error-coloured clouds)."""

    metrics: ScanMetrics
    pred_points: np.ndarray  #: (N, 3) thinned prediction
    pred_distances: np.ndarray  #: (N,) to the stl; inf from the outlier distance on
    pred_counted: np.ndarray  #: (N,) bool: in the observation mask
    stl_points: np.ndarray  #: (M, 3)
    stl_distances: np.ndarray  #: (M,) to the thinned prediction; inf from the outlier distance on
    stl_counted: np.ndarray  #: (M,) bool: above the ground plane


@dataclass
class DTUResult:
    """Per-scan metrics and their mean over the scans (the number papers report)."""

    scans: list[ScanMetrics]
    options: DTUEvalOptions = field(default_factory=DTUEvalOptions)

    @property
    def mean(self) -> dict[str, float]:
        means = {
            key: float(np.mean([getattr(m, key) for m in self.scans]))
            for key in ("accuracy", "completeness", "overall")
        }
        return {**means, "num_scans": len(self.scans)}

    def as_dict(self) -> dict:
        """``{"scans": {"1": {...}}, "mean": {...}, "settings": {...}}`` (NaN where no point counted)."""
        return {
            "scans": {str(m.scan): m.as_dict() for m in self.scans},
            "mean": self.mean,
            "settings": asdict(self.options),
        }


def matlab_round(values: np.ndarray) -> np.ndarray:
    """MATLAB's ``round``: to the nearest integer, halves away from zero (float64 in and out)."""
    whole = np.trunc(values)
    return whole + np.sign(values) * (np.abs(values - whole) >= 0.5)


def in_cell_grid(points: np.ndarray, bounding_box: np.ndarray, cell: float) -> np.ndarray:
    """Mask (N,): does each of ``points`` (N, 3) fall in one of MaxDistCP.m's cells?

    Cell ``k`` of an axis is ``[BB[0] + k * cell, BB[0] + k * cell + cell)``, computed as MATLAB
    does, for ``k = 0 .. floor((BB[1] - BB[0]) / cell)``.
    """
    inside = np.ones(len(points), dtype=bool)
    for axis in range(3):
        origin = bounding_box[0, axis]
        last = math.floor((bounding_box[1, axis] - origin) / cell)
        if last < 0:
            return np.zeros(len(points), dtype=bool)
        coord = points[:, axis]
        guess = np.floor((coord - origin) / cell)
        hit = np.zeros(len(points), dtype=bool)
        for step in (-1.0, 0.0, 1.0):  # the exact bounds decide, floor() only guesses the cell
            low = origin + np.clip(guess + step, 0, last) * cell
            hit |= (coord >= low) & (coord < low + cell)
        inside &= hit
    return inside


def in_observation_mask(
    points: np.ndarray, obs_mask: np.ndarray, bounding_box: np.ndarray, resolution: float
) -> np.ndarray:
    """Mask (N,): is the voxel ``round((p - BB[0]) / Res + 1)`` of each point set in ObsMask?"""
    voxel = matlab_round((points - bounding_box[0]) / resolution + 1.0)  # 1-based, as in MATLAB
    valid = np.all((voxel > 0) & (voxel <= np.array(obs_mask.shape)), axis=1)
    index = voxel[valid].astype(np.int64) - 1
    counted = np.zeros(len(points), dtype=bool)
    counted[valid] = obs_mask[index[:, 0], index[:, 1], index[:, 2]]
    return counted


def above_plane(points: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """Mask (N,): ``P . (x, y, z, 1) > 0`` for each of ``points`` (N, 3)."""
    return points @ plane[:3] + plane[3] > 0


def grid_distances(
    queries: np.ndarray,
    targets: np.ndarray,
    bounding_box: np.ndarray,
    cell_size: float,
    search_radius: float,
    workers: int = -1,
) -> np.ndarray:
    """MaxDistCP.m, searched up to ``search_radius`` (at most ``cell_size``): distance (N,) from
    each query (N, 3) to its nearest target (M, 3), for queries inside the cell grid and nearer
    than ``search_radius``; ``inf`` for the others (MATLAB: the cell-search distance or 60)."""
    distances = np.full(len(queries), np.inf)
    inside = np.flatnonzero(in_cell_grid(queries, bounding_box, cell_size))
    distances[inside] = nearest_distances(queries[inside], build_tree(targets, leafsize=64), search_radius, workers)
    return distances


def _mean_below(distances: np.ndarray, limit: float) -> tuple[float, float, int]:
    """(mean, median, count) of the distances below ``limit``; NaN, NaN, 0 if none."""
    used = distances[distances < limit]
    if len(used) == 0:
        return math.nan, math.nan, 0
    return float(np.mean(used)), float(np.median(used)), len(used)


def evaluate_scan(
    scan: int,
    pred_points: np.ndarray,
    truth: DTUGroundTruth,
    options: DTUEvalOptions = DTUEvalOptions(),
    on_stage: Callable[[str], None] | None = None,
) -> ScanEvaluation:
    """The DTU metric of one predicted cloud ``pred_points`` (N, 3) mm against ``truth``."""
    started = time.perf_counter()
    stage = on_stage or (lambda name: None)
    stage("thinning")
    order = random_order(len(pred_points), (options.seed, scan))
    thinned = pred_points[thin_points(pred_points, options.thin_radius, order, options.workers)]
    stage("distances")
    bb = truth.bounding_box
    search = (bb, options.cell_size, options.outlier_distance, options.workers)
    pred_distances = grid_distances(thinned, truth.stl_points, *search)
    stl_distances = grid_distances(truth.stl_points, thinned, *search)
    pred_counted = in_observation_mask(thinned, truth.obs_mask, bb, truth.resolution)
    stl_counted = above_plane(truth.stl_points, truth.plane)
    accuracy, median_accuracy, num_accuracy = _mean_below(pred_distances[pred_counted], options.outlier_distance)
    completeness, median_completeness, num_completeness = _mean_below(
        stl_distances[stl_counted], options.outlier_distance
    )
    metrics = ScanMetrics(
        scan=scan,
        accuracy=accuracy,
        completeness=completeness,
        overall=(accuracy + completeness) / 2,
        median_accuracy=median_accuracy,
        median_completeness=median_completeness,
        num_points=len(pred_points),
        num_thinned=len(thinned),
        num_in_mask=int(pred_counted.sum()),
        num_accuracy=num_accuracy,
        num_stl=len(truth.stl_points),
        num_above_plane=int(stl_counted.sum()),
        num_completeness=num_completeness,
        seconds=time.perf_counter() - started,
    )
    return ScanEvaluation(metrics, thinned, pred_distances, pred_counted, truth.stl_points, stl_distances, stl_counted)


def evaluate_dtu(
    pred: str | Path,
    dtu_dir: str | Path,
    scans: list[int] | None = None,
    options: DTUEvalOptions = DTUEvalOptions(),
    pattern: str = PREDICTION_PATTERN,
    vis_dir: str | Path | None = None,
    on_progress: Callable[[int, str], None] | None = None,
) -> DTUResult:
    """Evaluate the predicted clouds of ``scans`` (default: the 22 evaluation scans).

    Every input file is checked before the first scan starts; scans are evaluated one after
    the other, so memory does not grow with their number. ``vis_dir`` receives the
    error-coloured clouds; ``on_progress(scan, stage)`` reports each step.
    """
    scans = list(DTU_EVALUATION_SCANS if scans is None else scans)
    predictions = prediction_files(pred, scans, pattern)
    truth_files = {scan: DTUScanFiles.locate(dtu_dir, scan) for scan in scans}
    for files in truth_files.values():
        files.check_exist()
    report = on_progress or (lambda scan, stage: None)
    results = []
    for scan in scans:
        report(scan, "loading")
        truth = load_ground_truth(truth_files[scan])
        pred_points = read_cloud(predictions[scan])
        evaluation = evaluate_scan(scan, pred_points, truth, options, lambda stage: report(scan, stage))
        if vis_dir is not None:
            report(scan, "writing clouds")
            write_error_clouds(vis_dir, evaluation)
        results.append(evaluation.metrics)
        report(scan, "done")
        del truth, pred_points, evaluation
    return DTUResult(results, options)
