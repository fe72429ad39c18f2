"""Training curves as a PNG, drawn with OpenCV from the run's JSONL log."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.io.atomic import atomic_path, write_failed

_COLOURS = [(200, 80, 30), (40, 160, 40), (30, 30, 200), (160, 40, 160), (0, 140, 200), (90, 90, 90)]


def read_log(path: str | Path) -> list[dict]:
    """The records of a JSONL log (a torn last line, from a killed run, is skipped)."""
    records = []
    for line in Path(path).read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def _panel(series: dict[str, tuple[list[float], list[float]]], title: str, size: tuple[int, int],
           log_y: bool = False) -> np.ndarray:
    """One white panel (height, width) with axes, ticks, a legend and a polyline per series."""
    height, width = size
    panel = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 70, 140, 30, 40  # the legend sits in the right margin
    cv2.putText(panel, title, (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    points = [(x, y) for xs, ys in series.values() for x, y in zip(xs, ys) if math.isfinite(y) and (y > 0 or not log_y)]
    if not points:
        cv2.putText(panel, "no data yet", (left, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (120, 120, 120), 1)
        return panel
    fy = (lambda v: math.log10(v)) if log_y else (lambda v: v)
    x_lo, x_hi = min(p[0] for p in points), max(p[0] for p in points)
    y_lo, y_hi = min(fy(p[1]) for p in points), max(fy(p[1]) for p in points)
    x_hi = x_hi if x_hi > x_lo else x_lo + 1
    pad = (y_hi - y_lo) * 0.05 or 0.5
    y_lo, y_hi = y_lo - pad, y_hi + pad

    def to_px(x: float, y: float) -> tuple[int, int]:
        px = left + (x - x_lo) / (x_hi - x_lo) * (width - left - right)
        py = height - bottom - (fy(y) - y_lo) / (y_hi - y_lo) * (height - top - bottom)
        return int(round(px)), int(round(py))

    cv2.rectangle(panel, (left, top), (width - right, height - bottom), (0, 0, 0), 1)
    for k in range(5):
        yv = y_lo + (y_hi - y_lo) * k / 4
        py = int(round(height - bottom - k / 4 * (height - top - bottom)))
        cv2.line(panel, (left - 4, py), (left, py), (0, 0, 0), 1)
        label = f"{10 ** yv:.3g}" if log_y else f"{yv:.3g}"
        cv2.putText(panel, label, (4, py + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        xv = x_lo + (x_hi - x_lo) * k / 4
        px = int(round(left + k / 4 * (width - left - right)))
        cv2.line(panel, (px, height - bottom), (px, height - bottom + 4), (0, 0, 0), 1)
        cv2.putText(panel, f"{xv:.0f}", (px - 12, height - bottom + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
    cv2.putText(panel, "step", (width // 2, height - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for number, (name, (xs, ys)) in enumerate(series.items()):
        colour = _COLOURS[number % len(_COLOURS)]
        pts = [to_px(x, y) for x, y in zip(xs, ys) if math.isfinite(y) and (y > 0 or not log_y)]
        if len(pts) > 1:
            cv2.polylines(panel, [np.array(pts, np.int32)], False, colour, 2, cv2.LINE_AA)
        elif pts:
            cv2.circle(panel, pts[0], 3, colour, -1)
    for number, name in enumerate(series):
        colour = _COLOURS[number % len(_COLOURS)]
        ly = top + 12 + 16 * number
        cv2.line(panel, (width - right + 8, ly - 4), (width - right + 26, ly - 4), colour, 2)
        cv2.putText(panel, name, (width - right + 30, ly), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    return panel


def _series(records: list[dict], kind: str, keys: list[str]) -> dict[str, tuple[list[float], list[float]]]:
    out = {}
    for key in keys:
        rows = [(r["step"], float(r[key])) for r in records if r.get("kind") == kind and key in r]
        if rows:
            out[key] = ([s for s, _ in rows], [v for _, v in rows])
    return out


def plot_curves(log_path: str | Path, out_path: str | Path, size: tuple[int, int] = (300, 560)) -> Path:
    """Draw the training loss (total and per stage), the validation loss and the validation
    depth accuracy of a run's ``log.jsonl`` into ``out_path`` (PNG); return ``out_path``."""
    records = read_log(log_path)
    stages = [f"loss_stage{s}" for s in range(1, 5)]
    train = _panel(_series(records, "train", ["loss", *stages]), "training loss (cross entropy)", size, log_y=True)
    val_loss = _panel(_series(records, "val", ["loss", *stages]), "validation loss", size, log_y=True)
    accuracy = _panel(_series(records, "val", ["within_1pct", "within_2pct", "within_2", "within_8"]),
                      "validation: share of pixels within", size)
    error = _panel(_series(records, "val", ["rel_error"]), "validation: mean relative depth error", size, log_y=True)
    image = np.concatenate([np.concatenate([train, val_loss], 1), np.concatenate([accuracy, error], 1)], 0)
    out_path = Path(out_path)
    with atomic_path(out_path) as tmp:
        if not cv2.imwrite(str(tmp), image):
            raise write_failed(out_path)
    return out_path
