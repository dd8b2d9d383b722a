"""Shared fixtures: real data from ../shared (tests skip with a reason where it is absent)."""
from __future__ import annotations

from pathlib import Path

import pytest

from shared_data import BING_DIR, GP_MINI as MINI, TRAIN_IMAGES


@pytest.fixture(scope="session")
def mini_dir() -> Path:
    if not (MINI / "day").is_dir():
        pytest.skip(f"gardens_point_mini not found at {MINI}")
    return MINI


@pytest.fixture(scope="session")
def bing_dir() -> Path:
    if not (BING_DIR / "ObjNessB2W8MAXBGR.idx.yml.gz").is_file():
        pytest.skip(f"BING model files not found at {BING_DIR}")
    return BING_DIR


@pytest.fixture(scope="session")
def train_dir() -> Path:
    if not TRAIN_IMAGES.is_dir():
        pytest.skip(f"training images not found at {TRAIN_IMAGES}")
    return TRAIN_IMAGES
