"""The Tanks and Temples metric: precision, recall and F-score at the scene's threshold tau.

The steps and settings are the benchmark's Python toolbox's (``run.py``), so that the numbers are
its numbers:

1. Trajectory alignment: a similarity transform from the reconstruction's camera centres to the
   reference SfM's (mapped into the scan's frame by ``X_trans.txt``), by open3d's RANSAC on the
   camera-to-camera correspondences (6 points, 0.2 inlier distance, up to 100,000 iterations).
   The RANSAC is seeded, but with current open3d its threads race for the random numbers, so
   that a run can start from another sample, as the toolbox's own runs do. The ICP passes
   below stop after a few iterations (see 2.), so the result depends on that start where the
   cameras are noisy; ``alignment="refit"`` then fits all RANSAC inliers by least squares,
   which is repeatable and no longer the toolbox's number.
2. Three ICP passes (point to point, with scale) on cropped clouds: voxels of tau with a 80 tau
   threshold, voxels of tau / 2 with 20 tau, and at most 4 M points (every k-th) with 2 tau. Like
   the toolbox, which passes ``ICPConvergenceCriteria(1e-6, 20)``, a pass stops once the fitness
   changes by less than 1e-6 or after 30 iterations.
3. Both clouds cropped to the scene's volume and voxel-downsampled at tau / 2; the distance of
   each point to the nearest point of the other cloud; precision is the share of
   reconstruction points closer than tau to the scan, recall the share of scan points closer
   than tau to the reconstruction, and their harmonic mean the F-score. Curves: the same shares
   over distances 0 to 5 tau in steps of tau / 100.

What the toolbox computes and then does not use is left out (normals, error-coloured clouds
unless asked for), the scan's crops and downsamplings are made once rather than once per pass,
and the distances come from scipy's KD-tree, its queries balanced over all cores, with the
transforms and crops in row chunks on the same threads (:mod:`etmvs_cli.evaluation.rows`).

Cost: reading and cropping are linear in the points; each ICP pass and the distances are
O(n log n) in the (downsampled) points, so a scene costs about as much as its largest cloud.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from etmvs_cli.errors import EmptyResultError, InputError
from etmvs_cli.evaluation.neighbours import build_tree, nearest_distances, nearest_neighbours, spatial_order
from etmvs_cli.evaluation.rows import map_rows, select_rows, take_rows
from etmvs_cli.evaluation.tnt_data import SCENE_TAU, CropVolume, TNTSceneFiles, read_alignment, read_crop_volume
from etmvs_cli.geometry.alignment import umeyama
from etmvs_cli.io.trajectory import Trajectory, read_log, read_mapping_reference

#: Above this many cameras a log is taken to hold every video frame, sampled by the mapping file.
FULL_VIDEO_CAMERAS = 1600
ALIGNMENTS = ("toolbox", "refit")
#: Camera centres closer than this (scan units) to the reference's are inliers of the RANSAC.
RANSAC_INLIER_DISTANCE = 0.2
#: The third ICP pass takes every k-th cropped point so that at most this many remain.
UNIFORM_MAX_POINTS = 4_000_000


@dataclass
class TNTEvalOptions:
    """``tau``: threshold in metres (default: the scene's, for the training scenes); ``align``:
    register through the trajectory and ICP (off for clouds already in the scan's frame);
    ``alignment``: ``"toolbox"`` (the toolbox's RANSAC start) or ``"refit"`` (then a least-squares
    fit on its inliers, see :func:`trajectory_alignment`); ``seed``: of the RANSAC; ``workers``:
    threads of the KD-tree queries, transforms and crops (-1: all cores); ``plot_stretch``: the curves run to this many tau."""

    tau: float | None = None
    align: bool = True
    alignment: str = "toolbox"
    seed: int = 0
    workers: int = -1
    plot_stretch: int = 5

    def validate(self) -> None:
        if self.alignment not in ALIGNMENTS:
            raise InputError(f"--alignment must be one of {', '.join(ALIGNMENTS)}, got {self.alignment!r}")

    def scene_tau(self, scene: str) -> float:
        if self.tau is not None:
            if not (np.isfinite(self.tau) and self.tau > 0):
                raise InputError(f"--tau must be a positive number of metres, got {self.tau}")
            return float(self.tau)
        if scene not in SCENE_TAU:
            raise InputError(f"scene {scene!r} has no known threshold (the training scenes are "
                             f"{', '.join(SCENE_TAU)}); give --tau")
        return SCENE_TAU[scene]


@dataclass
class TNTResult:
    """The metric of one scene. ``curve_distances`` (B,) are the bins' upper edges;
    ``precision_curve``, ``recall_curve`` (B,) the shares of points closer than each."""

    scene: str
    tau: float
    precision: float
    recall: float
    fscore: float
    transformation: np.ndarray
    num_reconstruction: int
    num_ground_truth: int
    curve_distances: np.ndarray
    precision_curve: np.ndarray
    recall_curve: np.ndarray
    registration: list[dict] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    reconstruction_points: np.ndarray | None = None
    reconstruction_distances: np.ndarray | None = None
    ground_truth_points: np.ndarray | None = None
    ground_truth_distances: np.ndarray | None = None

    def as_dict(self) -> dict:
        return {
            "scene": self.scene, "tau": self.tau, "precision": self.precision, "recall": self.recall,
            "fscore": self.fscore, "transformation": self.transformation.tolist(),
            "points": {"reconstruction": self.num_reconstruction, "ground_truth": self.num_ground_truth},
            "registration": self.registration,
            "curves": {"distance": self.curve_distances.tolist(), "precision": self.precision_curve.tolist(),
                       "recall": self.recall_curve.tolist()},
            "seconds": self.seconds,
        }


# --- point-cloud steps --------------------------------------------------------------------------


def _cloud(points: np.ndarray):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def transform_points(points: np.ndarray, matrix: np.ndarray, workers: int = -1) -> np.ndarray:
    """``points`` (N, 3) under the 4 x 4 ``matrix`` (a similarity: no projective row) -> (N, 3),
    in row chunks on ``workers`` threads.

    Summed column by column, in open3d's order, so that the points are bit for bit those of
    ``PointCloud.transform``: points on a voxel's or the crop's boundary fall on the same side.
    """
    out = np.empty((len(points), 3))

    def transform(rows: slice) -> None:
        chunk, moved = points[rows], out[rows]
        np.multiply(chunk[:, 0:1], matrix[:3, 0], out=moved)
        for axis in (1, 2):
            moved += chunk[:, axis:axis + 1] * matrix[:3, axis]
        moved += matrix[:3, 3]

    map_rows(transform, len(points), workers)
    return out


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """The centroid of the points in each voxel of edge ``voxel_size`` (open3d's, grid at the minimum
    corner less half a voxel) -> (M, 3)."""
    if len(points) == 0:
        return points
    return np.asarray(_cloud(points).voxel_down_sample(voxel_size).points)


def uniform_downsample(points: np.ndarray, max_points: int = UNIFORM_MAX_POINTS) -> np.ndarray:
    """Every k-th point (k the rounded ratio) where there are more than ``max_points``; a copy, not a
    view, so that the whole cloud can be let go."""
    if len(points) <= max_points:
        return points
    return points[:: int(round(len(points) / float(max_points)))].copy()


def _crop(points: np.ndarray, volume: CropVolume, what: str, workers: int = -1) -> np.ndarray:
    cropped = select_rows(points, volume.contains, workers)
    if len(cropped) == 0:
        raise EmptyResultError(f"no point of the {what} lies inside the scene's crop volume"
                               + (" (is the reconstruction aligned? try without --no-align)"
                                  if what == "reconstruction" else ""))
    return cropped


# --- alignment ----------------------------------------------------------------------------------


def trajectory_alignment(
    trajectory: Trajectory, reference: Trajectory, reference_to_scan: np.ndarray,
    mapping: Callable[[], np.ndarray], seed: int = 0, log_path: Path | None = None, refit: bool = False,
) -> np.ndarray:
    """The 4 x 4 similarity taking the reconstruction's frame to the scan's, from camera centres.

    The toolbox's open3d RANSAC (6 pairs, 0.2 inlier distance); with ``refit``, then a
    least-squares similarity on all its inliers, which does not depend on the pairs the RANSAC
    happened to draw.

    A trajectory of more than :data:`FULL_VIDEO_CAMERAS` cameras holds every video frame and is
    sampled by ``mapping()`` (0-based frame numbers); it must then match ``reference`` camera
    for camera.
    """
    import open3d as o3d
    from open3d.pipelines import registration

    centers = trajectory.centers
    if len(trajectory) > FULL_VIDEO_CAMERAS:
        frames = mapping()
        if frames.max(initial=-1) >= len(trajectory):
            raise InputError(f"the mapping reference samples frame {frames.max() + 1}, but the trajectory "
                             f"has {len(trajectory)} cameras", log_path)
        centers = centers[frames]
    if len(centers) != len(reference):
        raise InputError(f"the trajectory has {len(centers)} cameras, the scene's reference trajectory "
                         f"{len(reference)}: give one camera per image of the benchmark's image set, in "
                         "name order (identity for images without a pose)", log_path)
    reference_centers = transform_points(reference.centers, reference_to_scan)
    pairs = np.repeat(np.arange(len(centers), dtype=np.int32)[:, None], 2, axis=1)
    o3d.utility.random.seed(seed)
    result = registration.registration_ransac_based_on_correspondence(
        _cloud(centers), _cloud(reference_centers), o3d.utility.Vector2iVector(pairs), RANSAC_INLIER_DISTANCE,
        registration.TransformationEstimationPointToPoint(True), 6, [],
        registration.RANSACConvergenceCriteria(100_000, 0.999))
    matrix = np.asarray(result.transformation)
    if not refit:
        return matrix
    inliers = np.linalg.norm(transform_points(centers, matrix) - reference_centers, axis=1) < RANSAC_INLIER_DISTANCE
    if inliers.sum() < 3:
        raise EmptyResultError(f"the trajectory cannot be aligned: fewer than 3 cameras lie within "
                               f"{RANSAC_INLIER_DISTANCE} of the reference's")
    model = umeyama(centers[inliers], reference_centers[inliers])
    matrix = np.identity(4)
    matrix[:3, :3] = model.scale * model.rotation
    matrix[:3, 3] = model.translation
    return matrix


def icp_pass(
    source: np.ndarray, target: np.ndarray, threshold: float, workers: int = -1, max_iterations: int = 30,
    relative_fitness: float = 1e-6, relative_rmse: float = 20.0, leafsize: int = 32,
) -> tuple[np.ndarray, dict]:
    """Point-to-point ICP with scale from ``source`` (N, 3) onto ``target`` (M, 3): the 4 x 4 correction
    and ``{"fitness", "rmse", "iterations"}``.

    open3d's ``registration_icp`` step for step (each source point paired with its nearest
    target point closer than ``threshold``; an Umeyama similarity on the pairs; stop once both
    fitness and RMSE change by less than their tolerances), with the toolbox's criteria, and
    the same transformation to about 1e-14; on scipy's KD-tree with NumPy around it, a quarter
    to a third of open3d's CPU time per pass (600 k points on two cores).
    """
    tree = build_tree(target, leafsize=leafsize, balanced=leafsize > 32)
    # a similarity keeps neighbours neighbours: the source's spatial order serves every iteration
    order = spatial_order(source, max(threshold / 8, 1e-9))

    def pairs(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        distances, indices = nearest_neighbours(points, tree, threshold, workers, order=order)
        found = np.flatnonzero(indices < tree.n)
        fitness = len(found) / len(points)
        rmse = float(np.sqrt(np.mean(distances[found] ** 2))) if len(found) else 0.0
        return found, indices[found], fitness, rmse

    transformation = np.identity(4)
    moved = source
    found, matched, fitness, rmse = pairs(moved)
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        if len(found) < 3:
            break
        model = umeyama(take_rows(moved, found, workers), take_rows(target, matched, workers))
        update = np.identity(4)
        update[:3, :3] = model.scale * model.rotation
        update[:3, 3] = model.translation
        transformation = update @ transformation
        moved = transform_points(moved, update, workers)
        previous = (fitness, rmse)
        found, matched, fitness, rmse = pairs(moved)
        if abs(previous[0] - fitness) < relative_fitness and abs(previous[1] - rmse) < relative_rmse:
            break
    return transformation, {"fitness": fitness, "rmse": rmse, "iterations": iterations}


def refine_alignment(
    source: np.ndarray, scan_passes: list[np.ndarray], initial: np.ndarray, volume: CropVolume, tau: float,
    workers: int = -1, on_stage: Callable[[str], None] = lambda stage: None,
) -> tuple[np.ndarray, list[dict]]:
    """The toolbox's three ICP passes; ``scan_passes`` holds the scan's cropped cloud of each pass
    (voxels of tau, voxels of tau / 2, uniform). Returns the transform and a record per pass."""
    # at 80 and 20 tau, outliers far from the scan are paired too: their searches visit far fewer
    # boxes of a balanced tree with large leaves (a third of the time on a scene with 3 % of them)
    passes = [("voxel", tau, 80 * tau, 128), ("voxel", tau / 2, 20 * tau, 128), ("uniform", None, 2 * tau, 32)]
    transformation, records = initial, []
    for number, ((kind, voxel, threshold, leafsize), target) in enumerate(zip(passes, scan_passes), start=1):
        on_stage(f"ICP pass {number} of 3")
        moved = _crop(transform_points(source, transformation, workers), volume, "reconstruction", workers)
        moved = voxel_downsample(moved, voxel) if kind == "voxel" else uniform_downsample(moved)
        correction, record = icp_pass(moved, target, threshold, workers, leafsize=leafsize)
        transformation = correction @ transformation
        records.append({"pass": number, "downsampling": kind, "voxel": voxel, "threshold": threshold, **record})
    return transformation, records


# --- the metric ---------------------------------------------------------------------------------


def precision_recall(
    reconstruction_distances: np.ndarray, ground_truth_distances: np.ndarray, tau: float, plot_stretch: int = 5,
) -> tuple[float, float, float, np.ndarray, np.ndarray, np.ndarray]:
    """P, R, F at ``tau`` and the curves: bin edges (B,) and cumulative shares (B,) of both sides."""
    precision = float(np.count_nonzero(reconstruction_distances < tau)) / len(reconstruction_distances)
    recall = float(np.count_nonzero(ground_truth_distances < tau)) / len(ground_truth_distances)
    fscore = 2 * recall * precision / (recall + precision) if recall + precision > 0 else 0.0
    bins = np.arange(0, tau * plot_stretch, tau / 100)
    curves = [np.cumsum(np.histogram(d, bins)[0]).astype(float) / len(d)
              for d in (reconstruction_distances, ground_truth_distances)]
    return precision, recall, fscore, bins[1:], curves[0], curves[1]


def read_cloud(path: str | Path, what: str) -> np.ndarray:
    from etmvs_cli.io.ply import read_ply

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} not found", path)
    points = read_ply(path)["points"]
    if len(points) == 0:
        raise InputError(f"{what} has no point", path)
    if not np.isfinite(points).all():
        points = points[np.isfinite(points).all(axis=1)]
    return points


def _read_clouds(
    reconstruction: str | Path, ground_truth: Path, volume: CropVolume, workers: int = -1,
) -> tuple[np.ndarray, np.ndarray]:
    """The reconstruction (N, 3) and the scan cropped to ``volume`` (M, 3), read side by side
    (reading and parsing release the GIL); an error of the reconstruction's comes first."""
    with ThreadPoolExecutor(max_workers=1) as pool:
        scan = pool.submit(lambda: _crop(read_cloud(ground_truth, "ground-truth scan"), volume,
                                         "ground-truth scan", workers))
        return read_cloud(reconstruction, "reconstruction"), scan.result()


def default_log_path(reconstruction: str | Path) -> Path:
    """Where ``etmvs eval-tnt`` looks for the trajectory: ``RECON.log``, else ``cameras.log`` beside it."""
    reconstruction = Path(reconstruction)
    same_stem = reconstruction.with_suffix(".log")
    return same_stem if same_stem.is_file() else reconstruction.parent / "cameras.log"


def evaluate_tnt(
    reconstruction: str | Path,
    scene_dir: str | Path,
    log_path: str | Path | None = None,
    options: TNTEvalOptions | None = None,
    keep_distances: bool = False,
    on_stage: Callable[[str], None] = lambda stage: None,
) -> TNTResult:
    """Evaluate the cloud ``reconstruction`` (PLY) against the Tanks and Temples scene in ``scene_dir``.

    ``log_path``: its camera trajectory (default :func:`default_log_path`), unused without
    alignment. ``keep_distances`` keeps the evaluated points and their distances in the result.
    """
    options = options or TNTEvalOptions()
    options.validate()
    files = TNTSceneFiles.locate(scene_dir)
    tau = options.scene_tau(files.name)
    files.check_exist(options.align)
    seconds: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        seconds[name] = round(now - clock, 3)
        clock = now

    volume = read_crop_volume(files.crop)
    if options.align:
        log_path = Path(log_path) if log_path is not None else default_log_path(reconstruction)
        trajectory, reference = read_log(log_path), read_log(files.reference_log)
        reference_to_scan = read_alignment(files.alignment)
    on_stage("reading clouds")
    source, scan = _read_clouds(reconstruction, files.ground_truth, volume, options.workers)
    lap("read")
    on_stage("downsampling the scan")
    scan_half_voxel = voxel_downsample(scan, tau / 2)
    scan_passes = [voxel_downsample(scan, tau), scan_half_voxel, uniform_downsample(scan)] if options.align else []
    del scan  # the passes hold what they need of it
    lap("scan_downsampling")
    transformation, records = np.identity(4), []
    if options.align:
        on_stage("trajectory alignment")
        transformation = trajectory_alignment(trajectory, reference, reference_to_scan,
                                              lambda: read_mapping_reference(files.mapping), options.seed, log_path,
                                              refit=options.alignment == "refit")
        transformation, records = refine_alignment(source, scan_passes, transformation, volume, tau,
                                                   options.workers, on_stage)
        lap("alignment")
    del scan_passes
    on_stage("cropping and downsampling")
    evaluated = voxel_downsample(_crop(transform_points(source, transformation, options.workers), volume,
                                       "reconstruction", options.workers), tau / 2)
    del source
    lap("reconstruction_downsampling")
    on_stage("distances")
    reach = options.plot_stretch * tau
    to_scan = nearest_distances(evaluated, build_tree(scan_half_voxel, leafsize=32), reach, options.workers,
                                order_cell=10 * tau)
    to_reconstruction = nearest_distances(scan_half_voxel, build_tree(evaluated, leafsize=32), reach,
                                          options.workers, order_cell=10 * tau)
    lap("distances")
    precision, recall, fscore, edges, precision_curve, recall_curve = precision_recall(
        to_scan, to_reconstruction, tau, options.plot_stretch)
    seconds["total"] = round(sum(seconds.values()), 3)
    result = TNTResult(files.name, tau, precision, recall, fscore, transformation, len(evaluated),
                       len(scan_half_voxel), edges, precision_curve, recall_curve, records, seconds)
    if keep_distances:
        result.reconstruction_points, result.reconstruction_distances = evaluated, to_scan
        result.ground_truth_points, result.ground_truth_distances = scan_half_voxel, to_reconstruction
    return result
