"""Shared fixtures: real data from ../shared (tests skip with a reason where it is absent).

Under CI (``CI`` set to true) a missing ../shared is an error, not a quietly green run of the
tests that remain; locally, one line at the end says how many tests were skipped and why.
"""
from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

import pytest

from shared_data import BING_DIR, GP_MINI as MINI, SHARED, TRAIN_IMAGES


def pytest_sessionstart(session):
    if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes") and not SHARED.is_dir():
        raise pytest.UsageError(f"CI: the real test data is missing: {SHARED} does not exist. Many tests "
                                "(BING, end to end, CLI) would be skipped. Put ../shared beside the "
                                "repository or set LANDMARKS_SHARED.")


def pytest_terminal_summary(terminalreporter):
    skipped = terminalreporter.stats.get("skipped", [])
    if not skipped:
        return
    reasons = Counter(str(r.longrepr[2]).removeprefix("Skipped: ") if isinstance(r.longrepr, tuple) else "?"
                      for r in skipped)
    top = "; ".join(f"{n} x {why}" for why, n in reasons.most_common(3))
    terminalreporter.write_line(f"{len(skipped)} tests skipped: {top}")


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


@pytest.fixture(scope="session")
def fifty_landmarks(tmp_path_factory) -> Path:
    """A config keeping 50 landmarks an image: the default's pipeline with an eighth of its crops
    to describe, for the real-image tests whose landmark count is not what they test."""
    path = tmp_path_factory.mktemp("configs") / "fifty_landmarks.toml"
    path.write_text("[proposals]\nn_landmarks = 50\n")
    return path


@pytest.fixture(scope="session")
def grid_fifty(tmp_path_factory) -> Path:
    """Grid proposals (no BING files needed), 50 an image with match terms as they are: the loop
    preset's setting, which has measured loop thresholds."""
    path = tmp_path_factory.mktemp("configs") / "grid_fifty.toml"
    path.write_text('[proposals]\nsource = "grid"\nn_landmarks = 50\n[matching]\nmatch_baseline = "none"\n')
    return path


@pytest.fixture(autouse=True)
def no_bing_beside_the_checkout(monkeypatch, tmp_path_factory):
    """Tests find BING only where they say (a folder, $LANDMARKS_BING_DIR, a cache they set up):
    the ../shared/models/bing fallback of a development checkout would hide a missing one."""
    import landmarks.proposals as proposals
    monkeypatch.setattr(proposals, "BESIDE_REPO_BING", tmp_path_factory.getbasetemp() / "no-bing-beside")
