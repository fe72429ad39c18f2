"""A structure-from-motion model turned upright and, where the photos' GPS allows, put in metres.

A model from structure from motion lies at an arbitrary tilt, heading, offset and scale. Two
things fix part of that:

* **The cameras' up.** People hold cameras roughly level, so the mean of the cameras' up
  directions is a good vertical. Image rows run down, so a camera's up in world coordinates is
  ``-R[1, :]`` (minus the second row of its world-to-camera rotation). This holds for photos
  stored upright, as the pipeline stores them (:func:`etmvs_cli.poses.images.upright_folder`).
  Levelling rotates the model so that this mean up is ``+Z``.
* **GPS in EXIF.** Phones write latitude, longitude, altitude and often
  ``GPSHPositioningError`` (GPS tag 31), the stated horizontal accuracy in metres. With enough
  photos spread widely enough against that accuracy, a fit of the levelled camera centres to
  their GPS positions gives the heading, the offset and the scale in metres.

The GPS fit has **4 degrees of freedom** in its rotation and scale (scale and a rotation about
the vertical), plus a 3D translation. The tilt is not fitted: it comes from the cameras' up,
which is good to a fraction of a degree, whereas phone altitudes are far noisier than the
horizontal fixes, so letting GPS tilt the model would make it worse.

A stated accuracy is taken as the 1-sigma error of each horizontal axis (the vertical
:data:`VERTICAL_ACCURACY_FACTOR` times that), independent from photo to photo. Fixes taken
seconds apart share much of their error, which only shifts the whole set (the translation takes
it), so the scale uncertainty this gives errs on the cautious side.

Frames and units:

* Poses are world-to-camera, ``x_cam = R @ x_world + t``, centre ``C = -R.T @ t``, as in
  :mod:`etmvs_cli.geometry.alignment`. :class:`Similarity` maps old world to new world: apply
  it to points with ``.apply`` and to cameras with ``.transform_pose``.
* Geodetic coordinates are WGS84 latitude and longitude in degrees. EXIF altitude is taken as
  height above the ellipsoid: it is really above mean sea level, but the difference (the geoid
  undulation) is all but constant across a capture and only shifts the origin's height.
* The georeferenced frame is local east-north-up (ENU), in metres, tangent to the ellipsoid at
  the **origin**: the GPS fix of the first photo (in name order) that has one.
* The levelled but unscaled frame (modes ``"upright"`` and ``"distance"``) has the camera
  centroid at the origin and ``+Z`` along the cameras' mean up; its heading is the model's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.geometry.alignment import Similarity, camera_centers

#: ``auto``: GPS where it is good enough, else level only; ``gps``: GPS required; ``none``: as is.
GEOREFERENCE_MODES = ("auto", "gps", "none")

#: The EXIF tag holding the offset of the GPS IFD.
EXIF_GPS_IFD = 0x8825
# GPS IFD tags (EXIF 2.3, section 4.6.6)
_GPS_LATITUDE_REF, _GPS_LATITUDE = 1, 2
_GPS_LONGITUDE_REF, _GPS_LONGITUDE = 3, 4
_GPS_ALTITUDE_REF, _GPS_ALTITUDE = 5, 6
_GPS_STATUS = 9
_GPS_H_POSITIONING_ERROR = 31

#: Horizontal accuracy (metres, 1 sigma) taken for a fix whose EXIF states none: a phone's
#: typical figure outdoors.
DEFAULT_GPS_ACCURACY_M = 5.0
#: How much worse than the horizontal the vertical GPS accuracy is taken to be, in the weights.
VERTICAL_ACCURACY_FACTOR = 1.5

# WGS84
_WGS84_A = 6378137.0
_WGS84_F = 1.0 / 298.257223563
_WGS84_E2 = _WGS84_F * (2.0 - _WGS84_F)

_Z = np.array([0.0, 0.0, 1.0])
#: GPS sets the scale only where its relative 1-sigma uncertainty is at most this: with phone GPS
#: as coarse as the spread of the cameras the estimate is biased upwards, and above about 0.17 a
#: scale two or three times too large can pass as "known to 25 %".
MAX_SCALE_UNCERTAINTY = 0.15
#: Below this length of the mean of the cameras' unit ups (1 when all agree) the cameras are
#: rolled all round the object and give no "up".
MIN_UP_AGREEMENT = 0.3


@dataclass(frozen=True)
class GpsFix:
    """One photo's GPS: ``latitude``, ``longitude`` in degrees (WGS84, north and east positive),
    ``altitude`` in metres (``None`` where not given), ``accuracy_m`` the stated horizontal
    accuracy in metres (``None`` where not given)."""

    latitude: float
    longitude: float
    altitude: float | None = None
    accuracy_m: float | None = None


# -- EXIF ------------------------------------------------------------------------------------


def _number(value) -> float:
    """An EXIF rational (Pillow's ``IFDRational``, a ``(num, den)`` pair, an int or float) as a float."""
    if isinstance(value, tuple) and len(value) == 2:
        num, den = (float(v) for v in value)
        return num / den if den != 0 else math.nan
    return float(value)


def _text(value) -> str:
    if isinstance(value, bytes):
        value = value.decode("ascii", errors="replace")
    return str(value).strip("\x00 ").upper()


def _degrees(value) -> float:
    """Degrees from EXIF ``(degrees, minutes, seconds)`` (1 to 3 rationals), NaN where malformed."""
    if isinstance(value, (int, float)) or not isinstance(value, (tuple, list)):
        parts = [value]
    else:
        parts = list(value)
    if not 1 <= len(parts) <= 3:
        return math.nan
    numbers = [_number(p) for p in parts]
    if not all(math.isfinite(n) and n >= 0 for n in numbers):
        return math.nan
    return sum(n / 60.0**i for i, n in enumerate(numbers))


def _signed(gps: Mapping, value_tag: int, ref_tag: int, negative: str, positive: str, limit: float) -> float:
    if value_tag not in gps or ref_tag not in gps:
        return math.nan
    ref = _text(gps[ref_tag])
    if ref not in (negative, positive):
        return math.nan
    degrees = _degrees(gps[value_tag])
    if not degrees <= limit:  # also catches NaN
        return math.nan
    return -degrees if ref == negative else degrees


def gps_from_exif(gps: Mapping) -> GpsFix | None:
    """A :class:`GpsFix` from a decoded EXIF GPS IFD (``{tag: value}``, as Pillow gives it), or
    ``None`` where it holds no valid position.

    A position needs latitude and longitude with their references (``N``/``S``, ``E``/``W``).
    It is taken as absent where the GPS status says the measurement is void (``V``), and where it
    is exactly (0, 0), which some cameras write when they had no fix. A missing or malformed
    altitude, or accuracy, gives ``None`` for that field alone. Altitude reference 1 means below
    sea level.
    """
    try:
        if _GPS_STATUS in gps and _text(gps[_GPS_STATUS]) == "V":
            return None
        latitude = _signed(gps, _GPS_LATITUDE, _GPS_LATITUDE_REF, "S", "N", 90.0)
        longitude = _signed(gps, _GPS_LONGITUDE, _GPS_LONGITUDE_REF, "W", "E", 180.0)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    if not (math.isfinite(latitude) and math.isfinite(longitude)) or (latitude == 0.0 and longitude == 0.0):
        return None
    return GpsFix(latitude, longitude, _altitude(gps), _accuracy(gps))


def _altitude(gps: Mapping) -> float | None:
    if _GPS_ALTITUDE not in gps:
        return None
    ref = gps.get(_GPS_ALTITUDE_REF, 0)
    try:
        altitude = _number(gps[_GPS_ALTITUDE])
        if isinstance(ref, (bytes, bytearray)):
            ref = ref[0] if ref else 0
        ref = int(ref)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    if not math.isfinite(altitude) or ref not in (0, 1):
        return None
    return -altitude if ref == 1 else altitude


def _accuracy(gps: Mapping) -> float | None:
    if _GPS_H_POSITIONING_ERROR not in gps:
        return None
    try:
        accuracy = _number(gps[_GPS_H_POSITIONING_ERROR])
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return accuracy if math.isfinite(accuracy) and accuracy > 0 else None


def read_gps(path: str | Path) -> GpsFix | None:
    """The GPS fix in a photo's EXIF (see :func:`gps_from_exif`), or ``None`` where there is none
    or it is malformed.

    Raises:
        InputError: the file cannot be opened as an image.
    """
    from PIL import Image

    try:
        image = Image.open(path)
    except OSError as err:
        raise InputError(f"cannot read the image: {err}", path=path) from err
    with image:
        try:
            exif = image.getexif()
            if not exif and image.format == "PNG":  # a PNG's eXIf chunk may follow the pixels
                image.load()
                exif = image.getexif()
            gps = dict(exif.get_ifd(EXIF_GPS_IFD))
        except (OSError, ValueError, TypeError, KeyError, SyntaxError):
            return None
    return gps_from_exif(gps) if gps else None


def read_gps_folder(root: str | Path, names: Sequence[str]) -> dict[str, GpsFix]:
    """``{name: fix}`` for the photos ``root / name`` that carry GPS."""
    fixes = {name: read_gps(Path(root) / name) for name in names}
    return {name: fix for name, fix in fixes.items() if fix is not None}


# -- geodesy ---------------------------------------------------------------------------------


def _ecef(latitude: np.ndarray, longitude: np.ndarray, height: np.ndarray) -> np.ndarray:
    """WGS84 geodetic (degrees, degrees, metres), arrays (N,) -> earth-centred earth-fixed (N, 3) metres."""
    lat, lon = np.radians(latitude), np.radians(longitude)
    normal = _WGS84_A / np.sqrt(1.0 - _WGS84_E2 * np.sin(lat) ** 2)  # prime vertical radius of curvature
    return np.stack(
        [
            (normal + height) * np.cos(lat) * np.cos(lon),
            (normal + height) * np.cos(lat) * np.sin(lon),
            (normal * (1.0 - _WGS84_E2) + height) * np.sin(lat),
        ],
        axis=-1,
    )


def _enu_axes(latitude: float, longitude: float) -> np.ndarray:
    """(3, 3) rows: the east, north and up unit vectors at a geodetic point, in ECEF."""
    lat, lon = math.radians(latitude), math.radians(longitude)
    return np.array(
        [
            [-math.sin(lon), math.cos(lon), 0.0],
            [-math.sin(lat) * math.cos(lon), -math.sin(lat) * math.sin(lon), math.cos(lat)],
            [math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), math.sin(lat)],
        ]
    )


def _origin_height(origin: GpsFix) -> float:
    return 0.0 if origin.altitude is None else float(origin.altitude)


def enu_from_gps(fixes: Sequence[GpsFix], origin: GpsFix) -> np.ndarray:
    """GPS fixes -> (N, 3) east, north, up metres in the local tangent frame at ``origin``.

    Exact (WGS84 geodetic -> ECEF -> rotation into ENU), not a flat-earth approximation. A fix
    without altitude is taken at the origin's altitude (0 where the origin has none either).
    """
    if len(fixes) == 0:
        return np.zeros((0, 3))
    base = _origin_height(origin)
    lat = np.array([f.latitude for f in fixes], dtype=np.float64)
    lon = np.array([f.longitude for f in fixes], dtype=np.float64)
    height = np.array([base if f.altitude is None else f.altitude for f in fixes], dtype=np.float64)
    origin_ecef = _ecef(np.array([origin.latitude]), np.array([origin.longitude]), np.array([base]))[0]
    return (_ecef(lat, lon, height) - origin_ecef) @ _enu_axes(origin.latitude, origin.longitude).T


def gps_from_enu(enu: np.ndarray, origin: GpsFix) -> list[GpsFix]:
    """The inverse of :func:`enu_from_gps`: (N, 3) ENU metres at ``origin`` -> geodetic fixes
    (with altitude, without accuracy), e.g. to write a georeferenced model back out as lat/lon."""
    enu = np.asarray(enu, dtype=np.float64).reshape(-1, 3)
    base = _origin_height(origin)
    origin_ecef = _ecef(np.array([origin.latitude]), np.array([origin.longitude]), np.array([base]))[0]
    x, y, z = (origin_ecef + enu @ _enu_axes(origin.latitude, origin.longitude)).T
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - _WGS84_E2))
    for _ in range(10):  # fixed-point iteration on the latitude; converges to ~1e-15 rad in a few steps
        normal = _WGS84_A / np.sqrt(1.0 - _WGS84_E2 * np.sin(lat) ** 2)
        height = p * np.cos(lat) + z * np.sin(lat) - normal * (1.0 - _WGS84_E2 * np.sin(lat) ** 2)
        lat = np.arctan2(z, p * (1.0 - _WGS84_E2 * normal / (normal + height)))
    normal = _WGS84_A / np.sqrt(1.0 - _WGS84_E2 * np.sin(lat) ** 2)
    # stable at every latitude, unlike p / cos(lat) - N
    height = p * np.cos(lat) + z * np.sin(lat) - normal * (1.0 - _WGS84_E2 * np.sin(lat) ** 2)
    return [
        GpsFix(float(a), float(b), float(h)) for a, b, h in zip(np.degrees(lat), np.degrees(lon), height, strict=True)
    ]


# -- levelling -------------------------------------------------------------------------------


def camera_ups(rotations: np.ndarray) -> np.ndarray:
    """World-to-camera rotations (N, 3, 3) -> each camera's up (N, 3) in world coordinates, ``-R[1, :]``."""
    return -np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)[:, 1, :]


def cameras_up(rotations: np.ndarray) -> np.ndarray:
    """World-to-camera rotations (N, 3, 3) -> (3,) the unit mean of the cameras' ups.

    Raises:
        ValueError: no rotation, or ups that cancel out.
    """
    ups = camera_ups(rotations)
    if len(ups) == 0:
        raise ValueError("cameras_up needs at least one camera")
    mean = ups.mean(axis=0)
    norm = np.linalg.norm(mean)
    if norm < 1e-9:
        raise ValueError("the cameras' up directions cancel out: there is no mean up")
    return mean / norm


def upright_rotation(up: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking the direction ``up`` (3,) to ``+Z``.

    Its axis is ``up x Z`` (horizontal), so it changes no heading more than it must; for ``up``
    along ``-Z`` it is the half turn about ``+X``.
    """
    up = np.asarray(up, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(up)
    if norm == 0 or not np.isfinite(norm):
        raise ValueError(f"upright_rotation needs a non-zero direction, got {up}")
    up = up / norm
    axis = np.cross(up, _Z)  # sin(angle) * unit axis
    cos = float(up @ _Z)
    if cos < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    skew = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + skew + skew @ skew / (1.0 + cos)  # Rodrigues with (1 - cos) / sin^2 = 1 / (1 + cos)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles in degrees between directions a (..., 3) and b (3,) or (..., 3)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def _compose(outer: Similarity, inner: Similarity) -> Similarity:
    """``outer`` after ``inner``: ``x -> outer(inner(x))``."""
    return Similarity(
        outer.scale * inner.scale,
        outer.rotation @ inner.rotation,
        outer.scale * outer.rotation @ inner.translation + outer.translation,
    )


# -- GPS fit ---------------------------------------------------------------------------------


@dataclass
class GpsFit:
    """A 4-DoF fit of levelled camera centres to their GPS positions.

    ``similarity`` takes the levelled model to ENU metres; ``residual_rms_m`` is the RMS length of
    the fit's 3D residuals in metres; ``scale_uncertainty`` the relative 1-sigma uncertainty of
    the scale (``inf`` where the fit gives no positive scale); ``spread_m`` the RMS distance of the
    GPS positions from their weighted centroid; ``used`` the number of cameras.
    """

    similarity: Similarity
    residual_rms_m: float
    scale_uncertainty: float
    spread_m: float
    used: int


def fit_gps(
    centres: np.ndarray,
    enu: np.ndarray,
    accuracy_m: np.ndarray,
    vertical_factor: float = VERTICAL_ACCURACY_FACTOR,
) -> GpsFit:
    """The weighted least-squares 4-DoF similarity taking levelled centres onto GPS positions.

    The model must already be levelled (its up is ``+Z``); the fit finds a scale ``s``, a
    rotation ``Rz`` about the vertical and a 3D translation ``t`` minimising
    ``sum_i |enu_i - (s Rz c_i + t)|^2_W`` with, per camera, weight ``1 / sigma_i^2`` on the
    horizontal and ``1 / (vertical_factor sigma_i)^2`` on the vertical. Tilt is not fitted:
    phone altitude is far noisier than the up the cameras give, so it is left to them.

    Closed form, exact for these weights: both sets are centred on their weighted centroids
    (the same weights serve all three axes, as they differ by a constant factor); the yaw is
    the weighted 2D Procrustes solution on the horizontal components; the scale then uses all
    three axes.

    The scale's uncertainty comes from the weighted normal equations (yaw and translation are
    uncorrelated with it once centred): the relative sigma is ``1 / sqrt(sum_i (d_i / sigma_i)^2)``
    with ``d_i`` camera i's offset from the weighted centroid in metres after scaling (its
    vertical part divided by the vertical sigma). Where the residuals say the stated accuracies
    are optimistic (``chi2 / dof > 1``, ``chi2 = sum_i (r_i / sigma_i)^2`` per axis,
    ``dof = 3 N - 5``) it is inflated by ``sqrt(chi2 / dof)``; it is never deflated.

    Args:
        centres: (N, 3) camera centres of the levelled model, N >= 2.
        enu: (N, 3) their GPS positions in ENU metres.
        accuracy_m: (N,) stated horizontal accuracies (1 sigma), metres, > 0.
        vertical_factor: the vertical sigma as a multiple of the horizontal one.

    Raises:
        ValueError: arrays of the wrong shape, fewer than 2 cameras, non-positive accuracies,
            or model centres that all coincide.
    """
    centres = np.asarray(centres, dtype=np.float64)
    enu = np.asarray(enu, dtype=np.float64)
    sigma = np.asarray(accuracy_m, dtype=np.float64).reshape(-1)
    if centres.ndim != 2 or centres.shape[1] != 3 or centres.shape != enu.shape or len(sigma) != len(centres):
        raise ValueError(
            f"fit_gps needs centres (N, 3), enu (N, 3) and accuracy (N,), got {centres.shape}, {enu.shape}, "
            f"{sigma.shape}"
        )
    if len(centres) < 2:
        raise ValueError("fit_gps needs at least 2 cameras")
    if not np.all(np.isfinite(sigma) & (sigma > 0)):
        raise ValueError("fit_gps needs positive, finite accuracies")
    w_h = 1.0 / sigma**2
    w_v = w_h / vertical_factor**2
    mean_c = (w_h[:, None] * centres).sum(axis=0) / w_h.sum()
    mean_e = (w_h[:, None] * enu).sum(axis=0) / w_h.sum()
    c, e = centres - mean_c, enu - mean_e
    # cos- and sin-weighted sums of the 2D Procrustes problem
    dot = np.sum(w_h * (c[:, 0] * e[:, 0] + c[:, 1] * e[:, 1]))
    cross = np.sum(w_h * (c[:, 0] * e[:, 1] - c[:, 1] * e[:, 0]))
    yaw = math.atan2(cross, dot)
    denominator = np.sum(w_h * (c[:, 0] ** 2 + c[:, 1] ** 2)) + np.sum(w_v * c[:, 2] ** 2)
    if denominator <= 0:
        raise ValueError("fit_gps: the model's camera centres all coincide")
    scale = float((math.hypot(dot, cross) + np.sum(w_v * c[:, 2] * e[:, 2])) / denominator)
    rotation = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    similarity = Similarity(scale, rotation, mean_e - scale * rotation @ mean_c)
    residuals = enu - similarity.apply(centres)
    chi2 = float(np.sum(w_h * (residuals[:, 0] ** 2 + residuals[:, 1] ** 2)) + np.sum(w_v * residuals[:, 2] ** 2))
    dof = 3 * len(centres) - 5
    if scale > 0:
        uncertainty = 1.0 / math.sqrt(scale**2 * denominator)
        if dof > 0 and chi2 > dof:
            uncertainty *= math.sqrt(chi2 / dof)
    else:
        uncertainty = math.inf
    return GpsFit(
        similarity=similarity,
        residual_rms_m=float(np.sqrt(np.mean(np.sum(residuals**2, axis=1)))),
        scale_uncertainty=float(uncertainty),
        spread_m=float(np.sqrt(np.mean(np.sum(e**2, axis=1)))),
        used=len(centres),
    )


# -- the whole step --------------------------------------------------------------------------


@dataclass
class Georeference:
    """What :func:`georeference` decided.

    ``similarity`` maps the old model frame to the new one (``.apply`` for points,
    ``.transform_pose`` for cameras). ``mode`` is what was done: ``"gps"`` (metric ENU),
    ``"upright"`` (levelled, unscaled), ``"distance"`` (levelled, scaled by a known distance) or
    ``"none"``. ``record`` is JSON-ready (plain floats, ints, strings, ``None``); ``notes`` are
    one-line remarks for the user.
    """

    similarity: Similarity
    mode: str
    record: dict
    notes: list[str] = field(default_factory=list)


def _identity() -> Similarity:
    return Similarity(1.0, np.eye(3), np.zeros(3))


def _finite_or_none(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def _range_text(values: np.ndarray) -> str:
    lo, hi = float(np.min(values)), float(np.max(values))
    return f"{lo:.3g} m" if math.isclose(lo, hi) else f"{lo:.3g}-{hi:.3g} m"


def _check_scale_distance(names: Sequence[str], scale_distance: tuple[str, str, float] | None) -> None:
    if scale_distance is None:
        return
    name_a, name_b, metres = scale_distance
    for name in (name_a, name_b):
        if name not in names:
            raise InputError(f"the scale distance names photo {name!r}, which is not among the registered photos")
    if name_a == name_b:
        raise InputError(f"the scale distance needs two different photos, got {name_a!r} twice")
    if not (math.isfinite(metres) and metres > 0):
        raise InputError(f"the scale distance between {name_a!r} and {name_b!r} must be positive, got {metres}")


def georeference(
    names: Sequence[str],
    rotations: np.ndarray,
    translations: np.ndarray,
    gps: Mapping[str, GpsFix],
    mode: str = "auto",
    scale_distance: tuple[str, str, float] | None = None,
    min_gps: int = 3,
    max_scale_uncertainty: float = MAX_SCALE_UNCERTAINTY,
    default_accuracy_m: float = DEFAULT_GPS_ACCURACY_M,
) -> Georeference:
    """Level a model by its cameras' up and, where GPS allows, put it in ENU metres.

    Unless ``mode`` is ``"none"`` (identity), the model is first levelled: rotated about the
    centroid of its camera centres so that the cameras' mean up is ``+Z``, and moved so that
    centroid is at the origin. Then, in order of preference:

    * ``"gps"`` result: with GPS in at least ``min_gps`` registered photos, spread out
      horizontally, and a 4-DoF fit (:func:`fit_gps`) whose relative scale uncertainty is at
      most ``max_scale_uncertainty``: the model in ENU metres around the GPS fix of the first
      photo (in ``names`` order) that has one. A fix without stated accuracy is taken at
      ``default_accuracy_m``. Where ``scale_distance`` is also given, a note compares it with
      the GPS scale (GPS is kept).
    * ``"distance"``: with ``scale_distance = (name_a, name_b, metres)`` (and GPS unused),
      the levelled model scaled about the origin so those two cameras' centres are ``metres``
      apart.
    * ``"upright"``: levelled only, unscaled.

    Every reason GPS was not used goes into ``notes``, with numbers. ``mode="gps"`` differs from
    ``"auto"`` only in raising where fewer than ``min_gps`` photos carry GPS; a fit too uncertain
    to trust still falls back (to ``"distance"`` or ``"upright"``) with a note rather than
    failing, since the photos' GPS did what it could and the level model is still of use.

    Args:
        names: (N,) the registered photos, unique.
        rotations: (N, 3, 3) world-to-camera rotations; ``translations`` (N, 3).
        gps: ``{name: fix}``; names not in ``names`` are ignored.

    Raises:
        InputError: an unknown mode, ``mode="gps"`` with too few photos carrying GPS, a bad
            ``scale_distance`` (unknown photo, non-positive distance, coincident cameras) or a
            bad ``min_gps`` / ``max_scale_uncertainty``.
        ValueError: arrays of the wrong shapes, or duplicate names.
    """
    if mode not in GEOREFERENCE_MODES:
        raise InputError(f"unknown georeference mode {mode!r}; choose one of {', '.join(GEOREFERENCE_MODES)}")
    if min_gps < 2:
        raise InputError(f"min_gps must be at least 2, got {min_gps}")
    if not max_scale_uncertainty > 0:
        raise InputError(f"max_scale_uncertainty must be positive, got {max_scale_uncertainty}")
    names = list(names)
    rotations = np.asarray(rotations, dtype=np.float64)
    translations = np.asarray(translations, dtype=np.float64)
    if rotations.shape != (len(names), 3, 3) or translations.shape != (len(names), 3):
        raise ValueError(
            f"georeference needs rotations (N, 3, 3) and translations (N, 3) for N = {len(names)} names, "
            f"got {rotations.shape} and {translations.shape}"
        )
    if len(set(names)) != len(names):
        raise ValueError("georeference: the names are not unique")
    if len(names) == 0:
        raise ValueError("georeference needs at least one camera")

    ups = camera_ups(rotations)
    agreement = float(np.linalg.norm(ups.mean(axis=0)))
    if agreement < MIN_UP_AGREEMENT:
        # the cameras roll round the object (a ring over the top): their mean up says nothing
        record = {"mode": "none", "up_agreement": round(agreement, 4), "gps_photos": len(gps), "gps_used": 0,
                  "scale": 1.0, "note": f"the cameras' up directions disagree (their mean is {agreement:.2f} long, "
                                         "1 when all agree), so the model is left in the frame structure from "
                                         "motion gave it"}
        if mode == "gps":
            raise InputError(f"--georeference gps: {record['note']}; GPS alone cannot level it")
        return Georeference(_identity(), "none", record, [record["note"]])
    up = cameras_up(rotations)
    with_gps = [i for i, name in enumerate(names) if name in gps]
    record: dict = {
        "mode": "none",
        "up_agreement": round(agreement, 4),
        "up_tilt_deg": float(_angle_deg(up, _Z)),
        "up_tilt_after_deg": float(_angle_deg(up, _Z)),
        "cameras_up_spread_deg": float(np.median(_angle_deg(ups, up))),
        "gps_photos": len(with_gps),
        "gps_used": 0,
        "origin": None,
        "scale": 1.0,
        "scale_uncertainty": None,
        "residual_rms_m": None,
        "spread_m": None,
        "note": None,
    }
    if mode == "none":
        return Georeference(_identity(), "none", record, [])

    _check_scale_distance(names, scale_distance)
    if mode == "gps" and len(with_gps) < min_gps:
        raise InputError(
            f"georeference mode 'gps' needs GPS in at least {min_gps} registered photos; "
            f"{len(with_gps)} of {len(names)} carry it"
        )

    centres = camera_centers(rotations, translations)
    upright = upright_rotation(up)
    level = Similarity(1.0, upright, -upright @ centres.mean(axis=0))
    levelled = level.apply(centres)
    if scale_distance is not None:
        apart = float(
            np.linalg.norm(levelled[names.index(scale_distance[0])] - levelled[names.index(scale_distance[1])])
        )
        if apart <= 1e-9 * float(np.abs(levelled).max()) or apart == 0:
            raise InputError(
                f"cannot scale by a distance: the cameras of {scale_distance[0]!r} and {scale_distance[1]!r} coincide"
            )
    notes: list[str] = []
    result, result_mode = level, "upright"
    fit, reason = _try_gps(names, levelled, gps, with_gps, min_gps, max_scale_uncertainty, default_accuracy_m, record)
    if fit is not None:
        result, result_mode = _compose(fit.similarity, level), "gps"
        if scale_distance is not None:
            a, b = names.index(scale_distance[0]), names.index(scale_distance[1])
            measured = fit.similarity.scale * float(np.linalg.norm(levelled[a] - levelled[b]))
            notes.append(
                f"GPS scale kept: it puts {scale_distance[0]} and {scale_distance[1]} {measured:.3g} m apart, "
                f"against the {scale_distance[2]:.3g} m given"
            )
    elif scale_distance is not None:
        name_a, name_b, metres = scale_distance
        result = _compose(Similarity(metres / apart, np.eye(3), np.zeros(3)), level)
        result_mode = "distance"
        notes.append(f"{reason}; the model is upright and scaled by the {metres:g} m between {name_a} and {name_b}")
    else:
        notes.append(f"{reason}; the model is upright but unscaled")

    after_up = cameras_up(rotations @ result.rotation.T)
    record.update(
        mode=result_mode,
        up_tilt_after_deg=float(_angle_deg(after_up, _Z)),
        scale=float(result.scale),
        note="; ".join(notes) if notes else None,
    )
    return Georeference(result, result_mode, record, notes)


def _try_gps(
    names: list[str],
    levelled: np.ndarray,
    gps: Mapping[str, GpsFix],
    with_gps: list[int],
    min_gps: int,
    max_scale_uncertainty: float,
    default_accuracy_m: float,
    record: dict,
) -> tuple[GpsFit | None, str | None]:
    """``(fit, None)`` where the GPS fit of :func:`georeference` is usable, else ``(None, why)``;
    fills the GPS fields of ``record``."""
    if len(with_gps) == 0:
        return None, "no registered photo carries GPS"
    if len(with_gps) < min_gps:
        return None, f"only {len(with_gps)} of {len(names)} registered photos carry GPS (need {min_gps})"
    fixes = [gps[names[i]] for i in with_gps]
    origin = fixes[0]
    enu = enu_from_gps(fixes, origin)
    stated = np.array([np.nan if f.accuracy_m is None else f.accuracy_m for f in fixes])
    accuracy = np.where(np.isfinite(stated) & (stated > 0), stated, default_accuracy_m)
    horizontal = enu[:, :2] - enu[:, :2].mean(axis=0)
    if float(np.sqrt(np.mean(np.sum(horizontal**2, axis=1)))) < 1e-3:
        return None, f"all {len(fixes)} GPS fixes are at one place, so they give no scale or heading"
    centres = levelled[with_gps]
    if float(np.abs(centres - centres.mean(axis=0)).max()) <= 1e-12 * max(1.0, float(np.abs(centres).max())):
        return None, "the cameras with GPS all sit at one place in the model"
    fit = fit_gps(centres, enu, accuracy)
    record.update(
        scale_uncertainty=_finite_or_none(fit.scale_uncertainty),
        residual_rms_m=fit.residual_rms_m,
        spread_m=fit.spread_m,
    )
    defaulted = int(np.sum(~(np.isfinite(stated) & (stated > 0))))
    accuracy_text = f"accuracy {_range_text(accuracy)}"
    if defaulted:
        accuracy_text += f" ({defaulted} taken as {default_accuracy_m:g} m: none stated)"
    if not fit.scale_uncertainty <= max_scale_uncertainty:
        sigma_text = (
            "no positive scale"
            if not math.isfinite(fit.scale_uncertainty)
            else f"scale +-{100 * fit.scale_uncertainty:.0f} %"
        )
        return None, (
            f"GPS cannot fix the scale: {accuracy_text} against {fit.spread_m:.3g} m of spread in the GPS positions "
            f"({sigma_text}, more than +-{100 * max_scale_uncertainty:.0f} %)"
        )
    record.update(
        gps_used=fit.used,
        origin={
            "photo": names[with_gps[0]],
            "latitude": origin.latitude,
            "longitude": origin.longitude,
            "altitude": origin.altitude,
        },
    )
    return fit, None


def describe_frame(record: Mapping) -> list[str]:
    """What a georeference ``record`` (:attr:`Georeference.record`) says of the model's frame, as
    short lines for a file's header (a PLY comment each)."""
    mode = record.get("mode")
    if mode == "gps":
        origin = record["origin"]
        altitude = "" if origin.get("altitude") is None else f" altitude {origin['altitude']:.2f} m"
        uncertainty = record.get("scale_uncertainty")
        lines = [f"frame: metres, east-north-up (x east, y north, z up) around WGS84 latitude {origin['latitude']:.7f} "
                 f"longitude {origin['longitude']:.7f}{altitude} (GPS of {origin.get('photo')})",
                 f"georeference: {record.get('gps_used')} GPS fixes, scale uncertainty "
                 f"{'unknown' if uncertainty is None else f'{100 * uncertainty:.1f} %'}, residual "
                 f"{record.get('residual_rms_m', 0.0):.2f} m RMS"]
    elif mode == "distance":
        lines = ["frame: metres (scaled by a known distance between two cameras), z up"]
    elif mode == "upright":
        lines = ["frame: upright (z up, from the cameras), arbitrary units"]
    else:
        lines = ["frame: as structure from motion left it (arbitrary orientation and units)"]
    return lines
