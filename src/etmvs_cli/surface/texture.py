"""A texture for a mesh from the photos that made it: one photo per face, patches cut from the
photos and packed into one atlas.

Blending every view that sees a face blurs the texture (the poses and the surface are never
exact), so each face takes its colour from its best few photos, and its texture coordinates
from the best one, as in OpenMVS's TextureMesh and mvs-texturing (Waechter et al., ECCV 2014):

1. **View selection.** Each face is scored in every view that sees it whole (its corners inside
   the photo, its centre not hidden behind another face, looked at less obliquely than
   :data:`MAX_OBLIQUE_DEGREES`): the score is its projected area in pixels, which favours near,
   frontal and sharp views at once. The best :attr:`TextureOptions.candidates` views are kept.
2. **Label smoothing.** A few rounds in which each face takes, among its candidates, the view
   most of its neighbours use, unless its own score says otherwise: fewer, larger patches and
   fewer seams.
   (Before it, step 3's gains are found and a candidate whose colour is far from the others' is
   dropped: an occluder the mesh lacks.)
3. **Exposure levelling.** One gain per photo and colour channel, so that the same surface looks
   the same in every photo (least squares on the log colours of faces two photos both see):
   phone photos change exposure from shot to shot, and the seams would show it.
4. **Atlas.** Connected faces with the same view make a patch; its texture is the photo's
   bounding box of the patch (padded, so the seams do not bleed), all scaled by one factor so
   that the patches fill the texture, packed in shelves. Texture coordinates are the faces'
   projections into their photo, mapped into the atlas.
5. **Blend.** Each texel a face covers is repainted with the mean of the face's best few views
   (:attr:`TextureOptions.blend_views`), each weighing the same (or by its score, see
   :attr:`TextureOptions.blend_weights`). The surface is never exactly where the photos put it,
   and where it is off, a few views agree on a colour better than one: on photos held back from
   the texture this scores higher in PSNR and SSIM than the one view, at a small cost in
   sharpness; weighting by score lets the nearest photos, whose pixels a surface error shifts
   the most, outweigh the rest, and scores lower (docs/textured_model.md has the figures).

Faces no photo sees whole get one 2 x 2 texel cell each, in the mean colour of their corners
(the mesh's vertex colours, from the fused points) or grey.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import EmptyResultError, InputError
from etmvs_cli.surface.raycast import MeshRaycaster

MIN_TEXTURE_SIZE = 256
MAX_TEXTURE_SIZE = 16384
#: faces seen more obliquely than this from a view do not take their colour from it
MAX_OBLIQUE_DEGREES = 80.0
#: grey of the faces no photo sees
UNSEEN_GREY = 128
#: how the views blended into a texel weigh (see :class:`TextureOptions`)
BLEND_WEIGHTS = ("equal", "area")


@dataclass
class TextureOptions:
    """- ``size``: the atlas is ``size x size`` pixels (a power of two).
    - ``padding``: photo pixels kept around each patch, in the photo's pixels.
    - ``candidates``: best views kept per face, for the smoothing and the blend.
    - ``smooth_rounds``: rounds of label smoothing (0: each face keeps its best view).
    - ``level_exposure``: one gain per photo and channel (see the module's docstring).
    - ``fill``: share of the atlas the patches are first sized to cover.
    - ``max_colour_difference``: a face's candidate view whose colour differs from the median
      of its candidates by more than this (0-255) is dropped (0: none is).
    - ``blend_views``: each texel is the mean of its face's best views, this many at most (1:
      the patch's own photo alone, the sharpest and the most seams).
    - ``blend_weights``: ``"equal"`` (each of those views weighs the same) or ``"area"`` (each
      weighs its score, the face's projected area in it).
    """

    size: int = 4096
    padding: int = 2
    candidates: int = 16
    smooth_rounds: int = 5
    level_exposure: bool = True
    fill: float = 0.75
    max_colour_difference: float = 40.0
    blend_views: int = 16
    blend_weights: str = "equal"

    def validate(self) -> None:
        size = self.size
        if size < MIN_TEXTURE_SIZE or size > MAX_TEXTURE_SIZE or size & (size - 1):
            raise InputError(f"--texture-size must be a power of two from {MIN_TEXTURE_SIZE} to "
                             f"{MAX_TEXTURE_SIZE}, got {size}")
        needed = 4 * size * size * 3  # the atlas and the copies made while writing it
        available = _available_memory()
        if available is not None and needed > available:
            raise InputError(f"--texture-size {size} needs about {needed / 2**30:.1f} GiB and "
                             f"{available / 2**30:.1f} GiB are free; choose a smaller one")
        if self.blend_views < 1:
            raise InputError(f"--texture-views must be at least 1, got {self.blend_views}")
        if self.blend_weights not in BLEND_WEIGHTS:
            raise InputError(f"blend weights must be one of {', '.join(BLEND_WEIGHTS)}, not {self.blend_weights!r}")
        if self.blend_views > self.candidates:
            raise InputError(f"blending {self.blend_views} views needs as many candidates, not {self.candidates}")
        if self.padding < 0 or self.smooth_rounds < 0 or not 0 < self.fill <= 1 or self.max_colour_difference < 0:
            raise InputError("texture options out of range")


def _available_memory() -> int | None:
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


@dataclass
class TextureView:
    """One photo to take colours from: ``intrinsic`` (3, 3) for its ``width x height`` pixels,
    ``extrinsic`` (4, 4) world-to-camera, both in COLMAP's pixel convention (pixel (r, c) covers
    x in [c, c + 1), y in [r, r + 1))."""

    image_path: Path
    intrinsic: np.ndarray
    extrinsic: np.ndarray
    width: int
    height: int

    def load_rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB; :class:`InputError` if unreadable or not of the camera's size."""
        image = cv2.imread(str(self.image_path), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError("cannot read the image", self.image_path)
        if image.shape[:2] != (self.height, self.width):
            raise InputError(f"image is {image.shape[1]}x{image.shape[0]}, its camera says "
                             f"{self.width}x{self.height}", self.image_path)
        return image[:, :, ::-1]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world points -> ((N, 2) pixel coordinates x, y; (N,) depth)."""
        cam = points @ self.extrinsic[:3, :3].T + self.extrinsic[:3, 3]
        depth = cam[:, 2]
        pix = cam @ self.intrinsic.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return pix[:, :2] / pix[:, 2:3], depth

    @property
    def centre(self) -> np.ndarray:
        """(3,) the camera's centre in world coordinates."""
        rotation, translation = self.extrinsic[:3, :3], self.extrinsic[:3, 3]
        return -rotation.T @ translation


@dataclass
class TexturedMesh:
    """A mesh with one texture: ``vertices`` (V, 3) float64 and ``uvs`` (V, 2) float32 (glTF's
    convention: (0, 0) the texture's top-left corner, v down), ``triangles`` (F, 3) int64 into
    them, ``normals`` (V, 3) float32, ``texture`` (S, S, 3) uint8 RGB. Vertices are split where a
    surface point has two texture coordinates (patch borders)."""

    vertices: np.ndarray
    uvs: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    texture: np.ndarray


@dataclass
class TextureReport:
    faces: int
    unseen_faces: int
    patches: int
    views_used: int
    scale: float  # atlas pixels per photo pixel
    seconds: float

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class _Candidates:
    """The best views of each face: ``views`` (F, K) int64 (-1: none), ``scores`` (F, K) float64
    (projected area in pixels, 0 for none), ``colours`` (F, K, 3) float32 RGB at the face centre."""

    views: np.ndarray
    scores: np.ndarray
    colours: np.ndarray


def _face_geometry(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """-> (centres (F, 3), unit normals (F, 3))."""
    corners = vertices[triangles]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return corners.mean(axis=1), normals / np.maximum(length, 1e-30)


def score_views(vertices: np.ndarray, triangles: np.ndarray, views: Sequence[TextureView], keep: int,
                progress: Callable[[int, int], None] | None = None) -> _Candidates:
    """Each face's ``keep`` best views (see the module's docstring, step 1)."""
    faces = len(triangles)
    centres, normals = _face_geometry(vertices, triangles)
    raycaster = MeshRaycaster(vertices, triangles)
    best_views = np.full((faces, keep), -1, np.int64)
    best_scores = np.zeros((faces, keep))
    best_colours = np.zeros((faces, keep, 3), np.float32)
    min_cosine = np.cos(np.radians(MAX_OBLIQUE_DEGREES))
    for index, view in enumerate(views):
        pixels, depth = view.project(vertices)
        corners = pixels[triangles]  # (F, 3, 2)
        inside = ((depth[triangles] > 0).all(axis=1)
                  & (corners[..., 0] >= 0).all(axis=1) & (corners[..., 0] < view.width).all(axis=1)
                  & (corners[..., 1] >= 0).all(axis=1) & (corners[..., 1] < view.height).all(axis=1))
        to_camera = view.centre - centres
        distance = np.linalg.norm(to_camera, axis=1)
        cosine = np.abs(np.einsum("fc,fc->f", normals, to_camera)) / np.maximum(distance, 1e-30)
        candidate = np.flatnonzero(inside & (cosine > min_cosine))
        score = np.zeros(faces)
        if len(candidate):
            origin = np.broadcast_to(view.centre, (len(candidate), 3))
            hit_face, t = raycaster.first_hits(origin, centres[candidate] - view.centre)
            visible = (hit_face == candidate) | (t >= 1.0 - 1e-3)
            candidate = candidate[visible]
            edge_a = corners[candidate, 1] - corners[candidate, 0]
            edge_b = corners[candidate, 2] - corners[candidate, 0]
            score[candidate] = 0.5 * np.abs(edge_a[:, 0] * edge_b[:, 1] - edge_a[:, 1] * edge_b[:, 0])
        colours = np.zeros((faces, 3), np.float32)
        if len(candidate):
            image = view.load_rgb()
            centre_pixels = corners[candidate].mean(axis=1)
            column = np.clip(centre_pixels[:, 0].astype(np.int64), 0, view.width - 1)
            row = np.clip(centre_pixels[:, 1].astype(np.int64), 0, view.height - 1)
            colours[candidate] = image[row, column]
        all_views = np.concatenate([best_views, np.where(score > 0, index, -1)[:, None]], axis=1)
        all_scores = np.concatenate([best_scores, score[:, None]], axis=1)
        all_colours = np.concatenate([best_colours, colours[:, None]], axis=1)
        order = np.argsort(-all_scores, axis=1, kind="stable")[:, :keep]
        best_views = np.take_along_axis(all_views, order, axis=1)
        best_scores = np.take_along_axis(all_scores, order, axis=1)
        best_colours = np.take_along_axis(all_colours, order[..., None], axis=1)
        if progress is not None:
            progress(index + 1, len(views))
    return _Candidates(best_views, best_scores, best_colours)


def face_adjacency(triangles: np.ndarray) -> np.ndarray:
    """(F, 3) -> (P, 2) pairs of faces that share an edge, each pair once."""
    edges = np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    owner = np.repeat(np.arange(len(triangles)), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    edges, owner = edges[order], owner[order]
    same = (edges[1:] == edges[:-1]).all(axis=1)
    return np.stack([owner[:-1][same], owner[1:][same]], axis=1)


def smooth_labels(candidates: _Candidates, pairs: np.ndarray, rounds: int) -> np.ndarray:
    """Each face's view after ``rounds`` of smoothing (step 2): (F,) int64, -1 where none."""
    views, scores = candidates.views, candidates.scores
    labels = views[:, 0].copy()
    if rounds == 0 or len(pairs) == 0:
        return labels
    faces = len(labels)
    valid = views >= 0
    own = scores / np.maximum(scores[:, :1], 1e-30)  # 1 for the best view, less for the others
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])
    for _ in range(rounds):
        votes = np.stack([np.bincount(a, weights=labels[b] == views[a, k], minlength=faces)
                          for k in range(views.shape[1])], axis=1)
        gain = np.where(valid, votes + own, -np.inf)
        labels = np.where(valid[:, 0], np.take_along_axis(views, gain.argmax(axis=1)[:, None], axis=1)[:, 0], -1)
    return labels


def exposure_gains(candidates: _Candidates, num_views: int, prior: float = 1e-3) -> np.ndarray:
    """(num_views, 3) per-photo, per-channel gains (step 3): the least-squares solution of
    ``log c_a + g_a = log c_b + g_b`` over the faces that photos a and b both see, with a pull
    ``prior`` (per photo) towards gain 1, and the gains' geometric mean fixed at 1."""
    views, colours = candidates.views, candidates.colours
    usable = (colours > 8) & (colours < 247)
    rows_a, rows_b, diffs = [], [], []
    for first in range(views.shape[1]):
        for second in range(first + 1, views.shape[1]):
            both = (views[:, first] >= 0) & (views[:, second] >= 0)
            both &= usable[:, first].all(axis=1) & usable[:, second].all(axis=1)
            rows_a.append(views[both, first])
            rows_b.append(views[both, second])
            diffs.append(np.log(colours[both, second]) - np.log(colours[both, first]))
    a, b = np.concatenate(rows_a), np.concatenate(rows_b)
    diff = np.concatenate(diffs) if diffs else np.zeros((0, 3))
    gains = np.ones((num_views, 3))
    if len(a) == 0:
        return gains
    # normal equations of sum (g_a - g_b - d)^2 + prior * count_v * g_v^2
    counts = np.bincount(a, minlength=num_views) + np.bincount(b, minlength=num_views)
    normal = np.diag(counts.astype(np.float64) * (1.0 + prior))
    np.add.at(normal, (a, b), -1.0)
    np.add.at(normal, (b, a), -1.0)
    normal += np.eye(num_views) * 1e-9
    for channel in range(3):
        rhs = np.bincount(a, weights=diff[:, channel], minlength=num_views) - np.bincount(
            b, weights=diff[:, channel], minlength=num_views)
        log_gain = np.linalg.solve(normal, rhs)
        seen = counts > 0
        log_gain[seen] -= log_gain[seen].mean()
        gains[:, channel] = np.exp(np.where(seen, log_gain, 0.0))
    return gains


def drop_outliers(candidates: _Candidates, gains: np.ndarray, max_difference: float) -> _Candidates:
    """Candidates whose colour (after the exposure ``gains`` (num_views, 3)) differs from the
    median of the face's candidates by more than ``max_difference`` (mean over the channels,
    0-255) are dropped, where a face has three candidates or more: what one photo sees and the
    others do not is an occluder the mesh lacks (a branch, a passer-by), not the surface."""
    views, scores = candidates.views.copy(), candidates.scores.copy()
    valid = views >= 0
    colours = candidates.colours * gains[np.maximum(views, 0)]
    masked = np.where(valid[..., None], colours, np.nan)
    checked = valid.sum(axis=1) >= 3
    median = np.nanmedian(masked[checked], axis=1)  # (C, 3)
    difference = np.abs(masked[checked] - median[:, None]).mean(axis=2)
    outlier = np.zeros_like(valid)
    outlier[checked] = difference > max_difference
    views[outlier], scores[outlier] = -1, 0.0
    order = np.argsort(-scores, axis=1, kind="stable")
    return _Candidates(np.take_along_axis(views, order, axis=1), np.take_along_axis(scores, order, axis=1),
                       np.take_along_axis(candidates.colours, order[..., None], axis=1))


def _patches(labels: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(F,) view labels -> (F,) patch id: connected faces with the same label (unseen faces, -1,
    are one patch, the last)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    faces = len(labels)
    same = pairs[(labels[pairs[:, 0]] == labels[pairs[:, 1]]) & (labels[pairs[:, 0]] >= 0)]
    graph = coo_matrix((np.ones(len(same), np.int8), (same[:, 0], same[:, 1])), shape=(faces, faces))
    _, patch = connected_components(graph, directed=False)
    seen = labels >= 0
    _, patch[seen] = np.unique(patch[seen], return_inverse=True)
    patch[~seen] = patch[seen].max() + 1 if seen.any() else 0
    return patch


def _pack_shelves(widths: np.ndarray, heights: np.ndarray, size: int) -> np.ndarray | None:
    """Rectangles into a ``size x size`` square, tallest first, in rows: (N, 2) top-left (x, y),
    or None if they do not fit."""
    order = np.argsort(-heights, kind="stable")
    origins = np.zeros((len(widths), 2), np.int64)
    x = y = shelf = 0
    for index in order:
        w, h = int(widths[index]), int(heights[index])
        if x + w > size:
            x, y, shelf = 0, y + shelf, 0
        if w > size or y + h > size:
            return None
        origins[index] = (x, y)
        x += w
        shelf = max(shelf, h)
    return origins


@dataclass
class _Atlas:
    """Where each patch's photo box goes: ``box_low`` (P, 2) its top-left photo pixel and
    ``box_size`` (P, 2) its size there, ``size`` (P, 2) its size and ``origin`` (P, 2) its place
    in the atlas; ``unseen_grid``: (rows, columns) of the unseen faces' cells (the last patch)."""

    box_low: np.ndarray
    box_size: np.ndarray
    size: np.ndarray
    origin: np.ndarray
    scale: float
    unseen_grid: tuple[int, int] | None


def _layout(corner_pixels: np.ndarray, patch: np.ndarray, num_patches: int, unseen_count: int,
            options: TextureOptions) -> _Atlas:
    """Each patch's box in its photo (its corners' projections ``corner_pixels`` (F, 3, 2),
    padded), all scaled by one factor, as large as lets them fit the atlas."""
    flat_patch = np.repeat(patch, 3)
    flat = corner_pixels.reshape(-1, 2)
    low = np.full((num_patches, 2), np.inf)
    high = np.full((num_patches, 2), -np.inf)
    np.minimum.at(low, flat_patch, flat)
    np.maximum.at(high, flat_patch, flat)
    unseen_grid = None
    if unseen_count:  # one 2 x 2 cell per face, in a block of (rows, columns) cells, the last patch
        columns = int(np.ceil(np.sqrt(unseen_count)))
        unseen_grid = (-(-unseen_count // columns), columns)
        low[-1], high[-1] = 0, 2 * np.array(unseen_grid[::-1])
    box_low = np.floor(low).astype(np.int64) - options.padding
    box_size = np.maximum(np.ceil(high).astype(np.int64) + options.padding - box_low, 1)
    scale = min(1.0, np.sqrt(options.fill * options.size**2 / float(np.prod(box_size, axis=1).sum())))
    while scale > 1e-3:
        size = np.maximum(np.ceil(box_size * scale).astype(np.int64), 2)
        if unseen_grid is not None:
            size[-1] = 2 * unseen_grid[1], 2 * unseen_grid[0]
        origin = _pack_shelves(size[:, 0], size[:, 1], options.size)
        if origin is not None:
            return _Atlas(box_low, box_size, size, origin, float(scale), unseen_grid)
        scale *= 0.9
    raise InputError(f"{num_patches:,} patches do not fit a {options.size}-pixel texture; "
                     "choose a larger --texture-size or fewer --faces")


def _paint_patches(texture: np.ndarray, atlas: _Atlas, patch_view: np.ndarray, views: Sequence[TextureView],
                   gains: np.ndarray, padding: int) -> None:
    """Copy each patch's photo box (exposure-levelled) into its place in ``texture``."""
    border = padding + 1  # boxes reach up to ``padding`` pixels past the photo's edges
    for view_index in np.unique(patch_view[patch_view >= 0]):
        image = views[view_index].load_rgb().astype(np.float32) * gains[view_index]
        image = np.clip(image + 0.5, 0, 255).astype(np.uint8)
        image = cv2.copyMakeBorder(image, border, border, border, border, cv2.BORDER_REPLICATE)
        for index in np.flatnonzero(patch_view == view_index):
            x0, y0 = atlas.box_low[index] + border
            w, h = atlas.box_size[index]
            ox, oy = atlas.origin[index]
            aw, ah = atlas.size[index]
            texture[oy:oy + ah, ox:ox + aw] = cv2.resize(image[y0:y0 + h, x0:x0 + w], (int(aw), int(ah)),
                                                         interpolation=cv2.INTER_AREA)


def _paint_unseen(texture: np.ndarray, atlas: _Atlas, colours: np.ndarray) -> None:
    """The unseen faces' cells, ``colours`` (N, 3) in 0..255, into the last patch's place."""
    rows, columns = atlas.unseen_grid
    cells = np.full((rows * columns, 3), UNSEEN_GREY, np.uint8)
    cells[: len(colours)] = np.clip(colours + 0.5, 0, 255).astype(np.uint8)
    block = cells.reshape(rows, columns, 3).repeat(2, axis=0).repeat(2, axis=1)
    ox, oy = atlas.origin[-1]
    texture[oy:oy + block.shape[0], ox:ox + block.shape[1]] = block


def _texture_coordinates(atlas: _Atlas, corner_pixels: np.ndarray, patch: np.ndarray, unseen_faces: np.ndarray,
                         size: int) -> np.ndarray:
    """(F, 3, 2) texture coordinates: each corner's photo pixel coordinates, into its patch's
    place in the atlas; an unseen face's three corners at the centre of its cell."""
    flat_patch = np.repeat(patch, 3)
    stretch = atlas.size / atlas.box_size  # (P, 2) atlas pixels per photo pixel, per axis
    uv = (atlas.origin[flat_patch] + (corner_pixels.reshape(-1, 2) - atlas.box_low[flat_patch])
          * stretch[flat_patch]) / size
    if atlas.unseen_grid is not None:
        cell = np.repeat(np.arange(len(unseen_faces)), 3)
        corner = np.column_stack([cell % atlas.unseen_grid[1], cell // atlas.unseen_grid[1]])
        uv.reshape(-1, 3, 2)[unseen_faces] = ((atlas.origin[-1] + 2 * corner + 1.0) / size).reshape(-1, 3, 2)
    return uv.reshape(-1, 3, 2)


def _split_vertices(vertices: np.ndarray, triangles: np.ndarray, patch: np.ndarray, face_uvs: np.ndarray,
                    texture: np.ndarray) -> TexturedMesh:
    """One output vertex per (vertex, patch) pair: a vertex on a patch border has a texture
    coordinate in each patch."""
    num_patches = int(patch.max()) + 1
    key = triangles.reshape(-1) * num_patches + np.repeat(patch, 3)
    unique_keys, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    source = unique_keys // num_patches
    return TexturedMesh(vertices=vertices[source], uvs=face_uvs.reshape(-1, 2)[first].astype(np.float32),
                        triangles=inverse.reshape(-1, 3).astype(np.int64),
                        normals=_vertex_normals(vertices, triangles)[source].astype(np.float32), texture=texture)


def texture_mesh(vertices: np.ndarray, triangles: np.ndarray, views: Sequence[TextureView],
                 options: TextureOptions | None = None, progress: Callable[[int, int], None] | None = None,
                 vertex_colours: np.ndarray | None = None) -> tuple[TexturedMesh, TextureReport]:
    """Texture a mesh (``vertices`` (V, 3), ``triangles`` (F, 3)) from ``views``; see the
    module's docstring. ``progress(done, total)`` follows the views scored. ``vertex_colours``
    (V, 3) uint8 RGB, where the mesh has them, colour the faces no photo sees (grey without)."""
    import time

    started = time.perf_counter()
    options = options or TextureOptions()
    options.validate()
    vertices = np.asarray(vertices, np.float64)
    triangles = np.asarray(triangles, np.int64)
    if len(triangles) == 0:
        raise EmptyResultError("the mesh has no face to texture")
    if not views:
        raise InputError("no photo to texture the mesh from")
    candidates = score_views(vertices, triangles, views, options.candidates, progress)
    pairs = face_adjacency(triangles)
    gains = exposure_gains(candidates, len(views)) if options.level_exposure else np.ones((len(views), 3))
    if options.max_colour_difference > 0:
        candidates = drop_outliers(candidates, gains, options.max_colour_difference)
    labels = smooth_labels(candidates, pairs, options.smooth_rounds)
    patch = _patches(labels, pairs)
    num_patches = int(patch.max()) + 1
    unseen_faces = np.flatnonzero(labels < 0)
    patch_view = np.full(num_patches, -1, np.int64)
    patch_view[patch] = labels

    corner_pixels = np.zeros((len(triangles), 3, 2))
    for view_index in np.unique(labels[labels >= 0]):
        chosen = labels == view_index
        corner_pixels[chosen] = views[view_index].project(vertices)[0][triangles[chosen]]
    atlas = _layout(corner_pixels, patch, num_patches, len(unseen_faces), options)
    texture = np.full((options.size, options.size, 3), UNSEEN_GREY, np.uint8)
    _paint_patches(texture, atlas, patch_view, views, gains, options.padding)
    if len(unseen_faces):
        colours = (np.full((len(unseen_faces), 3), float(UNSEEN_GREY)) if vertex_colours is None
                   else np.asarray(vertex_colours, np.float64)[triangles[unseen_faces]].mean(axis=1))
        _paint_unseen(texture, atlas, colours)
    face_uvs = _texture_coordinates(atlas, corner_pixels, patch, unseen_faces, options.size)
    if options.blend_views > 1:
        blend_views(texture, face_uvs, vertices, triangles, candidates, gains, views, options.blend_views,
                    by_score=options.blend_weights == "area")
    report = TextureReport(faces=len(triangles), unseen_faces=len(unseen_faces),
                           patches=num_patches - (len(unseen_faces) > 0), views_used=len(np.unique(labels[labels >= 0])),
                           scale=round(atlas.scale, 4), seconds=round(time.perf_counter() - started, 3))
    return _split_vertices(vertices, triangles, patch, face_uvs, texture), report


def atlas_texels(face_uvs: np.ndarray, size: int, rows_per_chunk: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which face covers each texel of a ``size x size`` atlas: ``face_uvs`` (F, 3, 2) in [0, 1]
    -> (flat texel index (T,), face (T,), barycentric weights (T, 3) float32) for the T texels
    whose centre lies in a face. Ray casting onto the faces laid out flat in the atlas plane."""
    import open3d as o3d

    flat = np.concatenate([face_uvs.reshape(-1, 2) * size, np.zeros((face_uvs.shape[0] * 3, 1))], axis=1)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(flat.astype(np.float32)),
                        o3d.core.Tensor(np.arange(len(flat), dtype=np.uint32).reshape(-1, 3)))
    texels, faces, weights = [], [], []
    columns = np.arange(size, dtype=np.float32) + 0.5
    for top in range(0, size, rows_per_chunk):
        rows = np.arange(top, min(top + rows_per_chunk, size), dtype=np.float32) + 0.5
        x, y = np.meshgrid(columns, rows)
        rays = np.zeros((x.size, 6), np.float32)
        rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = x.ravel(), y.ravel(), 1.0, -1.0
        hits = scene.cast_rays(o3d.core.Tensor(rays))
        hit = np.isfinite(hits["t_hit"].numpy())
        uv = hits["primitive_uvs"].numpy()[hit]
        texels.append(top * size + np.flatnonzero(hit))
        faces.append(hits["primitive_ids"].numpy()[hit].astype(np.int64))
        weights.append(np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]]).astype(np.float32))
    return np.concatenate(texels), np.concatenate(faces), np.concatenate(weights)


def _sample(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` (H, W, 3) at ``pixels`` (N, 2) (COLMAP's convention) -> (N, 3)."""
    width = 1024
    padded = np.zeros((-(-len(pixels) // width) * width, 2), np.float32)
    padded[: len(pixels)] = pixels - 0.5  # remap puts pixel centres at integers
    grid = padded.reshape(-1, width, 2)
    samples = cv2.remap(image, grid[..., 0], grid[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return samples.reshape(-1, 3)[: len(pixels)]


def blend_views(texture: np.ndarray, face_uvs: np.ndarray, vertices: np.ndarray, triangles: np.ndarray,
                candidates: _Candidates, gains: np.ndarray, views: Sequence[TextureView], count: int,
                by_score: bool = False) -> None:
    """Repaint, in place, each texel of ``texture`` that a face covers with the mean of its
    face's best ``count`` views (exposure-levelled by ``gains``), each weighing the same, or its
    score with ``by_score``: where the surface is off, a few views agree on a colour better than
    one does. The patches' padding keeps the plain copy of the patch's own photo."""
    size = texture.shape[0]
    texels, faces, weights = atlas_texels(face_uvs, size)
    points = np.einsum("nc,ncd->nd", weights, vertices[triangles[faces]])  # (T, 3) each texel's surface point
    chosen = candidates.views[:, :count]
    score = np.where(chosen >= 0, candidates.scores[:, :count] if by_score else 1.0, 0.0)
    share = (score / np.maximum(score.sum(axis=1, keepdims=True), 1e-30)).astype(np.float32)
    total = np.zeros((len(texels), 3), np.float32)
    weight_sum = np.zeros(len(texels), np.float32)
    # the texels of each face, as ranges of the texels sorted by face
    by_face = np.argsort(faces, kind="stable")
    face_texels = np.bincount(faces, minlength=len(triangles))
    face_start = np.concatenate([[0], np.cumsum(face_texels)[:-1]])
    for view_index in np.unique(chosen[chosen >= 0]):
        face, rank = np.nonzero(chosen == view_index)
        counts = face_texels[face]
        offsets = np.repeat(face_start[face] - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        which = by_face[offsets]
        view = views[view_index]
        pixels, _ = view.project(points[which])
        image = view.load_rgb().astype(np.float32) * gains[view_index].astype(np.float32)
        weight = np.repeat(share[face, rank], counts)
        total[which] += weight[:, None] * _sample(image, pixels)
        weight_sum[which] += weight
    painted = weight_sum > 0
    flat = texture.reshape(-1, 3)
    flat[texels[painted]] = np.clip(total[painted] / weight_sum[painted, None] + 0.5, 0, 255).astype(np.uint8)


def _vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals."""
    corners = vertices[triangles]
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, triangles[:, corner], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.maximum(length, 1e-30)
