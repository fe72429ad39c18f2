"""Spatial tiles of a scene: a k-d split of space sized by a point budget.

A :class:`TilePlan` cuts all of space (not only the scene's bounding box) into boxes with
axis-aligned planes, so that every point falls in exactly one tile: a point on a plane goes to
the upper side. The plan is made from a weighted sample of the points to come (each sample point
stands for ``weight`` points), splitting the heaviest box at its weighted median along its
longest side until every tile holds at most the budget. With a voxel size the planes lie on the
voxel grid's cell boundaries and points are assigned by their cell, so voxel de-duplication
(:mod:`etmvs_cli.fusion.voxel`) never sees a cell cut in two.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.fusion.voxel import voxel_keys

#: deepest split: 2^24 tiles, far beyond any budget that makes sense
MAX_DEPTH = 24


@dataclass
class TilePlan:
    """A k-d tree over space. Internal node ``i`` splits on ``axis[i]`` at ``split[i]`` (in voxel
    cells where ``voxel`` > 0, else in world units); ``below[i]`` and ``above[i]`` are its
    children, a child ``c < 0`` being the tile ``-c - 1``. No internal node: one tile."""

    axis: list[int]
    split: list[float]
    below: list[int]
    above: list[int]
    num_tiles: int
    voxel: float = 0.0

    def coordinates(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float64: what the planes are compared with, world coordinates or voxel cells."""
        if self.voxel > 0:
            return voxel_keys(points, self.voxel)
        return np.asarray(points, dtype=np.float64).reshape(-1, 3)

    def assign(self, points: np.ndarray) -> np.ndarray:
        """(N,) int64: the tile of each of ``points`` (N, 3)."""
        coords = self.coordinates(points)
        tile = np.zeros(len(coords), dtype=np.int64)
        if not self.axis:
            return tile
        axis, split = np.asarray(self.axis), np.asarray(self.split, dtype=np.float64)
        below, above = np.asarray(self.below), np.asarray(self.above)
        active = np.arange(len(coords))
        node = np.zeros(len(coords), dtype=np.int64)
        while active.size:
            at = node[active]
            child = np.where(coords[active, axis[at]] < split[at], below[at], above[at])
            leaf = child < 0
            tile[active[leaf]] = -child[leaf] - 1
            active = active[~leaf]
            node[active] = child[~leaf]
        return tile

    def bounds(self) -> list[tuple[list[float], list[float]]]:
        """Each tile's box as (lower, upper) world corners; the outer tiles reach infinity."""
        boxes: list[tuple[list[float], list[float]]] = [([], [])] * self.num_tiles
        scale = self.voxel if self.voxel > 0 else 1.0

        def walk(child: int, lower: list[float], upper: list[float]) -> None:
            if child < 0:
                boxes[-child - 1] = (lower, upper)
                return
            axis, value = self.axis[child], self.split[child] * scale
            walk(self.below[child], lower, upper[:axis] + [min(upper[axis], value)] + upper[axis + 1:])
            walk(self.above[child], lower[:axis] + [max(lower[axis], value)] + lower[axis + 1:], upper)

        walk(0 if self.axis else -1, [-np.inf] * 3, [np.inf] * 3)
        return boxes

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, document: dict) -> TilePlan:
        return cls(**{key: document[key] for key in ("axis", "split", "below", "above", "num_tiles", "voxel")})


def plan_tiles(samples: np.ndarray, weights: np.ndarray, budget: float, voxel: float = 0.0) -> TilePlan:
    """Split space until no tile's expected points (the sum of its samples' ``weights`` (N,))
    exceed ``budget``; ``samples`` (N, 3). A box whose samples cannot be split further (one
    point, or all in one voxel cell) stays one tile."""
    if budget <= 0:
        raise InputError(f"the points per tile must be positive, got {budget}")
    plan = TilePlan(axis=[], split=[], below=[], above=[], num_tiles=0, voxel=float(voxel))
    coords = plan.coordinates(np.asarray(samples).reshape(-1, 3))
    weights = np.asarray(weights, dtype=np.float64).reshape(-1)

    def build(index: np.ndarray, depth: int) -> int:
        """The child id of the subtree over ``coords[index]``."""
        total = weights[index].sum()
        cut = _median_cut(coords[index], weights[index], integer=voxel > 0) if total > budget and depth < MAX_DEPTH \
            else None
        if cut is None:
            plan.num_tiles += 1
            return -plan.num_tiles
        axis, value = cut
        node = len(plan.axis)
        plan.axis.append(axis)
        plan.split.append(value)
        plan.below.append(0)
        plan.above.append(0)
        lower = coords[index, axis] < value
        plan.below[node] = build(index[lower], depth + 1)
        plan.above[node] = build(index[~lower], depth + 1)
        return node

    build(np.arange(len(coords)), 0)
    return plan


def _median_cut(coords: np.ndarray, weights: np.ndarray, integer: bool) -> tuple[int, float] | None:
    """The axis of the longest side of ``coords`` (M, 3) and its weighted median, a plane with
    samples on both sides (a whole number with ``integer``); None where there is none."""
    extent = coords.max(axis=0) - coords.min(axis=0)
    for axis in np.argsort(-extent, kind="stable"):
        if extent[axis] <= 0:
            return None
        order = np.argsort(coords[:, axis], kind="stable")
        values = coords[order, axis]
        cumulative = np.cumsum(weights[order])
        value = float(values[np.searchsorted(cumulative, cumulative[-1] / 2)])
        if integer:
            value = float(np.floor(value))
        if value <= values[0]:  # nothing would lie below: cut above the lowest value instead
            above = values[values > values[0]]
            value = float(np.ceil(above[0]) if integer else above[0])
        if values[0] < value <= values[-1]:
            return int(axis), value
    return None


def box_seen_by(lower: np.ndarray, upper: np.ndarray, intrinsic: np.ndarray, extrinsic: np.ndarray,
                height: int, width: int) -> bool:
    """Whether a camera (``intrinsic`` (3, 3), ``extrinsic`` (4, 4) world-to-camera) may see a
    point of the finite box ``lower``-``upper`` (3,) inside its ``height x width`` image. Errs
    towards True: False only where the box lies wholly behind the camera or wholly beside the
    image."""
    corners = np.array(np.meshgrid(*zip(lower, upper), indexing="ij")).reshape(3, -1).T
    camera = corners @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    depth = camera[:, 2]
    if (depth <= 0).all():
        return False
    if (depth <= 0).any():  # the box straddles the camera plane: its projection is unbounded
        return True
    image = camera @ intrinsic.T
    u, v = image[:, 0] / depth, image[:, 1] / depth
    margin = 1.0
    return not (u.max() < -margin or u.min() > width + margin or v.max() < -margin or v.min() > height + margin)
