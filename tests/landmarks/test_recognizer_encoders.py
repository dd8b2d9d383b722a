"""The recogniser's two encoders: landmark crops and whole images (bundled defaults, "same")."""
import cv2
import numpy as np
import pytest

from calc_core import CalcEncoder
from landmarks.config import ProposalConfig, RecognizerConfig
from landmarks.crops import crop_landmarks
from landmarks.database import DatabaseError, PlaceDatabase
from landmarks.recognizer import PlaceRecognizer


def _image(seed=0):
    rng = np.random.default_rng(seed)
    img = np.full((240, 320), 90, np.uint8)
    for _ in range(25):
        y, x = rng.integers(0, 200), rng.integers(0, 280)
        img[y:y + rng.integers(10, 40), x:x + rng.integers(10, 40)] = rng.integers(0, 256)
    return img


def _config(**kw):
    return RecognizerConfig(precision="fp32", proposals=ProposalConfig(source="grid", n_landmarks=12), **kw)


def test_default_recogniser_uses_the_bundled_holistic_encoder_for_whole_images():
    rec = PlaceRecognizer(_config())
    assert rec.holistic_encoder is not rec.encoder
    assert rec.holistic_encoder.weights_hash == CalcEncoder.pretrained_holistic().weights_hash
    assert rec.weights_hash == f"{rec.encoder.weights_hash}+{rec.holistic_encoder.weights_hash}"
    img = _image()
    d = rec.describe(img)
    np.testing.assert_allclose(d.holistic, rec.holistic_encoder.encode([img])[0], atol=1e-5)
    # the crops are the landmark encoder's
    crop = crop_landmarks(cv2.equalizeHist(img), d.boxes[:1])
    np.testing.assert_allclose(d.landmarks[:1], rec.encoder.encode_prepared(crop), atol=1e-5)


def test_same_describes_whole_images_with_the_landmark_encoder():
    rec = PlaceRecognizer(_config(holistic_weights="same"))
    assert rec.holistic_encoder is rec.encoder and rec.weights_hash == rec.encoder.weights_hash
    img = _image(1)
    np.testing.assert_allclose(rec.describe(img).holistic, rec.encoder.encode([img])[0], atol=1e-5)


def test_a_map_made_with_other_encoders_is_refused(tmp_path):
    both = PlaceRecognizer(_config())
    db = PlaceDatabase(both)
    db.add("a", both.describe(_image(2)))
    db.save(tmp_path / "map.npz")
    one = PlaceRecognizer(_config(holistic_weights="same"))
    with pytest.raises(DatabaseError, match="re-add"):
        PlaceDatabase.load(tmp_path / "map.npz", one)
    assert len(PlaceDatabase.load(tmp_path / "map.npz", PlaceRecognizer(_config()))) == 1
