"""Which pairs are matched: the pure selection from a similarity matrix, and retrieval on real photos."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cli_helpers import assert_one_line_error, run_cli

from etmvs_cli.errors import InputError
from etmvs_cli.io.middlebury import read_par
from etmvs_cli.poses.features import extract_features, read_descriptors
from etmvs_cli.poses.images import scan_images
from etmvs_cli.poses.mapping import choose_mapper
from etmvs_cli.poses.options import SfmOptions
from etmvs_cli.poses.pairs import (
    candidate_pairs,
    exhaustive_pairs,
    pairs_from_similarity,
    sequential_pairs,
    vlad_descriptors,
)


def test_pairs_from_similarity_takes_each_images_k_best():
    similarity = np.array([
        [9.0, 0.9, 0.1, 0.5],
        [0.9, 9.0, 0.8, 0.2],
        [0.1, 0.8, 9.0, 0.7],
        [0.5, 0.2, 0.7, 9.0],
    ])
    # k = 1: 0 -> 1, 1 -> 0, 2 -> 1, 3 -> 2 (the diagonal never counts)
    assert pairs_from_similarity(similarity, 1) == [(0, 1), (1, 2), (2, 3)]
    # k = 2: 0 -> 1, 3; 1 -> 0, 2; 2 -> 1, 3; 3 -> 2, 0
    assert pairs_from_similarity(similarity, 2) == [(0, 1), (0, 3), (1, 2), (2, 3)]
    assert pairs_from_similarity(similarity, 10) == exhaustive_pairs(4)
    assert pairs_from_similarity(np.ones((1, 1)), 5) == []
    with pytest.raises(ValueError):
        pairs_from_similarity(np.ones((2, 3)), 1)


def test_pairs_from_similarity_grows_like_k_times_n():
    rng = np.random.default_rng(0)
    for count in (50, 200):
        points = rng.normal(size=(count, 8))
        pairs = pairs_from_similarity(points @ points.T, 20)
        assert 20 * count / 2 <= len(pairs) <= 20 * count
        assert len(set(pairs)) == len(pairs) and all(i < j for i, j in pairs)


def test_sequential_pairs():
    assert sequential_pairs(5, 1) == [(0, 1), (1, 2), (2, 3), (3, 4)]
    # overlap 3: steps 1, 2, 3 and 2^0, 2^1, 2^2 = 4
    assert sequential_pairs(6, 3) == sorted({(i, i + s) for i in range(6) for s in (1, 2, 3, 4) if i + s < 6})


def test_auto_choices():
    options = SfmOptions()
    assert choose_mapper(options, 199) == "incremental" and choose_mapper(options, 200) == "global"
    assert choose_mapper(SfmOptions(mapper="global"), 5) == "global"
    with pytest.raises(InputError, match="--mapper"):
        SfmOptions(mapper="hierarchical").validate()
    with pytest.raises(InputError, match="--guided"):
        SfmOptions(guided="sometimes").validate()
    with pytest.raises(InputError, match="--neighbours"):
        SfmOptions(retrieval_neighbours=0).validate()


@pytest.mark.slow
def test_retrieval_on_the_dino_ring_finds_the_true_neighbours(dino_dir, tmp_path):
    """The 16 dino photos, SIFT from pycolmap: VLAD retrieval with k = 4 keeps, for every photo,
    its two nearest cameras on the ring (by the calibration), among 4 * 16 of the 120 pairs."""
    folder = scan_images(dino_dir)
    options = SfmOptions(max_image_size=640, max_features=2000, num_threads=2, matcher="retrieval",
                         retrieval_neighbours=4)
    database = tmp_path / "database.db"
    extract_features(folder, database, options)
    descriptors = read_descriptors(database, folder.names)
    assert len(descriptors) == 16 and all(d.shape[1] == 128 and len(d) > 100 for d in descriptors)
    vectors = vlad_descriptors(descriptors)
    assert np.allclose(np.linalg.norm(vectors, axis=1), 1, atol=1e-5)

    pairs = candidate_pairs("retrieval", folder.names, options, lambda: descriptors)
    assert len(pairs) <= 4 * 16
    cameras = {camera.name: camera for camera in read_par(next(dino_dir.glob("*_par.txt")))}
    centers = np.array([-cameras[n].R.T @ cameras[n].t for n in folder.names])
    distances = np.linalg.norm(centers[:, None] - centers[None], axis=2)
    np.fill_diagonal(distances, np.inf)
    for view in range(16):
        for neighbour in np.argsort(distances[view])[:2]:
            assert (min(view, neighbour), max(view, neighbour)) in pairs, (folder.names[view], folder.names[neighbour])


@pytest.mark.parametrize("option, value", [("--mapper", "hierarchical"), ("--guided", "sometimes"),
                                           ("--neighbours", "0"), ("--matcher", "vocabtree")])
def test_bad_pose_options_are_one_line_errors(tmp_path, option, value):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"p{i}.png"), np.full((40, 40, 3), 128, np.uint8))
    result = run_cli("sfm", tmp_path, "--workspace", tmp_path / "ws", option, value)
    assert_one_line_error(result, option, value)
    assert not (tmp_path / "ws" / "summary.json").exists()
