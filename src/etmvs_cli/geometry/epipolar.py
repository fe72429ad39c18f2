"""Epipolar pair search (placeholder until implemented)."""


def search_epipolar_pairs(rot, trans, height, width):
    raise NotImplementedError
