"""Levelling and GPS georeferencing of a structure-from-motion model (etmvs_cli.poses.georeference).

EXIF is written into real JPEG files with Pillow and read back; the synthetic rigs are built in a
metric east-north-up frame, turned into a model frame by a known similarity, and their GPS made
from the metric positions, so every expected value comes from the construction.
"""

from __future__ import annotations

import json
import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from etmvs_cli.errors import InputError
from etmvs_cli.geometry.alignment import Similarity, camera_centers
from etmvs_cli.poses.georeference import (
    EXIF_GPS_IFD,
    GpsFix,
    cameras_up,
    enu_from_gps,
    fit_gps,
    georeference,
    gps_from_enu,
    read_gps,
    read_gps_folder,
    upright_rotation,
)

MONSTREE_IMAGES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "monstree" / "images"

# WGS84, written out here so the expected values do not lean on the module's constants
A = 6378137.0
F = 1.0 / 298.257223563
E2 = F * (2.0 - F)

ORIGIN = GpsFix(46.5, 6.6, 400.0, None)
Z = np.array([0.0, 0.0, 1.0])


# -- helpers ---------------------------------------------------------------------------------


def write_jpeg(path: Path, gps_ifd: dict | None) -> Path:
    exif = Image.Exif()
    if gps_ifd is not None:
        exif.get_ifd(EXIF_GPS_IFD).update(gps_ifd)
    Image.new("RGB", (16, 12), (90, 120, 60)).save(path, exif=exif)
    return path


def rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def look_at(centre: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera pose of an upright camera at ``centre`` looking horizontally at ``target``
    (world +Z up): rows of R are the camera's right, down and forward in world coordinates."""
    forward = np.array([target[0] - centre[0], target[1] - centre[1], 0.0])
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, Z)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    return rotation, -rotation @ centre


def ring_rig(rng: np.random.Generator, count: int, radius: float, max_tilt_deg: float):
    """``count`` (even) cameras on a circle in ENU metres, camera 0 at the ENU origin, looking at the
    circle's centre with small pitches and rolls. Camera ``i + count/2`` sits opposite ``i`` with the
    same tilt, so the horizontal parts of their ups cancel and the mean up is exactly +Z.

    Returns names, rotations (N, 3, 3), translations (N, 3) and centres (N, 3), all metric."""
    half = count // 2
    angles = 2 * np.pi * np.arange(count) / count
    centres = np.stack([radius * np.cos(angles), radius * np.sin(angles), 1.5 + rng.uniform(-0.5, 0.5, count)], 1)
    target = np.array([0.0, 0.0, 1.5])
    shift = centres[0].copy()
    centres -= shift
    target -= shift
    tilts = rng.uniform(-max_tilt_deg, max_tilt_deg, size=(half, 2))
    rotations, translations = [], []
    for i in range(count):
        rotation, _ = look_at(centres[i], target)
        pitch, roll = np.radians(tilts[i % half])
        rotation = rot_x(pitch) @ rot_z(roll) @ rotation  # turned in the camera's own frame
        rotations.append(rotation)
        translations.append(-rotation @ centres[i])
    names = [f"IMG_{i:04d}.JPG" for i in range(count)]
    return names, np.array(rotations), np.array(translations), centres


def to_model(model_from_metric: Similarity, rotations: np.ndarray, translations: np.ndarray):
    poses = [model_from_metric.transform_pose(r, t) for r, t in zip(rotations, translations, strict=True)]
    return np.array([p[0] for p in poses]), np.array([p[1] for p in poses])


def transformed(result, rotations: np.ndarray, translations: np.ndarray):
    poses = [result.similarity.transform_pose(r, t) for r, t in zip(rotations, translations, strict=True)]
    rot = np.array([p[0] for p in poses])
    return rot, camera_centers(rot, np.array([p[1] for p in poses]))


def model_similarity(rng: np.random.Generator, scale: float = 0.037) -> Similarity:
    return Similarity(scale, random_rotation(rng), rng.normal(0.0, 3.0, size=3))


def gps_for(centres: np.ndarray, accuracy: np.ndarray | float | None) -> list[GpsFix]:
    accuracy = np.broadcast_to(np.asarray(accuracy if accuracy is not None else np.nan, float), (len(centres),))
    return [
        GpsFix(f.latitude, f.longitude, f.altitude, None if np.isnan(a) else float(a))
        for f, a in zip(gps_from_enu(centres, ORIGIN), accuracy, strict=True)
    ]


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0)))


# -- EXIF ------------------------------------------------------------------------------------


def test_read_gps_round_trip(tmp_path):
    south_west = write_jpeg(
        tmp_path / "sw.jpg",
        {
            1: "S",
            2: (Fraction(33), Fraction(51), Fraction(5412, 100)),
            3: "W",
            4: (Fraction(151), Fraction(12), Fraction(3456, 100)),
            5: b"\x01",
            6: Fraction(125, 10),
            31: Fraction(47, 10),
        },
    )
    north_east = write_jpeg(tmp_path / "ne.jpg", {1: "N", 2: (37.0, 43.0, 23.81), 3: "E", 4: (119.0, 36.0, 57.26)})
    above = write_jpeg(
        tmp_path / "above.jpg",
        {
            1: "N",
            2: (10.0, 30.0, 0.0),
            3: "E",
            4: (20.0, 0.0, 0.0),
            5: b"\x00",
            6: Fraction(12238, 10),
            31: Fraction(16),
        },
    )
    plain = write_jpeg(tmp_path / "plain.jpg", None)
    bad_ref = write_jpeg(tmp_path / "bad_ref.jpg", {1: "X", 2: (1.0, 0.0, 0.0), 3: "E", 4: (2.0, 0.0, 0.0)})
    void = write_jpeg(tmp_path / "void.jpg", {1: "N", 2: (1.0, 0.0, 0.0), 3: "E", 4: (2.0, 0.0, 0.0), 9: "V"})
    no_ref = write_jpeg(tmp_path / "no_ref.jpg", {2: (1.0, 0.0, 0.0), 3: "E", 4: (2.0, 0.0, 0.0)})

    # the file really carries the GPS IFD as written
    with Image.open(south_west) as image:
        assert image.getexif().get_ifd(EXIF_GPS_IFD)[1] == "S"

    fix = read_gps(south_west)
    assert fix is not None
    assert fix.latitude == pytest.approx(-(33 + 51 / 60 + 54.12 / 3600), abs=1e-12)
    assert fix.longitude == pytest.approx(-(151 + 12 / 60 + 34.56 / 3600), abs=1e-12)
    assert fix.altitude == pytest.approx(-12.5)  # altitude reference 1: below sea level
    assert fix.accuracy_m == pytest.approx(4.7)

    fix = read_gps(north_east)
    assert fix == GpsFix(
        pytest.approx(37 + 43 / 60 + 23.81 / 3600), pytest.approx(119 + 36 / 60 + 57.26 / 3600), None, None
    )
    fix = read_gps(above)
    assert (fix.latitude, fix.longitude) == (pytest.approx(10.5), pytest.approx(20.0))
    assert fix.altitude == pytest.approx(1223.8)
    assert fix.accuracy_m == pytest.approx(16.0)

    for path in (plain, bad_ref, void, no_ref):
        assert read_gps(path) is None, path.name
    assert read_gps_folder(tmp_path, ["sw.jpg", "plain.jpg", "ne.jpg"]).keys() == {"sw.jpg", "ne.jpg"}
    with pytest.raises(InputError, match="missing.jpg"):
        read_gps(tmp_path / "missing.jpg")


# -- geodesy ---------------------------------------------------------------------------------


def test_enu_north_east_up():
    lat = math.radians(ORIGIN.latitude)
    normal = A / math.sqrt(1 - E2 * math.sin(lat) ** 2)  # prime vertical radius of curvature
    meridian = A * (1 - E2) / (1 - E2 * math.sin(lat) ** 2) ** 1.5  # meridional radius of curvature
    d = 100.0
    # at height h above the ellipsoid, the radii of curvature grow by h
    normal += ORIGIN.altitude
    meridian += ORIGIN.altitude

    north = GpsFix(ORIGIN.latitude + math.degrees(d / meridian), ORIGIN.longitude, ORIGIN.altitude, None)
    dlon = d / (normal * math.cos(lat))
    east = GpsFix(ORIGIN.latitude, ORIGIN.longitude + math.degrees(dlon), ORIGIN.altitude, None)
    up = GpsFix(ORIGIN.latitude, ORIGIN.longitude, ORIGIN.altitude + 10.0, None)
    no_altitude = GpsFix(ORIGIN.latitude, ORIGIN.longitude, None, None)
    enu = enu_from_gps([north, east, up, no_altitude], ORIGIN)

    # 100 m of meridian arc: the tangent plane drops away by d^2 / (2 M)
    np.testing.assert_allclose(enu[0], [0.0, d, -(d**2) / (2 * meridian)], atol=1e-5)
    # along the parallel, a circle of radius N cos(lat): exact chord geometry
    radius = normal * math.cos(lat)
    sagitta = radius * (1 - math.cos(dlon))
    np.testing.assert_allclose(
        enu[1], [radius * math.sin(dlon), sagitta * math.sin(lat), -sagitta * math.cos(lat)], atol=1e-8
    )
    np.testing.assert_allclose(enu[2], [0.0, 0.0, 10.0], atol=1e-8)
    np.testing.assert_allclose(enu[3], [0.0, 0.0, 0.0], atol=1e-8)  # taken at the origin's altitude


def test_enu_round_trip():
    points = np.random.default_rng(3).uniform(-1000, 1000, size=(50, 3))
    back = enu_from_gps(gps_from_enu(points, ORIGIN), ORIGIN)
    np.testing.assert_allclose(back, points, atol=1e-6)
    south = GpsFix(-33.86, 151.2, -5.0, None)
    fixes = gps_from_enu(enu_from_gps([south, GpsFix(-33.87, 151.21, 30.0)], ORIGIN), ORIGIN)
    assert (fixes[0].latitude, fixes[0].longitude, fixes[0].altitude) == (
        pytest.approx(-33.86, abs=1e-10),
        pytest.approx(151.2, abs=1e-10),
        pytest.approx(-5.0, abs=1e-5),
    )


# -- levelling -------------------------------------------------------------------------------


def test_cameras_up_and_upright_rotation():
    # an upright camera looking north: right = east, down = -Z, forward = north
    facing_north = np.array([[[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]])
    np.testing.assert_allclose(cameras_up(facing_north), Z, atol=1e-15)
    tilted = rot_x(0.3)  # turning the world by 0.3 rad about X turns the cameras' up with it
    np.testing.assert_allclose(cameras_up(facing_north @ tilted.T), tilted @ Z, atol=1e-15)

    rng = np.random.default_rng(0)
    for up in [*rng.normal(size=(20, 3)), Z, -Z, np.array([1e-9, 0.0, -1.0])]:
        rotation = upright_rotation(up)
        unit = up / np.linalg.norm(up)
        np.testing.assert_allclose(rotation @ unit, Z, atol=1e-9)
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(rotation) == pytest.approx(1.0)
        axis = np.cross(unit, Z)
        if np.linalg.norm(axis) > 1e-6:  # the smallest rotation: about the axis perpendicular to both
            np.testing.assert_allclose(rotation @ axis, axis, atol=1e-12)
            assert math.degrees(math.acos((np.trace(rotation) - 1) / 2)) == pytest.approx(angle_deg(unit, Z))
    np.testing.assert_allclose(upright_rotation(Z), np.eye(3), atol=1e-15)


# -- synthetic rigs --------------------------------------------------------------------------


def test_exact_gps_recovers_the_metric_frame():
    rng = np.random.default_rng(7)
    names, rot_metric, trans_metric, centres = ring_rig(rng, 12, 50.0, max_tilt_deg=4.0)
    model_from_metric = model_similarity(rng)
    rotations, translations = to_model(model_from_metric, rot_metric, trans_metric)
    gps = dict(zip(names, gps_for(centres, 3.0), strict=True))

    result = georeference(names, rotations, translations, gps)
    assert result.mode == "gps"
    new_rot, new_centres = transformed(result, rotations, translations)
    np.testing.assert_allclose(new_centres, centres, atol=0.01)
    np.testing.assert_allclose(new_rot, rot_metric, atol=1e-6)  # heading and tilt both recovered
    assert abs(result.similarity.scale * model_from_metric.scale - 1) < 1e-4
    # a point of the scene, in the model, lands at its metric place
    tree = np.array([[-50.0, 0.0, 3.0]])
    np.testing.assert_allclose(result.similarity.apply(model_from_metric.apply(tree)), tree, atol=0.01)

    np.testing.assert_allclose(cameras_up(new_rot), Z, atol=1e-9)
    record = result.record
    assert record["up_tilt_deg"] == pytest.approx(angle_deg(model_from_metric.rotation @ Z, Z), abs=1e-6)
    assert record["up_tilt_after_deg"] < 1e-6
    assert 0.5 < record["cameras_up_spread_deg"] < 4.0 * math.sqrt(2)
    assert record["gps_photos"] == record["gps_used"] == 12
    assert record["origin"]["latitude"] == pytest.approx(ORIGIN.latitude, abs=1e-9)
    assert record["origin"]["longitude"] == pytest.approx(ORIGIN.longitude, abs=1e-9)
    assert record["origin"]["altitude"] == pytest.approx(ORIGIN.altitude, abs=1e-6)
    assert record["residual_rms_m"] < 1e-3
    assert record["scale"] == pytest.approx(1 / model_from_metric.scale, rel=1e-4)
    assert result.notes == []
    json.dumps(record, allow_nan=False)  # JSON-ready as it stands


def _noisy_run(seed: int, sigma: float, stated_sigma: float | None = None):
    rng = np.random.default_rng(seed)
    names, rot_metric, trans_metric, centres = ring_rig(rng, 12, 50.0, max_tilt_deg=4.0)
    model_from_metric = model_similarity(rng)
    rotations, translations = to_model(model_from_metric, rot_metric, trans_metric)
    noise = rng.normal(size=centres.shape) * np.array([sigma, sigma, 1.5 * sigma])
    gps = dict(zip(names, gps_for(centres + noise, sigma if stated_sigma is None else stated_sigma), strict=True))
    result = georeference(names, rotations, translations, gps)
    return result, result.similarity.scale * model_from_metric.scale - 1, centres


def test_noisy_gps_scale_within_its_stated_uncertainty():
    sigma = 3.0
    result, error, centres = _noisy_run(11, sigma)
    assert result.mode == "gps"
    stated = result.record["scale_uncertainty"]
    # the information in the geometry alone: 1 / sqrt(sum (d / sigma)^2), vertical sigma 1.5x
    offsets = centres - centres.mean(axis=0)
    expected = 1 / math.sqrt(np.sum(offsets[:, :2] ** 2) / sigma**2 + np.sum(offsets[:, 2] ** 2) / (1.5 * sigma) ** 2)
    assert expected == pytest.approx(sigma / (50 * math.sqrt(12)), rel=0.05)  # ~1.7 %
    assert 0.9 * expected < stated < 1.5 * expected
    assert abs(error) < 3 * stated

    # and over many noise draws, the spread of the scale errors is what the fit says it is
    errors, stated_all = [], []
    for seed in range(200):
        result, error, _ = _noisy_run(1000 + seed, sigma)
        errors.append(error)
        stated_all.append(result.record["scale_uncertainty"])
    ratio = np.std(errors) / np.mean(stated_all)
    assert 0.8 < ratio < 1.2, ratio
    assert abs(np.mean(errors)) < 3 * np.mean(stated_all) / math.sqrt(len(errors))

    # accuracies stated 3x too good: the residuals say so, and the uncertainty is inflated to match
    optimistic, error, _ = _noisy_run(11, sigma, stated_sigma=sigma / 3)
    # uninflated it would be expected / 3
    assert 0.7 * expected < optimistic.record["scale_uncertainty"] < 1.5 * expected
    assert abs(error) < 3 * optimistic.record["scale_uncertainty"]


def _monstree_like(seed: int):
    """23 cameras walking round a tree ~7 m across; iPhone-like stated accuracy 6-16 m, and GPS
    noise of that size (vertical 1.5x)."""
    rng = np.random.default_rng(seed)
    names, rot_metric, trans_metric, centres = ring_rig(rng, 24, 3.5, max_tilt_deg=8.0)
    names, rot_metric, trans_metric, centres = names[:23], rot_metric[:23], trans_metric[:23], centres[:23]
    model_from_metric = model_similarity(rng, scale=0.21)
    rotations, translations = to_model(model_from_metric, rot_metric, trans_metric)
    accuracy = rng.choice([6.0, 8.0, 12.0, 16.0, 16.0, 16.0], size=23)
    accuracy[:2] = 6.0, 16.0
    noise = rng.normal(size=centres.shape) * accuracy[:, None] * np.array([1.0, 1.0, 1.5])
    gps = dict(zip(names, gps_for(centres + noise, accuracy), strict=True))
    return names, rotations, translations, gps


def test_phone_gps_too_coarse_for_the_scale_leaves_the_model_unscaled():
    names, rotations, translations, gps = _monstree_like(5)
    result = georeference(names, rotations, translations, gps)
    assert result.mode == "upright"
    assert result.similarity.scale == 1.0
    assert result.record["scale"] == 1.0
    assert result.record["gps_used"] == 0 and result.record["origin"] is None
    uncertainty = result.record["scale_uncertainty"]
    assert uncertainty is None or uncertainty > 0.25
    note = result.notes[0]
    assert "GPS cannot fix the scale" in note and "accuracy 6-16 m" in note and "unscaled" in note
    assert result.record["note"] == note
    json.dumps(result.record, allow_nan=False)

    # upright, unscaled, centred
    new_rot, new_centres = transformed(result, rotations, translations)
    old_centres = camera_centers(rotations, translations)
    np.testing.assert_allclose(cameras_up(new_rot), Z, atol=1e-9)
    np.testing.assert_allclose(new_centres.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(
        np.linalg.norm(new_centres - new_centres[0], axis=1),
        np.linalg.norm(old_centres - old_centres[0], axis=1),
        rtol=1e-9,
    )

    # the same GPS in gps mode: still no scale from it, and not an error either
    assert georeference(names, rotations, translations, gps, mode="gps").mode == "upright"
    # a known distance takes over where GPS cannot scale
    with_distance = georeference(names, rotations, translations, gps, scale_distance=(names[0], names[1], 1.2))
    assert with_distance.mode == "distance"
    assert "GPS cannot fix the scale" in with_distance.notes[0]


def test_too_few_or_degenerate_gps():
    rng = np.random.default_rng(2)
    names, rot_metric, trans_metric, centres = ring_rig(rng, 12, 50.0, max_tilt_deg=4.0)
    rotations, translations = to_model(model_similarity(rng), rot_metric, trans_metric)
    fixes = gps_for(centres, 3.0)

    two = {names[3]: fixes[3], names[8]: fixes[8]}
    result = georeference(names, rotations, translations, two)
    assert result.mode == "upright" and result.similarity.scale == 1.0
    assert "only 2 of 12" in result.notes[0]
    assert result.record["gps_photos"] == 2
    np.testing.assert_allclose(cameras_up(transformed(result, rotations, translations)[0]), Z, atol=1e-9)
    with pytest.raises(InputError, match="2 of 12"):
        georeference(names, rotations, translations, two, mode="gps")

    one_place = dict.fromkeys(names, fixes[0])
    result = georeference(names, rotations, translations, one_place, mode="gps")
    assert result.mode == "upright" and "one place" in result.notes[0]

    result = georeference(names, rotations, translations, {})
    assert result.mode == "upright" and "no registered photo carries GPS" in result.notes[0]

    result = georeference(names, rotations, translations, dict(zip(names, fixes, strict=True)), mode="none")
    assert result.mode == "none" and result.similarity.scale == 1.0
    np.testing.assert_array_equal(result.similarity.rotation, np.eye(3))
    np.testing.assert_array_equal(result.similarity.translation, np.zeros(3))
    with pytest.raises(InputError, match="sideways"):
        georeference(names, rotations, translations, {}, mode="sideways")


def test_scale_by_a_known_distance():
    rng = np.random.default_rng(4)
    names, rot_metric, trans_metric, centres = ring_rig(rng, 12, 50.0, max_tilt_deg=4.0)
    rotations, translations = to_model(model_similarity(rng), rot_metric, trans_metric)

    result = georeference(names, rotations, translations, {}, scale_distance=(names[2], names[7], 12.5))
    assert result.mode == "distance"
    new_rot, new_centres = transformed(result, rotations, translations)
    assert np.linalg.norm(new_centres[2] - new_centres[7]) == pytest.approx(12.5, rel=1e-12)
    np.testing.assert_allclose(cameras_up(new_rot), Z, atol=1e-9)
    # shape kept: every distance scaled like the given one
    true_ratio = np.linalg.norm(centres - centres[0], axis=1) / np.linalg.norm(centres[2] - centres[7])
    np.testing.assert_allclose(np.linalg.norm(new_centres - new_centres[0], axis=1), 12.5 * true_ratio, rtol=1e-9)

    with pytest.raises(InputError, match="IMG_9999.JPG"):
        georeference(names, rotations, translations, {}, scale_distance=(names[0], "IMG_9999.JPG", 3.0))
    with pytest.raises(InputError, match="positive"):
        georeference(names, rotations, translations, {}, scale_distance=(names[0], names[1], -3.0))
    twin_rot, twin_trans = rotations.copy(), translations.copy()
    twin_rot[1], twin_trans[1] = rot_x(0.2) @ rotations[0], rot_x(0.2) @ translations[0]  # same centre
    with pytest.raises(InputError, match="coincide"):
        georeference(names, twin_rot, twin_trans, {}, scale_distance=(names[0], names[1], 3.0))


def test_fit_gps_rejects_degenerate_input():
    with pytest.raises(ValueError):
        fit_gps(np.zeros((1, 3)), np.zeros((1, 3)), np.ones(1))
    with pytest.raises(ValueError, match="coincide"):
        fit_gps(np.zeros((4, 3)), np.arange(12.0).reshape(4, 3), np.ones(4))


# -- real phone photos -----------------------------------------------------------------------


def test_monstree_exif_gps():
    if not MONSTREE_IMAGES.is_dir():
        pytest.skip("../shared/data/monstree/images is absent")
    photos = sorted(p for p in MONSTREE_IMAGES.iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))
    assert len(photos) >= 3
    fixes = [read_gps(p) for p in photos]
    assert all(f is not None for f in fixes), [p.name for p, f in zip(photos, fixes, strict=True) if f is None]
    for fix in fixes:
        assert 1.0 <= fix.accuracy_m <= 50.0
        assert -90 <= fix.latitude <= 90 and -180 <= fix.longitude <= 180
        assert fix.altitude is not None and -500 < fix.altitude < 9000
    enu = enu_from_gps(fixes, fixes[0])
    assert np.max(np.linalg.norm(enu[:, None, :2] - enu[None, :, :2], axis=-1)) < 100.0
