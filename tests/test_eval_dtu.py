"""The DTU metric on synthetic SampleSets whose answers are known by construction."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.io

from cli_helpers import assert_one_line_error, run_cli
from etmvs_cli.errors import InputError
from etmvs_cli.evaluation.dtu import DTUEvalOptions, evaluate_dtu, in_cell_grid, matlab_round
from etmvs_cli.evaluation.dtu_data import DTUScanFiles, load_ground_truth
from etmvs_cli.evaluation.matfile import load_mat_variables
from etmvs_cli.io.ply import read_ply, write_ply


BB = np.array([[0.0, 0.0, 0.0], [100.0, 100.0, 100.0]])  # 60 mm cells: 2 per axis, grid [0, 120)
FULL_MASK = np.ones((101, 101, 101), dtype=bool)  # Res 1: voxels centred on 0 .. 100
PLANE_Z10 = np.array([0.0, 0.0, 1.0, -10.0])  # "above" is z > 10


# --------------------------------------------------------------------------- SampleSet writing
def save_mat_v73(path: Path, variables: dict) -> None:
    """A MATLAB v7.3 file as MATLAB writes it: HDF5 after a 512-byte header, arrays stored
    column-major (so h5py sees them transposed), logicals as uint8 tagged 'logical'."""
    with h5py.File(path, "w", userblock_size=512) as mat:
        for name, value in variables.items():
            value = np.atleast_2d(np.asarray(value))
            is_logical = value.dtype == bool
            data = mat.create_dataset(name, data=value.astype(np.uint8 if is_logical else np.float64).T)
            data.attrs["MATLAB_class"] = np.bytes_("logical" if is_logical else "double")
    with open(path, "r+b") as fh:
        fh.write(b"MATLAB 7.3 MAT-file, synthetic test data".ljust(116) + b"\0" * 8 + b"\x00\x02IM")


def write_sampleset(root: Path, scan: int, stl, obs_mask=FULL_MASK, bb=BB, res=1.0, plane=PLANE_Z10,
                    mat_format: str = "v5") -> Path:
    """``root/MVS Data`` with the stl cloud, ObsMask and Plane files of one scan."""
    dtu = root / "MVS Data"
    (dtu / "Points" / "stl").mkdir(parents=True, exist_ok=True)
    (dtu / "ObsMask").mkdir(exist_ok=True)
    write_ply(dtu / "Points" / "stl" / f"stl{scan:03d}_total.ply", np.asarray(stl))
    mask_vars = {"ObsMask": obs_mask, "BB": bb, "Res": np.array([[res]])}
    plane_vars = {"P": np.asarray(plane, dtype=np.float64).reshape(4, 1)}
    for name, variables in ((f"ObsMask{scan}_10.mat", mask_vars), (f"Plane{scan}.mat", plane_vars)):
        if mat_format == "v5":
            scipy.io.savemat(dtu / "ObsMask" / name, variables)
        else:
            save_mat_v73(dtu / "ObsMask" / name, variables)
    return dtu


def write_prediction(root: Path, scan: int, points) -> Path:
    folder = root / "pred"
    write_ply(folder / f"mvsnet{scan:03d}_l3.ply", np.asarray(points))
    return folder


def plane_grid(low: float, high: float, z: float) -> np.ndarray:
    """Points of a 1 mm grid at height z over [low, high]^2."""
    xs = np.arange(low, high + 0.5, 1.0)
    x, y = np.meshgrid(xs, xs, indexing="ij")
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)])


def evaluate_one(tmp_path: Path, stl, pred, scan: int = 1, **sampleset):
    dtu = write_sampleset(tmp_path, scan, stl, **sampleset)
    pred_dir = write_prediction(tmp_path, scan, pred)
    return evaluate_dtu(pred_dir, dtu, [scan]).scans[0]


# --------------------------------------------------------------------------- metric semantics
@pytest.mark.parametrize("mat_format", ["v5", "v7.3"])
def test_prediction_shifted_along_normals_gives_the_shift(tmp_path, mat_format):
    # Sphere of radius 30 (points 1.7 mm apart, so the thinning keeps them all); the prediction is
    # each stl point pushed 0.5 mm outwards: every nearest distance, both ways, is 0.5.
    n = 4000
    k = np.arange(n) + 0.5
    polar, azimuth = np.arccos(1 - 2 * k / n), np.pi * (1 + 5**0.5) * k
    normals = np.column_stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)])
    centre = np.array([50.0, 50.0, 50.0])
    m = evaluate_one(tmp_path, centre + 30 * normals, centre + 30.5 * normals, mat_format=mat_format,
                     plane=[0, 0, 1, 0])
    assert m.accuracy == pytest.approx(0.5, abs=2e-5)  # float32 coordinates in the PLY files
    assert m.completeness == pytest.approx(0.5, abs=2e-5)
    assert m.overall == pytest.approx(0.5, abs=2e-5)
    assert (m.num_points, m.num_thinned, m.num_in_mask, m.num_accuracy) == (n, n, n, n)
    assert (m.num_stl, m.num_above_plane, m.num_completeness) == (n, n, n)


@pytest.mark.parametrize("mat_format", ["v5", "v7.3"])
def test_points_outside_the_mask_or_below_the_plane_are_not_counted(tmp_path, mat_format):
    top = plane_grid(10, 90, 20.0)  # 81 x 81 stl points at z = 20
    below = plane_grid(20, 29, 5.0)  # 100 stl points under the plane z = 10, 15.5 mm from the prediction
    on_plane = plane_grid(30, 39, 10.0)  # 100 on it (P . x = 0 is not above), 10.5 mm from it
    extra = plane_grid(60, 79, 23.0)[:400]  # 400 predicted points 3 mm off, where the mask is unset
    mask = np.zeros((101, 101, 101), dtype=bool)
    mask[:50] = True  # x < 49.5 only: an asymmetric volume, so a transposed read would show
    # voxels of x = 48.5 and 49.5: round(49.5) = 50 (1-based, set), round(50.5) = 51 (unset);
    # rounding halves to even would take both into the mask
    halves = [[48.5, 50, 23.0], [49.5, 50, 23.0]]
    pred = np.vstack([top + [0, 0, 0.5], extra, halves])
    m = evaluate_one(tmp_path, np.vstack([top, below, on_plane]), pred, obs_mask=mask, mat_format=mat_format)
    assert m.num_in_mask == 40 * 81 + 1  # columns x = 10 .. 49 of the shifted grid and x = 48.5
    assert m.accuracy == pytest.approx((40 * 81 * 0.5 + np.hypot(0.5, 3.0)) / (40 * 81 + 1), rel=1e-12)
    assert m.num_above_plane == 81 * 81
    assert m.completeness == 0.5


def test_points_inside_the_mask_are_counted(tmp_path):
    top = plane_grid(10, 90, 20.0)
    extra = plane_grid(60, 79, 23.0)[:400]
    m = evaluate_one(tmp_path, top, np.vstack([top + [0, 0, 0.5], extra]))
    assert m.num_accuracy == 81 * 81 + 400
    assert m.accuracy == pytest.approx((81 * 81 * 0.5 + 400 * 3.0) / (81 * 81 + 400), rel=1e-12)


def test_distances_of_20_mm_and_more_are_outliers(tmp_path):
    top = plane_grid(10, 90, 20.0)
    pred = np.vstack([top + [0, 0, 0.5], [[15, 15, 39.0]], [[85, 85, 41.0]], [[50, 85, 40.0]]])  # 19, 21, 20 mm off
    stl = np.vstack([top, [[50, 50, 39.5]], [[50, 50, 62.0]]])  # 19 and 41.3 mm off
    m = evaluate_one(tmp_path, stl, pred)
    expected = (81 * 81 * 0.5 + 19.0) / (81 * 81 + 1)
    assert (m.num_in_mask, m.num_accuracy) == (81 * 81 + 3, 81 * 81 + 1)  # exactly 20 is out too
    assert m.accuracy == pytest.approx(expected, rel=1e-12)
    assert (m.num_above_plane, m.num_completeness) == (81 * 81 + 2, 81 * 81 + 1)
    assert m.completeness == pytest.approx(expected, rel=1e-12)


def test_cell_grid_bounds_decide_what_is_measured(tmp_path):
    # BB [0, 100]^3 gives two 60 mm cells per axis: the grid is [0, 120) on each axis.
    top = plane_grid(0, 100, 20.0)
    below_grid = [[-0.3, 50, 23.0]]  # in the first mask voxel (round(0.7) = 1) but left of BB[0]:
    # counted as 60 mm by MATLAB, so not in the accuracy (a plain nearest search finds 3.015 mm)
    near_far_edge = [[119.9, 50, 21.5]]  # in the grid; 1.5 mm above the stl point below it
    on_far_edge = [[120.0, 60, 21.0]]  # x = 120 is outside the half-open grid
    pred = np.vstack([top + [0, 0, 0.5], below_grid, near_far_edge, on_far_edge])
    stl = np.vstack([top, [[119.9, 50, 20.0]], [[120.0, 60, 20.0]]])
    m = evaluate_one(tmp_path, stl, pred)
    n = 101 * 101
    assert m.num_in_mask == n + 1  # the point left of BB[0] is in the mask ...
    assert m.num_accuracy == n  # ... and still not counted
    assert m.accuracy == 0.5
    assert (m.num_above_plane, m.num_completeness) == (n + 2, n + 1)  # x = 120 is left out
    assert m.completeness == pytest.approx((n * 0.5 + 1.5) / (n + 1), rel=1e-12)


def test_in_cell_grid_is_half_open():
    points = np.array([[0.0, 0, 0], [-1e-9, 0, 0], [119.999, 5, 5], [120.0, 5, 5], [60.0, 60.0, 60.0]])
    assert in_cell_grid(points, BB, 60.0).tolist() == [True, False, True, False, True]
    # BB narrower than one cell still has one cell per axis
    assert in_cell_grid(np.array([[59.0, 1, 1], [61.0, 1, 1]]), np.array([[0.0] * 3, [10.0] * 3]), 60.0).tolist() == [True, False]


def test_matlab_round_takes_halves_away_from_zero():
    values = np.array([-1.5, -0.5, 0.5, 1.5, 2.5, 0.49999999999999994, -2.4])
    assert matlab_round(values).tolist() == [-2.0, -1.0, 1.0, 2.0, 3.0, 0.0, -2.0]


def test_thinning_runs_before_the_distances(tmp_path):
    top = plane_grid(10, 90, 20.0)
    twins = top + [0.1, 0, 0.5]  # 0.1 mm beside each shifted point: one of each pair survives
    m = evaluate_one(tmp_path, top, np.vstack([top + [0, 0, 0.5], twins]))
    assert (m.num_points, m.num_thinned) == (2 * 81 * 81, 81 * 81)
    # the survivor of a pair is 0.5 or sqrt(0.5^2 + 0.1^2) from the stl, and so is the stl from
    # it: about half the pairs keep the point beside, so both means lie strictly between
    assert 0.5 < m.accuracy < np.hypot(0.5, 0.1)
    assert 0.5 < m.completeness < np.hypot(0.5, 0.1)


def test_same_seed_same_result_other_seed_other_sample(tmp_path):
    rng = np.random.default_rng(1)
    top = plane_grid(10, 90, 20.0)
    pred = top + rng.normal(0, 0.15, size=top.shape)
    pred = np.vstack([pred, pred + rng.normal(0, 0.1, size=top.shape)])
    dtu = write_sampleset(tmp_path, 1, top)
    pred_dir = write_prediction(tmp_path, 1, pred)
    runs = [evaluate_dtu(pred_dir, dtu, [1], DTUEvalOptions(seed=s)).scans[0] for s in (0, 0, 1)]
    assert runs[0].accuracy == runs[1].accuracy and runs[0].num_thinned == runs[1].num_thinned
    assert runs[0].accuracy != runs[2].accuracy


# --------------------------------------------------------------------------- .mat files
@pytest.mark.parametrize("mat_format", ["v5", "v7.3"])
def test_mat_files_read_in_matlab_index_order(tmp_path, mat_format):
    volume = np.zeros((4, 5, 6), dtype=bool)
    volume[3, 1, 2] = volume[0, 4, 5] = True
    bb = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    path = tmp_path / "m.mat"
    variables = {"ObsMask": volume, "BB": bb, "Res": np.array([[0.5]])}
    scipy.io.savemat(path, variables) if mat_format == "v5" else save_mat_v73(path, variables)
    loaded = load_mat_variables(path, ("ObsMask", "BB", "Res"))
    assert loaded["ObsMask"].dtype == bool and loaded["ObsMask"].shape == (4, 5, 6)
    assert np.array_equal(loaded["ObsMask"], volume)
    assert np.array_equal(loaded["BB"], bb)
    assert loaded["Res"].reshape(-1).tolist() == [0.5]


@pytest.mark.parametrize("mat_format", ["v5", "v7.3"])
def test_mat_file_without_the_variables_names_file_and_variable(tmp_path, mat_format):
    path = tmp_path / "ObsMask1_10.mat"
    variables = {"ObsMask": FULL_MASK[:3, :3, :3], "Res": np.array([[1.0]])}
    scipy.io.savemat(path, variables) if mat_format == "v5" else save_mat_v73(path, variables)
    with pytest.raises(InputError) as info:
        load_mat_variables(path, ("ObsMask", "BB", "Res"))
    assert "ObsMask1_10.mat" in str(info.value) and "BB" in str(info.value)


def test_not_a_mat_file(tmp_path):
    path = tmp_path / "Plane1.mat"
    path.write_bytes(b"this is not a MATLAB file at all" * 10)
    with pytest.raises(InputError, match="Plane1.mat"):
        load_mat_variables(path, ("P",))


def test_ground_truth_checks_shapes(tmp_path):
    dtu = write_sampleset(tmp_path, 1, plane_grid(0, 3, 20.0), bb=np.zeros((3, 2)))
    with pytest.raises(InputError, match="BB must be"):
        load_ground_truth(DTUScanFiles.locate(dtu, 1))


# --------------------------------------------------------------------------- command line


@pytest.fixture
def two_scans(tmp_path):
    """Scans 1 and 4: prediction 0.5 mm above the stl (scan 1) and 1.0 mm above (scan 4)."""
    top = plane_grid(10, 90, 20.0)
    for scan, shift in ((1, 0.5), (4, 1.0)):
        dtu = write_sampleset(tmp_path, scan, top)
        pred_dir = write_prediction(tmp_path, scan, top + [0, 0, shift])
    return dtu, pred_dir


def test_cli_table_json_and_mean(tmp_path, two_scans):
    dtu, pred_dir = two_scans
    out = tmp_path / "result.json"
    result = run_cli("eval-dtu", pred_dir, "--dtu", dtu, "--scans", "1,4", "--json", out)
    assert result.exit_code == 0, result.output
    assert "0.5000" in result.output and "0.7500" in result.output
    content = json.loads(out.read_text())
    assert set(content["scans"]) == {"1", "4"}
    assert content["scans"]["1"]["accuracy"] == 0.5 and content["scans"]["1"]["completeness"] == 0.5
    assert content["scans"]["4"]["overall"] == 1.0
    assert content["mean"]["accuracy"] == 0.75 and content["mean"]["overall"] == 0.75
    assert content["scans"]["4"]["num_thinned"] == 81 * 81
    assert content["settings"]["seed"] == 0


def test_cli_scan_without_counted_points_is_null(tmp_path):
    top = plane_grid(10, 90, 20.0)
    dtu = write_sampleset(tmp_path, 1, top, obs_mask=np.zeros((101, 101, 101), dtype=bool))
    pred_dir = write_prediction(tmp_path, 1, top + [0, 0, 0.5])
    out = tmp_path / "result.json"
    result = run_cli("eval-dtu", pred_dir, "--dtu", dtu, "--scans", "1", "--json", out)
    assert result.exit_code == 0, result.output
    assert "n/a" in result.output and "warning" in result.output
    content = json.loads(out.read_text())
    assert content["scans"]["1"]["accuracy"] is None and content["scans"]["1"]["completeness"] == 0.5
    assert content["scans"]["1"]["num_in_mask"] == 0 and content["mean"]["overall"] is None


def test_cli_single_ply_and_vis(tmp_path, two_scans):
    dtu, pred_dir = two_scans
    vis = tmp_path / "vis"
    result = run_cli("eval-dtu", pred_dir / "mvsnet004_l3.ply", "--dtu", dtu, "--scans", "4", "--vis", vis)
    assert result.exit_code == 0, result.output
    pred_cloud = read_ply(vis / "pred2stl_004.ply")
    stl_cloud = read_ply(vis / "stl2pred_004.ply")
    assert len(pred_cloud["points"]) == len(stl_cloud["points"]) == 81 * 81
    # 1 mm of 10 on the white-to-red scale of counted points: (1, 0.9, 0.9)
    assert np.all(pred_cloud["colors"] == [255, 230, 230])
    assert np.all(stl_cloud["colors"] == [255, 230, 230])


def test_cli_single_ply_needs_one_scan(tmp_path, two_scans):
    dtu, pred_dir = two_scans
    assert_one_line_error(run_cli("eval-dtu", pred_dir / "mvsnet001_l3.ply", "--dtu", dtu), "mvsnet001_l3.ply", "--scans")


def test_cli_missing_stl(tmp_path, two_scans):
    dtu, pred_dir = two_scans
    (dtu / "Points" / "stl" / "stl004_total.ply").unlink()
    assert_one_line_error(run_cli("eval-dtu", pred_dir, "--dtu", dtu, "--scans", "1,4"), "stl004_total.ply")


def test_cli_missing_mask(tmp_path, two_scans):
    dtu, pred_dir = two_scans
    (dtu / "ObsMask" / "ObsMask4_10.mat").unlink()
    assert_one_line_error(run_cli("eval-dtu", pred_dir, "--dtu", dtu, "--scans", "1,4"), "ObsMask4_10.mat")


def test_cli_missing_prediction(tmp_path, two_scans):
    dtu, pred_dir = two_scans
    assert_one_line_error(run_cli("eval-dtu", pred_dir, "--dtu", dtu, "--scans", "1,9"), "mvsnet009_l3.ply")


def test_cli_mat_without_variables(tmp_path, two_scans):
    dtu, pred_dir = two_scans
    scipy.io.savemat(dtu / "ObsMask" / "Plane1.mat", {"Q": np.zeros((4, 1))})
    assert_one_line_error(run_cli("eval-dtu", pred_dir, "--dtu", dtu, "--scans", "1"), "Plane1.mat", "P")


def test_cli_empty_cloud(tmp_path, two_scans):
    dtu, pred_dir = two_scans
    write_ply(pred_dir / "mvsnet001_l3.ply", np.zeros((0, 3)))
    assert_one_line_error(run_cli("eval-dtu", pred_dir, "--dtu", dtu, "--scans", "1"), "mvsnet001_l3.ply", "empty")
