"""Epipolar pair search: which reference pixels and source pixels lie on the same epipolar line.

For a reference/source view pair, every reference pixel's epipolar line in the source image is
``y = k x + b`` (or ``x = k y + b`` when the lines are close to vertical). The slopes and
intercepts are quantised, each distinct (k, b) becomes one label, and the source pixels within one
pixel of that line get the same label. The Epipolar Transformer then attends along each label.
This is the ET-MVSNet rule (Liu et al., ICCV 2023) as the published implementation computes it,
in float64, fully vectorised.
"""

from __future__ import annotations

import numpy as np

#: A pair whose quantised slopes or intercepts take more than this many distinct values gets no lines.
MAX_DISTINCT_VALUES = 500
#: The line form switches to ``x = k y + b`` when some ``|k|`` reaches this.
STEEP_SLOPE = 5.0
#: Upper bound on the (line, column, 2) candidates handled in one block of the source scatter.
_CANDIDATE_BLOCK = 1 << 21
#: Below this magnitude the quantised values 0.1 m and 10 m of distinct integers m stay distinct.
_EXACT_STEPS = float(1 << 40)


def relative_pose(proj_ref, proj_src) -> tuple[np.ndarray, np.ndarray]:
    """Relative pose ``M = P_src @ inv(P_ref)`` of two views, as the reference forms it.

    Args:
        proj_ref, proj_src: (2, 4, 4) per-stage cameras in the ``proj_matrices`` layout:
            ``[0]`` the 4x4 world-to-camera extrinsic, ``[1, :3, :3]`` that stage's intrinsics.
            Numpy arrays or anything ``np.asarray`` takes (a CPU tensor too).

    Returns:
        ``(rot, trans)``: float64 arrays (3, 3) and (3,), ``M[:3, :3]`` and ``M[:3, 3]``.

    Precision, chosen to give the reference's bits: the inputs are taken as float32 and
    ``P = [[K @ E[:3, :4]], [0 0 0 1]]`` is the float32 numpy product; only then is P cast to
    float64, and the inverse and the product ``P_src @ inv(P_ref)`` are float64 (numpy
    ``linalg.inv`` and ``matmul``). This reproduces the rotation and translation of every real
    view pair of the reference fixtures bit for bit where OpenBLAS runs its AVX-512 kernels, and
    to a few float64 ulps elsewhere (it rounds the 4 x 4 inverse differently); forming P in
    float64, or M in float32, is off by far more, and changes some label maps of
    :func:`search_epipolar_pairs`.
    """
    projections = []
    for proj in (proj_ref, proj_src):
        proj = np.asarray(proj, dtype=np.float32)
        if proj.shape != (2, 4, 4):
            raise ValueError(f"a per-stage camera must have shape (2, 4, 4), got {proj.shape}")
        full = proj[0].copy()
        full[:3, :4] = proj[1, :3, :3] @ proj[0, :3, :4]
        projections.append(full.astype(np.float64))
    p_ref, p_src = projections
    relative = p_src @ np.linalg.inv(p_ref)
    return relative[:3, :3].copy(), relative[:3, 3].copy()


def _quantised_lines(rot: np.ndarray, trans: np.ndarray, height: int, width: int):
    """Quantised line parameters of every reference pixel, as integer steps.

    Returns ``(k_steps, b_steps, steep)``: float64 (height * width,) integers in row-major pixel
    order with the quantised slope ``k = 0.1 * k_steps`` and intercept ``b = 10 * b_steps``
    (``k_steps = floor(10 * k)``, ``b_steps = floor(0.1 * b)``), and whether the pair uses the
    ``x = k y + b`` form.
    """
    grid = np.empty((3, height, width))  # (x, y, 1) per pixel, flattened row-major below
    grid[0] = np.arange(width, dtype=np.float64)[None, :]
    grid[1] = np.arange(height, dtype=np.float64)[:, None]
    grid[2] = 1.0
    # a = rot @ (x, y, 1) as one matrix product, as the reference forms it (its bits follow the
    # BLAS kernel; they only matter where the intercept cancels catastrophically, t3 ~ 0).
    a0, a1, a2 = rot @ grid.reshape(3, -1)
    t1, t2, t3 = trans
    slope = (a1 * t3 - a2 * t2) / (a0 * t3 - a2 * t1 + 1e-10)
    intercept = t2 / (t3 + 1e-10) - slope * (t1 / (t3 + 1e-10))
    steep = bool(np.max(np.abs(slope)) >= STEEP_SLOPE)
    if steep:
        slope = 1 / (slope + 1e-10)
        intercept = t1 / (t3 + 1e-10) - slope * (t2 / (t3 + 1e-10))
    return np.floor(10 * slope), np.floor(0.1 * intercept), steep


def _dense_rank(steps: np.ndarray, step_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Rank pixels by their quantised value ``step_size * steps`` among its distinct values.

    ``steps``: float64 (N,) integers (or inf/NaN). Returns ``(rank, distinct)``: int64 (N,)
    ranks as ``np.unique(step_size * steps, return_inverse=True)`` gives them, and the sorted
    distinct quantised values (a NaN, if any, counted once, last). Moderate integers in a range
    not much wider than their count are ranked by counting instead of sorting; there
    ``step_size * m`` is strictly increasing in m, so the ranks are the same.
    """
    low, high = np.min(steps), np.max(steps)
    if -_EXACT_STEPS < low and high < _EXACT_STEPS and high - low <= 4 * steps.size + 64:
        offset = (steps - low).astype(np.int64)
        present = np.zeros(int(high - low) + 1, dtype=bool)
        present[offset] = True
        rank_of_offset = np.cumsum(present) - 1
        return rank_of_offset[offset], step_size * (low + np.flatnonzero(present))
    distinct, rank = np.unique(step_size * steps, return_inverse=True)
    return rank.ravel(), distinct


def _source_labels(
    line_k: np.ndarray, line_b: np.ndarray, labels: np.ndarray, steep: bool, height: int, width: int
) -> np.ndarray:
    """Source label map: each pixel gets the largest label of the lines within one pixel of it.

    ``line_k``, ``line_b``, ``labels``: (L,) per line, labels ascending. For the form
    ``y = k x + b`` the free coordinate is the column x and the tested one is the row y (swapped in
    the steep form). Only ``floor(v)`` and ``floor(v) + 1`` can satisfy ``|y - v| < 1`` for
    ``v = k x + b``, so a line has two candidates per free coordinate; the test itself is the
    reference's float64 expression ``abs(y - (k * x + b))``. Returns int32 (height, width).
    """
    free_size, tested_size = (height, width) if steep else (width, height)
    free = np.arange(free_size, dtype=np.float64)
    best = np.zeros(height * width, dtype=np.int32)
    lines_per_block = max(1, _CANDIDATE_BLOCK // (2 * free_size))
    for start in range(0, len(labels), lines_per_block):
        block = slice(start, start + lines_per_block)
        k = line_k[block, None, None]
        b = line_b[block, None, None]
        u = free[None, :, None]
        line_value = k * u + b  # (L, free, 1): the reference's k * x + b
        with np.errstate(invalid="ignore"):
            tested = np.floor(line_value) + np.array([0.0, 1.0])  # (L, free, 2)
            hit = (np.abs(tested - line_value) < 1) & (tested >= 0) & (tested < tested_size)
        line_index, free_index, _ = np.nonzero(hit)
        tested_index = tested[hit].astype(np.int64)
        if steep:
            flat = free_index * width + tested_index
        else:
            flat = tested_index * width + free_index
        np.maximum.at(best, flat, labels[block][line_index])
    return best.reshape(height, width)


def search_epipolar_pairs(rot, trans, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Label reference and source pixels by the quantised epipolar line they lie on.

    Args:
        rot: (3, 3) ``M[:3, :3]`` of ``M = P_src @ inv(P_ref)`` (see :func:`relative_pose`).
        trans: (3,) ``M[:3, 3]``. Both are cast to float64 first (float32 input is fine).
        height, width: the grid (the 1/8 feature grid in ET-MVSNet); source and reference alike.

    Returns:
        ``(ref_labels, src_labels)``: int32 (height, width). Label ``n >= 1`` is the n-th distinct
        quantised line (slope ascending, then intercept ascending) among the reference pixels;
        a source pixel carries the last line in that order that passes within one pixel of it;
        0 = on no line. Both maps are all zero when the quantised slopes or intercepts take more
        than 500 distinct values. Pixels whose line parameters are NaN get no label.
    """
    rot = np.asarray(rot, dtype=np.float64).reshape(3, 3)
    trans = np.asarray(trans, dtype=np.float64).reshape(3)
    height = int(height)
    width = int(width)
    ref_labels = np.zeros((height, width), dtype=np.int32)
    src_labels = np.zeros((height, width), dtype=np.int32)
    if height <= 0 or width <= 0:
        return ref_labels, src_labels

    k_steps, b_steps, steep = _quantised_lines(rot, trans, height, width)
    # The quantised values are the reference's 0.1 * floor(10 k) and 10 * floor(0.1 b).
    k_rank, distinct_k = _dense_rank(k_steps, 0.1)
    b_rank, distinct_b = _dense_rank(b_steps, 10.0)
    num_k, num_b = len(distinct_k), len(distinct_b)
    if num_k > MAX_DISTINCT_VALUES or num_b > MAX_DISTINCT_VALUES:
        return ref_labels, src_labels

    # Labels number the (k, b) pairs present, k ascending then b ascending. A NaN slope or
    # intercept equals no value, so such a pixel is on no line.
    defined = ~(np.isnan(k_steps) | np.isnan(b_steps))
    pair_code = k_rank[defined] * num_b + b_rank[defined]
    present = np.zeros(num_k * num_b, dtype=bool)
    present[pair_code] = True
    label_of_code = np.cumsum(present, dtype=np.int32)
    ref_labels.reshape(-1)[defined] = label_of_code[pair_code]

    line_codes = np.flatnonzero(present)
    labels = label_of_code[line_codes]
    line_k = distinct_k[line_codes // num_b]
    line_b = distinct_b[line_codes % num_b]
    src_labels = _source_labels(line_k, line_b, labels, steep, height, width)
    return ref_labels, src_labels
