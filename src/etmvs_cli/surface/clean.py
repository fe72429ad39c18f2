"""Leave out what the Poisson solve invented: faces far from every fused point (the "bubbles" that
sky and background leave, and the closing surface behind an object) and small disconnected
pieces.

"Far" is measured in median point spacings (the median distance of a fused point to its nearest
neighbour), so that the rule does not depend on the scene's units or on how dense the cloud is.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np

from etmvs_cli.errors import EmptyResultError, InputError

if TYPE_CHECKING:
    import open3d as o3d

#: points sampled for the median spacing and surface samples for the far-area share
SPACING_SAMPLE = 20_000
AREA_SAMPLES = 200_000
#: the cells that order the queries span this many times the distance searched (about 16 point
#: spacings across: a few hundred points of a surface)
ORDER_CELL_SPACINGS = 4.0


@dataclass
class CleanOptions:
    """- ``far_spacings``: remove faces whose centre is farther than this many median point
      spacings from every fused point (0 keeps them all).
    - ``min_piece_share``: remove connected pieces with fewer faces than this share of the
      largest piece (0 keeps them all).
    """

    far_spacings: float = 4.0
    min_piece_share: float = 0.01

    def validate(self) -> None:
        if not self.far_spacings >= 0:
            raise InputError(f"--mesh-far must be 0 or more point spacings, got {self.far_spacings}")
        if not 0.0 <= self.min_piece_share < 1.0:
            raise InputError(f"--mesh-min-piece must be in [0, 1), got {self.min_piece_share}")


@dataclass
class CleanReport:
    """Faces before, removed by each rule, and the median point spacing (scene units)."""

    faces_before: int
    far_faces: int
    small_piece_faces: int
    faces_after: int
    point_spacing: float

    def as_dict(self) -> dict:
        return asdict(self)


def describe_clean(record: dict) -> str:
    """What a mesh clean-up record (``summary.json``'s ``mesh.clean``) says, in one line."""
    trimmed = f"{record['trimmed_vertices']:,} low-density vertices, " if "trimmed_vertices" in record else ""
    masked = f", {record['outside_mask_faces']:,} outside the masks" if "outside_mask_faces" in record else ""
    return (f"{trimmed}{record['far_faces']:,} faces far from every point and {record['small_piece_faces']:,} "
            f"in small pieces{masked} removed; area far from the points {record['far_area_share_before']:.1%} -> "
            f"{record['far_area_share_after']:.1%}")


class PointIndex:
    """Nearest-neighbour queries on a fused cloud ``points`` (N, 3), through
    :mod:`etmvs_cli.evaluation.neighbours` (queries in spatial order, spread over the threads)."""

    def __init__(self, points: np.ndarray):
        from etmvs_cli.evaluation.neighbours import build_tree

        if len(points) < 2:
            raise EmptyResultError(f"cannot measure distances to {len(points)} points")
        self.points = np.asarray(points, np.float64)
        self.tree = build_tree(self.points)

    def median_spacing(self, sample: int = SPACING_SAMPLE, seed: int = 0) -> float:
        """Median distance of a point to its nearest other point (over a seeded sample)."""
        rng = np.random.default_rng(seed)
        chosen = self.points if len(self.points) <= sample else self.points[rng.choice(len(self.points), sample, replace=False)]
        distances, _ = self.tree.query(chosen, k=2, workers=-1)
        return float(np.median(distances[:, 1]))

    def farther_than(self, query: np.ndarray, distance: float) -> np.ndarray:
        """(M, 3) -> (M,) bool: no point within ``distance``. The search stops at ``distance``,
        so that queries far from every point (the bubbles) cost little."""
        from etmvs_cli.evaluation.neighbours import nearest_distances

        # cells of a few hundred points order the queries; the bound is just past ``distance``,
        # so that a point at exactly ``distance`` is found and counts as near, as with an exact search
        bound = float(np.nextafter(distance, np.inf))
        nearest = nearest_distances(np.asarray(query, np.float64), self.tree, bound, order_cell=ORDER_CELL_SPACINGS * distance)
        return nearest > distance


def far_area_share(vertices: np.ndarray, triangles: np.ndarray, index: PointIndex, distance: float,
                   samples: int = AREA_SAMPLES, seed: int = 0) -> float:
    """Share of the surface area of a mesh (``vertices`` (V, 3), ``triangles`` (F, 3)) farther
    than ``distance`` from every point of ``index``, estimated from ``samples`` points drawn
    uniformly over the area (seeded)."""
    corners = np.asarray(vertices, np.float64)[np.asarray(triangles)]
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    if len(areas) == 0 or areas.sum() <= 0:
        return 0.0
    rng = np.random.default_rng(seed)
    faces = rng.choice(len(areas), samples, p=areas / areas.sum())
    a, b = rng.random(samples), rng.random(samples)
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    picked = corners[faces]
    where = picked[:, 0] + a[:, None] * (picked[:, 1] - picked[:, 0]) + b[:, None] * (picked[:, 2] - picked[:, 0])
    return float(np.mean(index.farther_than(where, distance)))


def clean_mesh(mesh: o3d.geometry.TriangleMesh, index: PointIndex, options: CleanOptions | None = None,
               spacing: float | None = None) -> tuple[o3d.geometry.TriangleMesh, CleanReport]:
    """Remove, in place and in this order, the faces far from every point of ``index`` and the
    small pieces (see :class:`CleanOptions`); returns the mesh and what each rule removed.
    ``spacing``: the median point spacing, when the caller has it already."""
    options = options or CleanOptions()
    options.validate()
    spacing = index.median_spacing() if spacing is None else spacing
    triangles = np.asarray(mesh.triangles)
    before = len(triangles)
    far = np.zeros(before, dtype=bool)
    if options.far_spacings > 0 and before:
        centres = np.asarray(mesh.vertices)[triangles].mean(axis=1)
        far = index.farther_than(centres, options.far_spacings * spacing)
    mesh.remove_triangles_by_mask(far)
    small = 0
    if options.min_piece_share > 0 and len(mesh.triangles):
        pieces, piece_faces, _ = mesh.cluster_connected_triangles()
        piece_faces = np.asarray(piece_faces)
        too_small = piece_faces[np.asarray(pieces)] < options.min_piece_share * piece_faces.max()
        small = int(too_small.sum())
        mesh.remove_triangles_by_mask(too_small)
    mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) == 0:
        raise EmptyResultError("the mesh clean-up left no face; try a larger --mesh-far or --mesh-far 0")
    report = CleanReport(faces_before=before, far_faces=int(far.sum()), small_piece_faces=small,
                         faces_after=len(mesh.triangles), point_spacing=spacing)
    return mesh, report
