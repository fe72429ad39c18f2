"""Which image pairs to match.

``exhaustive``: every pair (n (n - 1) / 2). ``sequential``: each image with its successors in name
order (video frames), and with its few most similar images (loop closure by retrieval).
``retrieval``: each image with its ``k`` most similar images by a global descriptor of its own SIFT
features (:func:`vlad_descriptors`), so the number of pairs grows like
``k * n`` instead of ``n^2`` (hloc's ``pairs_from_retrieval`` does the same with learned
descriptors). The choice of pairs from a similarity matrix is one pure function,
:func:`pairs_from_similarity`.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from etmvs_cli.poses.options import SfmOptions

Pair = tuple[int, int]


def looks_like_video(names: list[str]) -> bool:
    """Whether file names are numbered frames: one shared prefix and suffix around a number
    that grows by small steps (``frame_0001.jpg``, ``frame_0002.jpg``, ...)."""
    parts = [re.fullmatch(r"(.*?)(\d+)(\D*)", Path(n).stem + Path(n).suffix) for n in names]
    if len(names) < 2 or any(p is None for p in parts):
        return False
    if len({(p.group(1), p.group(3)) for p in parts}) != 1:
        return False
    numbers = sorted(int(p.group(2)) for p in parts)
    steps = np.diff(numbers)
    return bool(len(steps) and steps.min() > 0 and np.median(steps) <= 10)


def exhaustive_limit(options: SfmOptions) -> int:
    """The most images ``auto`` matches exhaustively: up to there every pair costs no more
    pairs than retrieval with ``k`` neighbours would (n (n - 1) / 2 <= k n)."""
    return 2 * options.retrieval_neighbours + 1


def choose_matcher(options: SfmOptions, names: list[str]) -> str:
    """``exhaustive``, ``sequential`` or ``retrieval`` for ``options.matcher`` and these names:
    ``auto`` is exhaustive up to :func:`exhaustive_limit` images, beyond it sequential for
    numbered frames and retrieval otherwise."""
    if options.matcher != "auto":
        return options.matcher
    if len(names) <= exhaustive_limit(options):
        return "exhaustive"
    return "sequential" if looks_like_video(names) else "retrieval"


def exhaustive_pairs(count: int) -> list[Pair]:
    """Every pair ``(i, j)``, ``i < j < count``."""
    return [(i, j) for i in range(count) for j in range(i + 1, count)]


def sequential_pairs(count: int, overlap: int) -> list[Pair]:
    """Each image with its ``overlap`` successors and, as COLMAP's quadratic overlap, with the
    successors ``2^k`` further on (``k < overlap``), which close small loops."""
    pairs = set()
    for i in range(count):
        steps = set(range(1, overlap + 1)) | {2**k for k in range(overlap)}
        pairs.update((i, i + step) for step in steps if i + step < count)
    return sorted(pairs)


def pairs_from_similarity(similarity: np.ndarray, k: int) -> list[Pair]:
    """Each image with its ``k`` most similar others; the union, as sorted ``(i, j)``, ``i < j``.

    ``similarity``: (n, n), larger is more alike; the diagonal is ignored. Ties are broken by the
    lower index. At most ``k * n`` pairs (fewer where two images choose each other).
    """
    similarity = np.asarray(similarity, dtype=np.float64)
    count = len(similarity)
    if similarity.shape != (count, count):
        raise ValueError(f"similarity must be square, got {similarity.shape}")
    k = min(k, count - 1)
    if k < 1:
        return []
    scores = similarity.copy()
    np.fill_diagonal(scores, -np.inf)
    order = np.argsort(-scores, axis=1, kind="stable")[:, :k]
    pairs = {(min(i, int(j)), max(i, int(j))) for i in range(count) for j in order[i]}
    return sorted(pairs)


def _root_sift(descriptors: np.ndarray) -> np.ndarray:
    """(N, 128) float32 RootSIFT (Arandjelovic and Zisserman 2012): L1-normalised, square-rooted."""
    data = descriptors.astype(np.float32)
    data /= np.maximum(data.sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(data)


def vlad_descriptors(descriptors: list[np.ndarray], num_words: int = 64, sample: int = 50_000,
                     seed: int = 0) -> np.ndarray:
    """(n, num_words * 128) float32 unit VLAD vectors (Jegou et al. 2010), one per image.

    ``descriptors``: n arrays (N_i, 128) of SIFT descriptors. The vocabulary is learnt from the set
    itself: k-means (scipy) on at most ``sample`` RootSIFT descriptors drawn evenly from the
    images. Each image sums the residuals of its descriptors to their nearest word; the result is
    power- and intra-normalised, then L2-normalised, so a dot product is a cosine similarity. Cost:
    O(total features * num_words * 128), linear in the number of images.
    """
    from scipy.cluster.vq import kmeans2

    rng = np.random.default_rng(seed)
    per_image = max(1, sample // max(1, len(descriptors)))
    pool = [d[rng.choice(len(d), min(len(d), per_image), replace=False)] for d in descriptors if len(d)]
    training = _root_sift(np.concatenate(pool)) if pool else np.zeros((0, 128), np.float32)
    num_words = max(1, min(num_words, len(training)))
    if len(training) == 0:
        return np.zeros((len(descriptors), 128), np.float32)
    # seeded from random descriptors: k-means++ seeding costs more than the iterations here
    words, _ = kmeans2(training, num_words, iter=15, minit="points", seed=seed)
    words = words.astype(np.float32)
    word_norms = (words**2).sum(axis=1)
    vlad = np.zeros((len(descriptors), num_words, 128), np.float32)
    for index, raw in enumerate(descriptors):
        if not len(raw):
            continue
        data = _root_sift(raw)
        nearest = np.argmin(word_norms[None, :] - 2 * data @ words.T, axis=1)
        members = np.zeros((num_words, len(data)), np.float32)
        members[nearest, np.arange(len(data))] = 1.0
        # sum over each word's descriptors of (descriptor - word), as two matrix products
        vlad[index] = members @ data - members.sum(axis=1, keepdims=True) * words
    vlad = np.sign(vlad) * np.sqrt(np.abs(vlad))
    vlad /= np.maximum(np.linalg.norm(vlad, axis=2, keepdims=True), 1e-12)
    flat = vlad.reshape(len(descriptors), -1)
    return flat / np.maximum(np.linalg.norm(flat, axis=1, keepdims=True), 1e-12)


def retrieval_pairs(descriptors: list[np.ndarray], k: int, seed: int = 0) -> list[Pair]:
    """Each image with its ``k`` most similar by VLAD (:func:`vlad_descriptors`)."""
    vectors = vlad_descriptors(descriptors, seed=seed)
    return pairs_from_similarity(vectors @ vectors.T, k)


def candidate_pairs(matcher: str, names: list[str], options: SfmOptions,
                    descriptors: Callable[[], list[np.ndarray]]) -> list[Pair]:
    """The pairs ``matcher`` chooses among ``names``; ``descriptors()`` gives each image's SIFT
    descriptors (read only for ``retrieval`` and the loop closures of ``sequential``)."""
    if matcher == "exhaustive":
        return exhaustive_pairs(len(names))
    if matcher == "sequential":
        pairs = set(sequential_pairs(len(names), options.sequential_overlap))
        if options.loop_closure > 0 and len(names) > options.sequential_overlap + 1:
            pairs.update(retrieval_pairs(descriptors(), options.loop_closure, options.seed))
        return sorted(pairs)
    return retrieval_pairs(descriptors(), options.retrieval_neighbours, options.seed)
