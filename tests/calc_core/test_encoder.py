import re

import numpy as np
import pytest
import torch

from calc_core import CalcEncoder, InvalidImageError, WeightsError
from calc_core.encoder import BUNDLED_WEIGHTS, l2_normalize, pack_weights


@pytest.fixture(scope="module")
def encoder():
    return CalcEncoder.untrained(0, precision="fp32")


def test_encode_shape_dtype_and_norm(encoder):
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), rng.integers(0, 255, (100, 90), dtype=np.uint8)]
    d = encoder.encode(imgs)
    assert d.shape == (2, 1064) and d.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize("shape,dtype", [((120, 160), np.uint8), ((480, 640, 3), np.uint8), ((50, 60, 4), np.uint8),
                                         ((8, 8), np.uint8), ((3000, 4000, 3), np.uint8), ((120, 160, 1), np.uint8),
                                         ((60, 80), np.uint16)])
def test_encode_odd_inputs(encoder, shape, dtype):
    img = np.random.default_rng(1).integers(0, np.iinfo(dtype).max, shape, dtype=dtype)
    d = encoder.encode([img])
    assert d.shape == (1, 1064) and np.isfinite(d).all()


def test_single_array_is_one_image(encoder):
    assert encoder.encode(np.zeros((120, 160, 3), np.uint8)).shape == (1, 1064)


def test_all_zero_descriptor_stays_finite():
    z = l2_normalize(np.zeros((2, 1064)))
    assert np.isfinite(z).all() and not z.any()
    enc = CalcEncoder.untrained(0, precision="fp32")
    with torch.no_grad():
        for p in enc.net.parameters():
            p.zero_()
    d = enc.encode([np.zeros((120, 160), np.uint8)])
    assert np.isfinite(d).all()


@pytest.mark.parametrize("bad", [np.zeros((0, 5), np.uint8), np.zeros((4, 4, 2), np.uint8),
                                 np.zeros((5, 5), np.int64), np.full((5, 5), np.nan, np.float32), "not an array"])
def test_bad_images_raise_invalid_image_error(encoder, bad):
    with pytest.raises(InvalidImageError):
        encoder.encode([bad])


def test_weights_round_trip(tmp_path, encoder):
    path = tmp_path / "w.pt"
    torch.save(pack_weights(encoder.net, True, {"note": "test"}), path)
    loaded = CalcEncoder.from_file(path, precision="fp32")
    img = np.random.default_rng(2).integers(0, 255, (120, 160), dtype=np.uint8)
    np.testing.assert_allclose(loaded.encode([img]), encoder.encode([img]), atol=1e-6)
    assert loaded.meta["note"] == "test" and loaded.equalize is True
    assert len(loaded.weights_hash) == 16


def test_weights_with_wrong_shape_are_refused(tmp_path, encoder):
    blob = pack_weights(encoder.net, True, {})
    blob["state_dict"]["conv3.weight"] = torch.zeros(8, 128, 3, 3)
    torch.save(blob, tmp_path / "bad.pt")
    with pytest.raises(WeightsError, match="conv3.weight.*shape"):
        CalcEncoder.from_file(tmp_path / "bad.pt")


def test_not_weights_files_are_refused(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"junk" * 10)
    with pytest.raises(WeightsError, match="junk.pt"):
        CalcEncoder.from_file(tmp_path / "junk.pt")
    torch.save({"something": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(WeightsError, match="format tag"):
        CalcEncoder.from_file(tmp_path / "other.pt")
    with pytest.raises(WeightsError, match="missing.pt") as err:
        CalcEncoder.from_file(tmp_path / "missing.pt")
    assert "looked for" not in str(err.value)          # absolute: the path says where


def test_a_missing_relative_weights_path_says_where_it_was_looked_for(tmp_path, monkeypatch):
    # from a config file, "weights/x.pt" is read from the working directory, not the file's folder
    monkeypatch.chdir(tmp_path)
    with pytest.raises(WeightsError, match=re.escape(f"(looked for {tmp_path / 'weights' / 'x.pt'})")):
        CalcEncoder.from_file("weights/x.pt")


def test_bf16_path_stays_close_to_fp32():
    img = [np.random.default_rng(k).integers(0, 255, (240, 320), dtype=np.uint8) for k in range(8)]
    ref = CalcEncoder.untrained(0, precision="fp32").encode(img)
    fast = CalcEncoder.untrained(0, precision="bf16").encode(img)
    cos = (ref * fast).sum(1)
    assert cos.min() >= 0.99


@pytest.mark.skipif(not BUNDLED_WEIGHTS.exists(), reason="bundled weights not built yet")
def test_pretrained_loads_and_differs_from_untrained():
    enc = CalcEncoder.pretrained(precision="fp32")
    assert enc.meta.get("steps", 0) > 0
    img = [np.random.default_rng(3).integers(0, 255, (120, 160), dtype=np.uint8)]
    assert float((enc.encode(img) * CalcEncoder.untrained(0, precision="fp32").encode(img)).sum()) < 0.999


def test_split_into_cpu_passes_changes_nothing():
    from calc_core.encoder import CPU_PASS

    enc = CalcEncoder.untrained(0, precision="fp32")
    batch = np.random.default_rng(5).integers(0, 255, (2 * CPU_PASS + 3, 120, 160), dtype=np.uint8)
    together = enc.encode_prepared(batch, batch_size=1000)
    one_by_one = np.concatenate([enc.encode_prepared(batch[i:i + 1]) for i in range(len(batch))])
    assert together.shape == (2 * CPU_PASS + 3, 1064)
    np.testing.assert_allclose(together, one_by_one, atol=1e-5)
    assert enc.encode_prepared(batch[:0]).shape == (0, 1064)


def test_clahe_weights_equalise_dark_and_bright_parts_apart(tmp_path, encoder, mini_dir):
    """Weights that record equalize "clahe" preprocess with CLAHE, then the global equalisation;
    the record survives a save and a load, and what is not one of the three is refused."""
    import cv2

    from calc_core.preprocess import check_equalize, equalize_gray, prepare

    night = cv2.imread(str(sorted((mini_dir / "night").iterdir())[0]), cv2.IMREAD_GRAYSCALE)
    by_hand = cv2.equalizeHist(cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)).apply(night))
    np.testing.assert_array_equal(equalize_gray(night, "clahe"), by_hand)
    np.testing.assert_array_equal(equalize_gray(night, True), cv2.equalizeHist(night))
    np.testing.assert_array_equal(equalize_gray(night, False), night)
    # a night image's dark street and lit shop front: CLAHE gives each tile its own contrast
    assert np.abs(prepare(night, "clahe").astype(int) - prepare(night, True)).mean() > 5
    path = tmp_path / "clahe.pt"
    torch.save(pack_weights(encoder.net, "clahe", {}), path)
    loaded = CalcEncoder.from_file(path, precision="fp32")
    assert loaded.equalize == "clahe"
    np.testing.assert_array_equal(loaded.prepare(night), prepare(night, "clahe"))
    for bad in ("CLAHE", 1, None):
        with pytest.raises(ValueError, match="true, false or 'clahe'"):
            check_equalize(bad)
    blob = pack_weights(encoder.net, True, {})
    blob["equalize"] = "hist"
    torch.save(blob, tmp_path / "hist.pt")
    with pytest.raises(WeightsError, match="hist.pt: 'equalize' must be true, false or 'clahe'"):
        CalcEncoder.from_file(tmp_path / "hist.pt")
