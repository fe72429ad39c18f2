"""The DTU MVS benchmark's evaluation files ("SampleSet/MVS Data") and the clouds to evaluate.

Layout read (``DTU_DIR`` is the ``MVS Data`` folder)::

    DTU_DIR/Points/stl/stl001_total.ply      reference points of scan 1 (mm)
    DTU_DIR/ObsMask/ObsMask1_10.mat          ObsMask (X, Y, Z logical), BB (2, 3), Res
    DTU_DIR/ObsMask/Plane1.mat               P (4,): the ground plane, P . (x, y, z, 1)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.evaluation.matfile import load_mat_variables
from etmvs_cli.io.ply import read_ply

#: The 22 scans of the DTU evaluation set used by MVSNet and its successors, ET-MVSNet included.
DTU_EVALUATION_SCANS = (1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118)
#: How the MVSNet family names its fused clouds inside the prediction folder.
PREDICTION_PATTERN = "mvsnet{scan:03d}_l3.ply"


@dataclass(frozen=True)
class DTUScanFiles:
    """Where the evaluation files of one scan are."""

    scan: int
    stl: Path
    obs_mask: Path
    plane: Path

    @classmethod
    def locate(cls, dtu_dir: str | Path, scan: int) -> DTUScanFiles:
        dtu_dir = Path(dtu_dir)
        return cls(
            scan=scan,
            stl=dtu_dir / "Points" / "stl" / f"stl{scan:03d}_total.ply",
            obs_mask=dtu_dir / "ObsMask" / f"ObsMask{scan}_10.mat",
            plane=dtu_dir / "ObsMask" / f"Plane{scan}.mat",
        )

    def check_exist(self) -> None:
        """Raise :class:`InputError` naming the first file that is missing."""
        for path in (self.stl, self.obs_mask, self.plane):
            if not path.is_file():
                raise InputError(f"DTU evaluation file of scan {self.scan} not found", path)


@dataclass
class DTUGroundTruth:
    """One scan's reference: ``stl_points`` (M, 3) float64 mm, ``obs_mask`` (X, Y, Z) bool,
    ``bounding_box`` (2, 3) (min row, max row), ``resolution`` (voxel edge, mm), ``plane`` (4,)."""

    stl_points: np.ndarray
    obs_mask: np.ndarray
    bounding_box: np.ndarray
    resolution: float
    plane: np.ndarray


def read_cloud(path: str | Path) -> np.ndarray:
    """The points (N, 3) float64 of a PLY cloud; :class:`InputError` if missing or empty."""
    path = Path(path)
    if not path.is_file():
        raise InputError("point cloud not found", path)
    points = read_ply(path)["points"]
    if len(points) == 0:
        raise InputError("point cloud is empty", path)
    return points


def load_ground_truth(files: DTUScanFiles) -> DTUGroundTruth:
    """Read and check one scan's stl cloud, observation mask and ground plane."""
    files.check_exist()
    mask_vars = load_mat_variables(files.obs_mask, ("ObsMask", "BB", "Res"))
    obs_mask = mask_vars["ObsMask"]
    if obs_mask.ndim != 3:
        raise InputError(f"ObsMask is not a 3-D volume (shape {obs_mask.shape})", files.obs_mask)
    bounding_box = np.asarray(mask_vars["BB"], dtype=np.float64)
    if bounding_box.shape != (2, 3) or not np.isfinite(bounding_box).all():
        raise InputError(f"BB must be a finite 2 x 3 matrix (got shape {bounding_box.shape})", files.obs_mask)
    resolution = np.asarray(mask_vars["Res"], dtype=np.float64).reshape(-1)
    if resolution.size != 1 or not (np.isfinite(resolution[0]) and resolution[0] > 0):
        raise InputError(f"Res must be one positive number (got {resolution.tolist()})", files.obs_mask)
    plane = np.asarray(load_mat_variables(files.plane, ("P",))["P"], dtype=np.float64).reshape(-1)
    if plane.size != 4 or not np.isfinite(plane).all():
        raise InputError(f"P must hold 4 finite numbers (got {plane.size})", files.plane)
    return DTUGroundTruth(
        stl_points=read_cloud(files.stl),
        obs_mask=obs_mask.astype(bool, copy=False),
        bounding_box=bounding_box,
        resolution=float(resolution[0]),
        plane=plane,
    )


def prediction_files(
    pred: str | Path, scans: list[int], pattern: str = PREDICTION_PATTERN
) -> dict[int, Path]:
    """Map each scan to its predicted cloud: ``pred`` is a folder of clouds named by ``pattern``
    (``{scan}`` formatted, e.g. ``mvsnet{scan:03d}_l3.ply``) or one PLY file for a single scan.
    Raise :class:`InputError` naming the first missing file."""
    pred = Path(pred)
    if pred.is_file():
        if len(scans) != 1:
            raise InputError(f"one PLY file holds one scan: name it with --scans N (got {len(scans)} scans)", pred)
        return {scans[0]: pred}
    if not pred.is_dir():
        raise InputError("prediction folder or PLY file not found", pred)
    try:
        files = {scan: pred / pattern.format(scan=scan) for scan in scans}
    except (KeyError, IndexError, ValueError) as exc:
        raise InputError(f"bad file-name pattern {pattern!r} ({exc}); use {{scan}}, e.g. {PREDICTION_PATTERN}") from None
    for scan, path in files.items():
        if not path.is_file():
            raise InputError(f"predicted cloud of scan {scan} not found", path)
    return files
