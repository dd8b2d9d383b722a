"""The recogniser's encoders (by default the two bundled files: crops and whole images; one file
when the user names one) and the per-image centring of landmark descriptors."""
import cv2
import numpy as np
import pytest
import torch

from calc_core import CalcEncoder
from calc_core.encoder import BUNDLED_HOLISTIC_WEIGHTS, BUNDLED_WEIGHTS, pack_weights
from calc_core.model import CalcEncoder3, init_weights
from landmarks.config import CropConfig, ProposalConfig, RecognizerConfig
from landmarks.crops import crop_landmarks
from landmarks.database import DatabaseError, PlaceDatabase
from landmarks.recognizer import PlaceRecognizer, centre_landmarks


def _image(seed=0):
    rng = np.random.default_rng(seed)
    img = np.full((240, 320), 90, np.uint8)
    for _ in range(25):
        y, x = rng.integers(0, 200), rng.integers(0, 280)
        img[y:y + rng.integers(10, 40), x:x + rng.integers(10, 40)] = rng.integers(0, 256)
    return img


def _config(**kw):
    crops = kw.pop("crops", CropConfig())
    return RecognizerConfig(precision="fp32", proposals=ProposalConfig(source="grid", n_landmarks=12), crops=crops, **kw)


@pytest.fixture(scope="module")
def untrained_file(tmp_path_factory):
    net = CalcEncoder3()
    init_weights(net, 3)
    path = tmp_path_factory.mktemp("w") / "untrained.pt"
    torch.save(pack_weights(net, True, {}), path)
    return path


def test_by_default_the_bundled_crop_and_holistic_files_describe_an_image():
    rec = PlaceRecognizer(_config(crops=CropConfig(centre=False)))
    crops = CalcEncoder.from_file(BUNDLED_WEIGHTS, precision="fp32")
    whole = CalcEncoder.from_file(BUNDLED_HOLISTIC_WEIGHTS, precision="fp32")
    assert crops.weights_hash != whole.weights_hash
    assert rec.weights_hash == f"{crops.weights_hash}+{whole.weights_hash}"
    img = _image()
    d = rec.describe(img)
    np.testing.assert_allclose(d.holistic, whole.encode([img])[0], atol=1e-5)
    assert not np.allclose(d.holistic, crops.encode([img])[0], atol=1e-3)
    crop = crop_landmarks(cv2.equalizeHist(img), d.boxes[:1])
    np.testing.assert_allclose(d.landmarks[:1], crops.encode_prepared(crop), atol=1e-5)


@pytest.mark.parametrize("how", ["config", "argument"])
def test_one_chosen_encoder_describes_crops_and_the_whole_image(untrained_file, how):
    if how == "config":
        rec = PlaceRecognizer(_config(weights=str(untrained_file), crops=CropConfig(centre=False)))
    else:
        rec = PlaceRecognizer(_config(crops=CropConfig(centre=False)),
                              encoder=CalcEncoder.from_file(untrained_file, precision="fp32"))
    assert rec.holistic_encoder is rec.encoder and rec.weights_hash == rec.encoder.weights_hash
    img = _image()
    d = rec.describe(img)
    # one forward carries the crops and the whole image: same numbers as two separate encodes
    np.testing.assert_allclose(d.holistic, rec.encoder.encode([img])[0], atol=1e-5)
    crop = crop_landmarks(cv2.equalizeHist(img), d.boxes[:1])
    np.testing.assert_allclose(d.landmarks[:1], rec.encoder.encode_prepared(crop), atol=1e-5)


def test_bundled_kind_must_be_crops_or_holistic():
    with pytest.raises(ValueError, match="kind"):
        CalcEncoder.pretrained("whole")


def test_a_second_encoder_describes_whole_images_only(untrained_file):
    rec = PlaceRecognizer(_config(holistic_weights=str(untrained_file), crops=CropConfig(centre=False)))
    other = CalcEncoder.from_file(untrained_file, precision="fp32")
    assert rec.weights_hash == f"{rec.encoder.weights_hash}+{other.weights_hash}"
    img = _image(1)
    d = rec.describe(img)
    np.testing.assert_allclose(d.holistic, other.encode([img])[0], atol=1e-5)
    same = PlaceRecognizer(_config(crops=CropConfig(centre=False))).describe(img)
    np.testing.assert_allclose(d.landmarks, same.landmarks, atol=1e-6)


def test_a_map_made_with_other_encoders_is_refused(tmp_path, untrained_file):
    two = PlaceRecognizer(_config(holistic_weights=str(untrained_file)))
    db = PlaceDatabase(two)
    db.add("a", two.describe(_image(2)))
    db.save(tmp_path / "map.npz")
    with pytest.raises(DatabaseError, match="re-add"):
        PlaceDatabase.load(tmp_path / "map.npz", PlaceRecognizer(_config()))
    assert len(PlaceDatabase.load(tmp_path / "map.npz", PlaceRecognizer(_config(holistic_weights=str(untrained_file))))) == 1


def test_centring_removes_what_all_landmarks_share_by_hand():
    x = np.array([[3.0, 1.0], [1.0, 1.0]], np.float32)     # mean (2, 1): rows become (1, 0) and (-1, 0)
    np.testing.assert_allclose(centre_landmarks(x), [[1, 0], [-1, 0]])
    assert not centre_landmarks(np.ones((1, 4), np.float32)).any()   # a lone landmark matches nothing


def test_describe_centres_landmarks_by_default():
    plain = PlaceRecognizer(_config(crops=CropConfig(centre=False, whiten=False))).describe(_image(4))
    centred = PlaceRecognizer(_config(crops=CropConfig(whiten=False))).describe(_image(4))
    np.testing.assert_allclose(centred.landmarks, centre_landmarks(plain.landmarks), atol=1e-5)
    np.testing.assert_allclose(centred.holistic, plain.holistic)


def test_describe_takes_any_path_like(tmp_path):
    class Located:   # an os.PathLike that is neither str nor Path (e.g. a cloud-path wrapper)
        def __init__(self, p):
            self.p = p

        def __fspath__(self):
            return str(self.p)

    path = tmp_path / "scene.png"
    cv2.imwrite(str(path), _image(3))
    rec = PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=6)),
                          encoder=CalcEncoder.untrained(0, precision="fp32"))
    want = rec.describe(path).holistic
    for given in (str(path).encode(), Located(path)):
        np.testing.assert_array_equal(rec.describe(given).holistic, want)


def test_crops_of_clahe_weights_are_cut_from_the_clahe_image(tmp_path, untrained_file, mini_dir):
    """Crop weights trained on CLAHE images get CLAHE crops ("encoder"); "on" is the global
    equalisation whatever the weights; the whole image follows its own weights."""
    from calc_core.preprocess import equalize_gray

    net = CalcEncoder3()
    init_weights(net, 3)
    clahe_file = tmp_path / "clahe.pt"
    torch.save(pack_weights(net, "clahe", {}), clahe_file)
    night = cv2.imread(str(sorted((mini_dir / "night").iterdir())[0]), cv2.IMREAD_GRAYSCALE)
    rec = PlaceRecognizer(_config(weights=str(clahe_file), holistic_weights=str(untrained_file),
                                  crops=CropConfig(centre=False)))
    assert rec.equalize == "clahe"
    d = rec.describe(night)
    by_hand = rec.encoder.encode_prepared(crop_landmarks(equalize_gray(night, "clahe"), d.boxes, "stretch"))
    np.testing.assert_allclose(d.landmarks, by_hand, atol=1e-5)
    holistic = CalcEncoder.from_file(untrained_file, precision="fp32")   # global equalisation
    np.testing.assert_allclose(d.holistic, holistic.encode([night])[0], atol=1e-5)
    on = PlaceRecognizer(_config(weights=str(clahe_file), crops=CropConfig(centre=False, equalize="on")))
    assert on.equalize is True
    global_crops = on.encoder.encode_prepared(crop_landmarks(cv2.equalizeHist(night), d.boxes, "stretch"))
    np.testing.assert_allclose(on.describe(night).landmarks, global_crops, atol=1e-5)


def test_with_matching_scores_otherwise_and_describes_as_the_original():
    base = PlaceRecognizer(_config(), encoder=CalcEncoder.untrained(0, precision="fp32"))
    view = base.with_matching(shortlist=7, match_baseline="none")
    assert (view.config.matching.shortlist, view.config.matching.match_baseline) == (7, "none")
    assert (base.config.matching.shortlist, base.config.matching.match_baseline) == (500, "mean")
    assert view.encoder is base.encoder and view.holistic_encoder is base.holistic_encoder
    assert view.weights_hash == base.weights_hash
    assert view.config.proposals == base.config.proposals and view.config.crops == base.config.crops
    a, b = base.describe(_image(1)), view.describe(_image(1))
    np.testing.assert_array_equal(a.landmarks, b.landmarks)
    np.testing.assert_array_equal(a.holistic, b.holistic)
    db = PlaceDatabase(view)            # the original's descriptions are the view's
    db.add("a", a)
    assert db.keys == ["a"]
    with pytest.raises(ValueError, match="shortlist"):
        base.with_matching(shortlist=-1)
