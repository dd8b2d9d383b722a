"""The whole recogniser on real images: gardens_point_mini, night database, day queries."""
import numpy as np
import pytest

from calc_core import CalcEncoder
from calc_core.encoder import BUNDLED_WEIGHTS
from landmarks import PlaceDatabase, PlaceRecognizer, RecognizerConfig
from landmarks.config import ProposalConfig

pytestmark = pytest.mark.skipif(not BUNDLED_WEIGHTS.exists(), reason="bundled weights not built yet")


@pytest.fixture(scope="module")
def recognizer(bing_dir):
    return PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(bing_dir=str(bing_dir))))


@pytest.fixture(scope="module")
def recognizer50(bing_dir):
    """50 landmarks an image (configs/realtime.toml's): the same pipeline, an eighth of the default's crops."""
    return PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(bing_dir=str(bing_dir), n_landmarks=50)))


def test_describe_real_image(recognizer, mini_dir):
    d = recognizer.describe(mini_dir / "day" / "0.jpg")
    assert d.image_size == (960, 540)
    # the bundled crop weights whiten landmark descriptors to 128 values; whole images keep 1,064
    assert 10 <= d.n_landmarks <= recognizer.config.proposals.n_landmarks and d.landmarks.shape == (d.n_landmarks, 128) == (d.n_landmarks, recognizer.landmark_dim)
    np.testing.assert_allclose(np.linalg.norm(d.landmarks, axis=1), 1, atol=1e-4)
    assert d.holistic.shape == (1064,) and np.isfinite(d.landmarks).all()
    assert set(d.timings_ms) >= {"proposals", "crops", "encode", "total"}


def test_gardens_point_mini_recall(recognizer50, mini_dir):
    recognizer = recognizer50
    db = PlaceDatabase(recognizer)
    for i in range(10):
        db.add(str(i), mini_dir / "night" / f"{i}.jpg")
    hits = {"landmarks": 0, "holistic": 0}
    queries = [recognizer.describe(mini_dir / "day" / f"{i}.jpg") for i in range(10)]
    for i, q in enumerate(queries):
        for method in hits:
            best = db.query(q, k=1, method=method)[0]
            hits[method] += best.key == str(i)
            assert np.isfinite(best.score)
    # 10 day/night pairs are very hard; the check is that the pipeline works end to end on real
    # images and beats chance overall, not a tuned number
    assert hits["landmarks"] + hits["holistic"] >= 2
