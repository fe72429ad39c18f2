"""Error-coloured clouds of a DTU evaluation, in the colours of the benchmark's BaseEval2Obj_web.m.

Counted points (prediction in the observation mask, stl above the ground plane) run from white
(distance 0) to red (``max_error`` and beyond); points the metric leaves out run from blue to
green over the same range.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from etmvs_cli.io.ply import write_ply

WHITE, RED, BLUE, GREEN = (np.array(c, dtype=np.float64) for c in ((1, 1, 1), (1, 0, 0), (0, 0, 1), (0, 1, 0)))


def error_colors(distances: np.ndarray, counted: np.ndarray, max_error: float = 10.0) -> np.ndarray:
    """RGB (N, 3) uint8 for ``distances`` (N,) and the ``counted`` (N,) bool mask."""
    alpha = (np.minimum(distances, max_error) / max_error)[:, None]
    colours = np.where(counted[:, None], RED * alpha + WHITE * (1 - alpha), GREEN * alpha + BLUE * (1 - alpha))
    return np.round(colours * 255).astype(np.uint8)


def write_error_clouds(vis_dir: str | Path, evaluation, max_error: float = 10.0) -> tuple[Path, Path]:
    """Write ``pred2stl_SSS.ply`` (thinned prediction coloured by its distance to the stl) and
    ``stl2pred_SSS.ply`` (the stl by its distance to the prediction) for a
    :class:`~etmvs_cli.evaluation.dtu.ScanEvaluation`; return their paths."""
    vis_dir = Path(vis_dir)
    scan = evaluation.metrics.scan
    pred_path = vis_dir / f"pred2stl_{scan:03d}.ply"
    stl_path = vis_dir / f"stl2pred_{scan:03d}.ply"
    write_ply(pred_path, evaluation.pred_points,
              error_colors(evaluation.pred_distances, evaluation.pred_counted, max_error))
    write_ply(stl_path, evaluation.stl_points,
              error_colors(evaluation.stl_distances, evaluation.stl_counted, max_error))
    return pred_path, stl_path
