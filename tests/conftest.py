"""Shared test fixtures: the ``../shared`` material beside the checkout, when it is there."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"
REFERENCE = SHARED / "reference"
FIXTURES = REFERENCE / "fixtures"


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    """``../shared/reference/fixtures``; skips the test where the checkout has no ``../shared``."""
    if not FIXTURES.is_dir():
        pytest.skip("../shared/reference/fixtures is absent (it ships beside the checkout, not in it)")
    return FIXTURES


@pytest.fixture(scope="session")
def dino_dir() -> Path:
    """``../shared/data/middlebury_dino``; skips where it is absent."""
    path = SHARED / "data" / "middlebury_dino"
    if not path.is_dir():
        pytest.skip("../shared/data/middlebury_dino is absent")
    return path
