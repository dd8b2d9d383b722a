"""Landmark whitening (landmarks.whiten): fitted on training photos' crops, stored in the crop
weights, applied after centring, and recorded in maps."""
from pathlib import Path

import numpy as np
import pytest
import torch

from calc_core import CalcEncoder
from calc_core.encoder import pack_weights
from calc_core.model import CalcEncoder3, init_weights
from calc_core.whitening import Whitening
from landmarks.cli import main
from landmarks.config import CropConfig, ProposalConfig, RecognizerConfig
from landmarks.database import DatabaseError, PlaceDatabase
from landmarks.recognizer import PlaceRecognizer, whiten_landmarks
from landmarks.whiten import appearance_pairs, whiten_crop_weights


def _config(**crops):
    return RecognizerConfig(precision="fp32", proposals=ProposalConfig(source="grid", n_landmarks=12),
                            crops=CropConfig(**crops))


@pytest.fixture(scope="module")
def plain_weights(tmp_path_factory):
    net = CalcEncoder3()
    init_weights(net, 3)
    path = tmp_path_factory.mktemp("w") / "plain.pt"
    torch.save(pack_weights(net, True, {"steps": 0}), path)
    return path


@pytest.fixture(scope="module")
def fitted(plain_weights, train_dir, tmp_path_factory):
    """The plain weights with a landmark whitening fitted on 6 real training photos (grid crops)."""
    out = tmp_path_factory.mktemp("w") / "whitened.pt"
    whiten_crop_weights(plain_weights, out, train_dir, _config(), n_photos=6, dims=16, eps=1.0)
    return out


def test_fitting_stores_a_whitening_of_the_asked_rank_and_keeps_the_network(plain_weights, fitted):
    src, enc = CalcEncoder.from_file(plain_weights), CalcEncoder.from_file(fitted)
    assert src.landmark_whitening is None and enc.whitening is None
    assert enc.landmark_whitening.matrix.shape == (1064, 16)
    for k, v in src.net.state_dict().items():
        assert torch.equal(v, enc.net.state_dict()[k])
    meta = enc.meta["landmark_whitening"]
    assert meta["photos"] == 6 and meta["crops"] == 2 * 6 * 12 and meta["dims"] == 16 and meta["centre"] is True
    assert meta["method"] == "learned" and meta["from_weights"] == src.weights_hash


def test_plain_pca_is_the_other_method(plain_weights, train_dir, tmp_path):
    out = tmp_path / "pca.pt"
    whiten_crop_weights(plain_weights, out, train_dir, _config(), n_photos=4, dims=8, method="pca")
    meta = CalcEncoder.from_file(out).meta["landmark_whitening"]
    assert meta["method"] == "pca" and meta["crops"] == 4 * 12
    with pytest.raises(ValueError, match="method"):
        whiten_crop_weights(plain_weights, out, train_dir, _config(), n_photos=4, method="lda")


def test_appearance_pairs_are_the_same_boxes_under_another_light(plain_weights, train_dir):
    from calc_core.data import split_images

    rec = PlaceRecognizer(_config(whiten=False), encoder=CalcEncoder.from_file(plain_weights, precision="fp32"))
    photos = split_images(train_dir, 0.05)[0][:3]
    a, b = appearance_pairs(rec, photos, seed=0)
    assert a.shape == b.shape == (3 * 12, 1064)
    np.testing.assert_allclose(a, np.concatenate([rec.describe(p).landmarks for p in photos]), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, rtol=1e-5)
    assert not np.allclose(a, b, atol=1e-3)                        # the copies were changed
    again = appearance_pairs(rec, photos, seed=0)[1]
    np.testing.assert_array_equal(b, again)                        # and by the seed alone


def test_the_recogniser_whitens_its_centred_crop_descriptors_only(fitted, mini_dir):
    image = next((mini_dir / "day").iterdir())
    on = PlaceRecognizer(_config(), encoder=CalcEncoder.from_file(fitted, precision="fp32"))
    off = PlaceRecognizer(_config(whiten=False), encoder=CalcEncoder.from_file(fitted, precision="fp32"))
    assert on.whitens_landmarks and not off.whitens_landmarks
    a, b = on.describe(image), off.describe(image)
    expected = on.encoder.landmark_whitening.apply(b.landmarks)          # (n, 16), then zeros
    np.testing.assert_allclose(a.landmarks[:, :16], expected, atol=1e-5)
    assert a.landmarks.shape == b.landmarks.shape and not a.landmarks[:, 16:].any()
    np.testing.assert_allclose(np.linalg.norm(a.landmarks, axis=1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(a.holistic, b.holistic)
    np.testing.assert_array_equal(a.boxes, b.boxes)


def test_weights_without_a_whitening_leave_descriptors_as_they_were(plain_weights, mini_dir):
    image = next((mini_dir / "day").iterdir())
    rec = PlaceRecognizer(_config(), encoder=CalcEncoder.from_file(plain_weights, precision="fp32"))
    off = PlaceRecognizer(_config(whiten=False), encoder=rec.encoder)
    assert not rec.whitens_landmarks
    np.testing.assert_array_equal(rec.describe(image).landmarks, off.describe(image).landmarks)


def test_an_all_zero_descriptor_stays_zero_by_hand():
    w = Whitening(np.ones(3, np.float32), np.array([[2.0, 0.0], [0.0, 1.0], [0.0, 0.0]], np.float32))
    out = whiten_landmarks(np.array([[0, 0, 0], [3, 1, 5]], np.float32), w)
    # (x - 1) @ [[2, 0], [0, 1], [0, 0]] = (4, 0) -> (1, 0), padded to (1, 0, 0); the zero row
    # would be (-2, -1), kept at 0
    np.testing.assert_allclose(out, [[0, 0, 0], [1, 0, 0]], atol=1e-6)


def test_a_map_records_whether_its_landmarks_were_whitened(fitted, mini_dir, tmp_path):
    enc = CalcEncoder.from_file(fitted, precision="fp32")
    rec = PlaceRecognizer(_config(), encoder=enc)
    db = PlaceDatabase(rec)
    db.add("a", rec.describe(next((mini_dir / "day").iterdir())))
    path = tmp_path / "map.npz"
    db.save(path)
    assert len(PlaceDatabase.load(path, rec)) == 1
    for allow in (False, True):
        with pytest.raises(DatabaseError, match=r"map\.npz.*whiten = true"):
            PlaceDatabase.load(path, PlaceRecognizer(_config(whiten=False), encoder=enc), allow_config_change=allow)


def test_a_whitening_fitted_on_centred_crops_leaves_uncentred_ones_alone(fitted, mini_dir):
    enc = CalcEncoder.from_file(fitted, precision="fp32")
    uncentred = PlaceRecognizer(_config(centre=False), encoder=enc)
    assert PlaceRecognizer(_config(), encoder=enc).whitens_landmarks and not uncentred.whitens_landmarks
    image = next((mini_dir / "day").iterdir())
    np.testing.assert_array_equal(uncentred.describe(image).landmarks,
                                  PlaceRecognizer(_config(centre=False, whiten=False), encoder=enc).describe(image).landmarks)


def test_cli_names_a_missing_photo_folder_and_a_bad_output(plain_weights, tmp_path, capsys):
    assert main(["whiten-crops", str(plain_weights), "--out", str(tmp_path / "o.pt"),
                 "--data-dir", str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["whiten-crops", str(plain_weights), "--out", str(tmp_path / "no" / "o.pt"),
                 "--data-dir", str(empty)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["whiten-crops", str(plain_weights), "--out", str(tmp_path / "o.pt"), "--data-dir", str(empty)]) == 2
    assert "training photos" in capsys.readouterr().err
    for flag, value in (("--eps", "nan"), ("--eps", "inf"), ("--eps", "0"), ("--dims", "1065")):
        try:   # nan and inf are refused as the flags are read (argparse exits), the others when checked
            rc = main(["whiten-crops", str(plain_weights), "--out", str(tmp_path / "o.pt"), "--data-dir", str(empty),
                       flag, value])
        except SystemExit as exc:
            rc = exc.code
        assert rc == 2
        assert flag in capsys.readouterr().err
    assert not (tmp_path / "o.pt").exists()


def test_cli_finds_the_photos_as_the_other_commands_do(plain_weights, tmp_path, capsys, monkeypatch):
    """No --data-dir: $LANDMARKS_TRAIN_DIR, else ../shared beside the repository, from any folder
    (it was ../shared relative to the working folder)."""
    from calc_core.data import default_train_dir

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("LANDMARKS_TRAIN_DIR", raising=False)
    assert default_train_dir() == Path(__file__).resolve().parents[2].parent / "shared" / "data" / "train_images"
    monkeypatch.setenv("LANDMARKS_TRAIN_DIR", str(tmp_path / "photos_here"))
    assert main(["whiten-crops", str(plain_weights), "--out", str(tmp_path / "o.pt")]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'photos_here'}: no such folder of training photos" in err and "LANDMARKS_TRAIN_DIR" in err


def test_int8_maps_refuse_whitened_descriptors_with_a_clear_error(plain_weights, train_dir, tmp_path):
    out = tmp_path / "uncentred.pt"        # a whitening fitted on uncentred crops applies to them
    whiten_crop_weights(plain_weights, out, train_dir, _config(centre=False), n_photos=3, dims=8, method="pca")
    rec = PlaceRecognizer(_config(centre=False), encoder=CalcEncoder.from_file(out, precision="fp32"))
    assert rec.whitens_landmarks
    with pytest.raises(ValueError, match=r"whiten = false for int8"):
        PlaceDatabase(rec, storage="int8")
    assert PlaceDatabase(PlaceRecognizer(_config(centre=False, whiten=False), encoder=rec.encoder),
                         storage="int8").storage == "int8"
