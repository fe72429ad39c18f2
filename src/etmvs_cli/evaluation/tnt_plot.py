"""Pictures of a Tanks and Temples evaluation: the precision and recall curves, as a PNG drawn
with OpenCV, and the error-coloured clouds.

The curves are the toolbox's ``PR_<scene>_@d_th_0_<tau>.pdf``: the share of points (%) closer
than each distance, from 0 to 5 tau, precision in red, recall in blue, tau dashed. The clouds
are its ``<scene>.precision.ply`` and ``<scene>.recall.ply``: the evaluated points coloured by
their distance to the other cloud with matplotlib's ``hot_r`` (white at 0, through yellow and
red, to black at 3 tau and beyond).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.io.atomic import atomic_path
from etmvs_cli.io.ply import write_ply

RED, BLUE, BLACK, GREY = (40, 40, 220), (200, 80, 30), (0, 0, 0), (225, 225, 225)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def plot_name(scene: str, tau: float) -> str:
    """The toolbox's file name, with ``.png``: ``PR_Ignatius_@d_th_0_0030.png``."""
    return f"PR_{scene}_@d_th_0_{int(tau * 10000):04d}.png"


def draw_curves(result, size: tuple[int, int] = (480, 720)) -> np.ndarray:
    """An (H, W, 3) uint8 BGR image of ``result``'s curves (a :class:`~etmvs_cli.evaluation.tnt.TNTResult`)."""
    height, width = size
    left, right, top, bottom = 70, 130, 56, 50
    image = np.full((height, width, 3), 255, np.uint8)
    x_max = result.tau * (len(result.curve_distances) + 1) / 100

    def to_px(distance: float, percent: float) -> tuple[int, int]:
        px = left + distance / x_max * (width - left - right)
        py = height - bottom - percent / 100 * (height - top - bottom)
        return int(round(px)), int(round(py))

    for k in range(6):
        _, py = to_px(0, 20 * k)
        cv2.line(image, (left, py), (width - right, py), GREY, 1)
        cv2.putText(image, f"{20 * k}", (left - 34, py + 5), _FONT, 0.45, BLACK, 1, cv2.LINE_AA)
        px, _ = to_px(x_max * k / 5, 0)
        cv2.line(image, (px, top), (px, height - bottom), GREY, 1)
        cv2.putText(image, f"{x_max * k / 5:.4g}", (px - 18, height - bottom + 20), _FONT, 0.45, BLACK, 1, cv2.LINE_AA)
    cv2.rectangle(image, (left, top), (width - right, height - bottom), BLACK, 1)
    tau_px, _ = to_px(result.tau, 0)
    for y in range(top, height - bottom, 12):
        cv2.line(image, (tau_px, y), (tau_px, min(y + 6, height - bottom)), BLACK, 2)
    for curve, colour in ((result.precision_curve, RED), (result.recall_curve, BLUE)):
        points = np.array([to_px(d, 100 * c) for d, c in zip(result.curve_distances, curve)], np.int32)
        if len(points) > 1:
            cv2.polylines(image, [points], False, colour, 2, cv2.LINE_AA)
    title = f"Precision and Recall: {result.scene}, {100 * result.fscore:.2f} f-score (tau {result.tau:g})"
    cv2.putText(image, title, (left, 22), _FONT, 0.55, BLACK, 1, cv2.LINE_AA)
    cv2.putText(image, "metres", ((left + width - right) // 2 - 25, height - 12), _FONT, 0.5, BLACK, 1, cv2.LINE_AA)
    cv2.putText(image, "% of points", (6, top - 10), _FONT, 0.45, BLACK, 1, cv2.LINE_AA)
    for row, (name, colour) in enumerate((("precision", RED), ("recall", BLUE))):
        y = top + 20 + 20 * row
        cv2.line(image, (width - right + 10, y - 4), (width - right + 30, y - 4), colour, 2)
        cv2.putText(image, name, (width - right + 35, y), _FONT, 0.45, colour, 1, cv2.LINE_AA)
    return image


def write_curves(path: str | Path, result) -> Path:
    """Draw ``result``'s curves into the PNG ``path``, atomically; return ``path``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), draw_curves(result)):
            raise OSError(f"cannot write {path}")
    return path


def hot_r(values: np.ndarray) -> np.ndarray:
    """matplotlib's ``hot_r`` colour map: (N,) values in [0, 1] -> (N, 3) uint8 RGB."""
    x = 1.0 - np.clip(values, 0.0, 1.0)[:, None]
    rgb = np.clip((x - [0.0, 0.365079, 0.746032]) / [0.365079, 0.380953, 0.253968], 0.0, 1.0)
    rgb[:, 0] = 0.0416 + (1 - 0.0416) * rgb[:, 0]  # red starts from 0.0416 at the black end
    return np.round(rgb * 255).astype(np.uint8)


def write_error_clouds(vis_dir: str | Path, result) -> tuple[Path, Path]:
    """``<scene>.precision.ply`` and ``<scene>.recall.ply`` in ``vis_dir`` for a result evaluated
    with ``keep_distances``; returns their paths."""
    vis_dir = Path(vis_dir)
    paths = (vis_dir / f"{result.scene}.precision.ply", vis_dir / f"{result.scene}.recall.ply")
    for path, points, distances in ((paths[0], result.reconstruction_points, result.reconstruction_distances),
                                    (paths[1], result.ground_truth_points, result.ground_truth_distances)):
        write_ply(path, points, hot_r(distances / (3 * result.tau)))
    return paths
