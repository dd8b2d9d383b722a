"""Holistic whitening (calc_core.whitening) and its place in the weights file."""
import numpy as np
import pytest
import torch

from calc_core import CalcEncoder, WeightsError
from calc_core.encoder import pack_weights
from calc_core.model import CalcEncoder3, init_weights
from calc_core.whitening import Whitening, fit_learned_whitening, fit_whitening, whiten_weights


def test_whitening_makes_the_covariance_diagonal_with_the_regulariser_by_hand():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20000, 2)) * [2.0, 1.0] + [5.0, -3.0]      # variances 4 and 1
    w = fit_whitening(x, eps=0.5)
    np.testing.assert_allclose(w.mean, [5.0, -3.0], atol=0.05)
    y = (x - w.mean) @ w.matrix
    # eigenvalues ~4 and ~1, mean 2.5, eps * mean = 1.25: whitened variances 4/5.25 and 1/2.25
    np.testing.assert_allclose(np.cov(y.T), np.diag([4 / 5.25, 1 / 2.25]), atol=0.02)
    rows = w.apply(x[:5])
    np.testing.assert_allclose(np.linalg.norm(rows, axis=1), 1.0, rtol=1e-5)


def test_kept_dims_whiten_the_leading_directions_and_drop_the_rest_by_hand():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(20000, 3)) * [3.0, 2.0, 1.0]               # variances 9, 4, 1 on the axes
    w = fit_whitening(x, eps=1.0, dims=2)
    assert w.matrix.shape == (3, 2)
    y = (x - w.mean) @ w.matrix
    # kept eigenvalues ~9 and ~4, their mean 6.5 = eps * mean: variances 9/15.5 and 4/10.5
    np.testing.assert_allclose(np.cov(y.T), np.diag([9 / 15.5, 4 / 10.5]), atol=0.02)
    # cosines are those of the 2-D whitened projection onto the leading axes
    a, b = x[:2] - w.mean
    pa, pb = a[:2] / np.sqrt([15.5, 10.5]), b[:2] / np.sqrt([15.5, 10.5])
    np.testing.assert_allclose(w.apply(x[:1]) @ w.apply(x[1:2]).T,
                               pa @ pb / np.linalg.norm(pa) / np.linalg.norm(pb), atol=0.02)
    with pytest.raises(ValueError, match="dims"):
        fit_whitening(x, dims=4)
    with pytest.raises(ValueError, match="dims"):
        fit_whitening(x, dims=0)


@pytest.mark.parametrize("eps", [0.0, -1.0, float("nan"), float("inf")])
def test_both_fits_refuse_an_eps_that_is_not_a_finite_positive_number(eps):
    # nan gave a NaN matrix that no weights file may hold, inf an all-zero one
    x = np.random.default_rng(0).normal(size=(10, 3))
    with pytest.raises(ValueError, match="eps must be a finite number > 0"):
        fit_whitening(x, eps=eps)
    with pytest.raises(ValueError, match="eps must be a finite number > 0"):
        fit_learned_whitening(x, x[:5], x[5:], dims=2, eps=eps)


def test_apply_takes_any_memory_layout_by_hand():
    m = np.arange(6, dtype=np.float32).reshape(3, 2)[::-1, ::-1]          # a negative-stride view
    w = Whitening(np.zeros(3, np.float32), m)
    x = np.array([[1.0, 0.0, 0.0]], np.float32)[:, ::-1]                  # (0, 0, 1) as a view
    # (0, 0, 1) @ [[5, 4], [3, 2], [1, 0]] = (1, 0)
    np.testing.assert_allclose(w.apply(x), [[1.0, 0.0]], atol=1e-7)


def test_full_dims_give_the_cosines_of_the_full_rank_whitening():
    x = np.random.default_rng(4).normal(size=(500, 6))
    a, b = fit_whitening(x, 0.1, dims=6).apply(x[:20]), fit_whitening(x, 0.1).apply(x[:20])
    np.testing.assert_allclose(a @ a.T, b @ b.T, atol=1e-5)


def test_learned_whitening_keeps_the_direction_a_condition_change_does_not_move_by_hand():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(20000, 2)) * [2.0, 1.0]          # axis 0 has the larger spread: PCA keeps it
    b = x + rng.normal(size=x.shape) * [3.0, 0.1]          # but the "condition" moves descriptors along it
    assert abs(fit_whitening(x, 0.01, dims=1).matrix[0, 0]) > abs(fit_whitening(x, 0.01, dims=1).matrix[1, 0])
    w = fit_learned_whitening(np.concatenate([x, b]), x, b, dims=1, eps=0.01)
    assert w.matrix.shape == (2, 1)
    # C_S = diag(9, 0.01), + 0.01 x its mean 4.505: whitened spreads 4 / 9.045 and ~1 / 0.055, so the
    # kept direction is axis 1, scaled by (0.01 + 0.045)^-1/2 = 4.26
    np.testing.assert_allclose(np.abs(w.matrix[:, 0]), [0.0, 0.055 ** -0.5], atol=0.1)
    with pytest.raises(ValueError, match="pair arrays"):
        fit_learned_whitening(x, x[:5], b[:6], dims=1)
    with pytest.raises(ValueError, match="dims"):
        fit_learned_whitening(x, x, b, dims=3)


def test_fit_refuses_too_few_rows_and_a_bad_eps():
    with pytest.raises(ValueError, match="N >= 2"):
        fit_whitening(np.zeros((1, 4)))
    with pytest.raises(ValueError, match="eps"):
        fit_whitening(np.zeros((3, 4)), eps=0)


def _weights(tmp_path, whitening=None, name="w.pt", landmark_whitening=None):
    net = CalcEncoder3()
    init_weights(net, 0)
    path = tmp_path / name
    torch.save(pack_weights(net, True, {"steps": 0}, whitening, landmark_whitening=landmark_whitening), path)
    return path


def test_a_landmark_whitening_loads_beside_the_holistic_one_and_leaves_whole_images_alone(tmp_path):
    rng = np.random.default_rng(5)
    lw = Whitening(rng.normal(size=1064).astype(np.float32), rng.normal(size=(1064, 128)).astype(np.float32))
    enc = CalcEncoder.from_file(_weights(tmp_path, landmark_whitening=lw), precision="fp32")
    plain = CalcEncoder.from_file(_weights(tmp_path, name="plain.pt"), precision="fp32")
    assert enc.whitening is None and plain.landmark_whitening is None
    np.testing.assert_array_equal(enc.landmark_whitening.mean, lw.mean)
    np.testing.assert_array_equal(enc.landmark_whitening.matrix, lw.matrix)
    images = [rng.integers(0, 256, (120, 160)).astype(np.uint8) for _ in range(2)]
    np.testing.assert_array_equal(enc.encode(images), plain.encode(images))


def test_a_whitened_encoder_whitens_whole_images_only(tmp_path):
    rng = np.random.default_rng(1)
    w = Whitening(rng.normal(size=1064).astype(np.float32) * 0.01,
                  np.eye(1064, dtype=np.float32) + 0.01 * rng.normal(size=(1064, 1064)).astype(np.float32))
    plain = CalcEncoder.from_file(_weights(tmp_path), precision="fp32")
    white = CalcEncoder.from_file(_weights(tmp_path, w, "white.pt"), precision="fp32")
    images = [rng.integers(0, 256, (120, 160)).astype(np.uint8) for _ in range(3)]
    raw = plain.encode_prepared(np.stack([plain.prepare(i) for i in images]))
    np.testing.assert_allclose(white.encode(images), w.apply(raw), atol=1e-5)
    np.testing.assert_allclose(white.encode_prepared(np.stack([white.prepare(i) for i in images])), raw, atol=1e-6)
    assert plain.whitening is None and np.array_equal(plain.encode(images), raw)


@pytest.mark.parametrize("bad, message", [
    ({"mean": torch.zeros(10), "matrix": torch.eye(1064)}, "shapes"),
    ({"mean": torch.zeros(1064), "matrix": torch.zeros(1064, 1065)}, "shapes"),
    ({"mean": torch.zeros(1064), "matrix": torch.zeros(1000, 64)}, "shapes"),
    ({"mean": torch.full((1064,), float("nan")), "matrix": torch.eye(1064)}, "NaN"),
    ({"mean": torch.zeros(1064)}, "must hold"),
])
@pytest.mark.parametrize("key", ["whitening", "landmark_whitening"])
def test_a_bad_whitening_in_a_weights_file_is_refused(tmp_path, bad, message, key):
    """(the holistic whitening must keep 1064 dims; a landmark one may project to fewer)"""
    path = _weights(tmp_path)
    blob = torch.load(path, weights_only=True)
    blob[key] = bad
    torch.save(blob, path)
    with pytest.raises(WeightsError, match=f"{key}.*{message}|{message}.*{key}|{key} {message}"):
        CalcEncoder.from_file(path)


def test_a_projecting_whitening_is_a_landmark_whitening_only(tmp_path):
    path = _weights(tmp_path)
    blob = torch.load(path, weights_only=True)
    blob["landmark_whitening"] = {"mean": torch.zeros(1064), "matrix": torch.zeros(1064, 128)}
    torch.save(blob, path)
    assert CalcEncoder.from_file(path).landmark_whitening.matrix.shape == (1064, 128)
    blob["whitening"] = blob.pop("landmark_whitening")
    torch.save(blob, path)
    with pytest.raises(WeightsError, match="whitening shapes"):
        CalcEncoder.from_file(path)


def _noise_photos(folder, n):
    import cv2

    folder.mkdir()
    rng = np.random.default_rng(2)
    for k in range(n):
        cv2.imwrite(str(folder / f"{k}.png"), rng.integers(0, 256, (90, 120)).astype(np.uint8))
    return folder


def test_whiten_command_fits_on_training_photos_and_keeps_the_network(tmp_path):
    photos = _noise_photos(tmp_path / "photos", 12)
    src = _weights(tmp_path)
    out = tmp_path / "whitened.pt"
    whiten_weights(str(src), str(out), str(photos), held_out_fraction=0.2, n_photos=8, eps=0.1)
    enc = CalcEncoder.from_file(out)
    base = CalcEncoder.from_file(src)
    assert enc.whitening is not None and enc.meta["whitening"]["photos"] == 8
    assert enc.meta["whitening"]["from_weights"] == base.weights_hash
    for a, b in zip(enc.net.state_dict().values(), base.net.state_dict().values()):
        assert torch.equal(a, b)
    empty = tmp_path / "no_photos"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="training photos"):
        whiten_weights(str(src), str(out), str(empty), n_photos=8)


def test_whitening_is_fitted_on_powered_descriptors_and_keeps_the_power(tmp_path):
    from calc_core.encoder import power_normalize, with_holistic_power

    photos = _noise_photos(tmp_path / "photos", 12)
    with_holistic_power(_weights(tmp_path), tmp_path / "p.pt", 0.5)
    src = CalcEncoder.from_file(tmp_path / "p.pt", precision="fp32")   # as whiten_weights encodes
    out = tmp_path / "white.pt"
    w = whiten_weights(str(tmp_path / "p.pt"), str(out), str(photos), held_out_fraction=0.2, n_photos=8, eps=0.1)
    white = CalcEncoder.from_file(out)
    assert white.holistic_power == 0.5 and white.whitening is not None
    # the mean it subtracts is the mean of the powered descriptors of the photos it saw
    from calc_core.data import load_gray, split_images

    train, _ = split_images(str(photos), 0.2)
    pick = np.random.default_rng(0).choice(len(train), 8, replace=False)
    raw = src.encode_prepared(np.stack([src.prepare(p) for p in load_gray([train[i] for i in sorted(pick)], 320)]))
    np.testing.assert_allclose(w.mean, power_normalize(raw, 0.5).mean(axis=0), atol=1e-6)
    assert not np.allclose(w.mean, raw.mean(axis=0), atol=1e-3)   # and not of the unpowered ones
    # the same power on a whitened file is allowed (nothing to refit); another is not
    assert with_holistic_power(out, tmp_path / "same.pt", 0.5).whitening is not None


def test_whitening_photos_load_through_the_progress_bar(tmp_path, monkeypatch):
    import calc_core.data

    photos = _noise_photos(tmp_path / "photos", 6)
    labels = []
    monkeypatch.setattr(calc_core.data, "progress", lambda items, label, **kw: labels.append(label) or iter(items))
    whiten_weights(str(_weights(tmp_path)), str(tmp_path / "w.pt"), str(photos), held_out_fraction=0.2,
                   n_photos=4, eps=0.1)
    assert labels == ["loading whitening photos"]


def test_whiten_weights_fits_on_the_subsets_training_used(tmp_path, monkeypatch):
    """data_subsets limits the photos the whitening is fitted on, as it limits training (photos of
    another subset may be what that run held out); the weights record it."""
    from pathlib import Path

    import cv2

    from calc_core import data
    from calc_core.encoder import BUNDLED_WEIGHTS

    rng = np.random.default_rng(0)
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        for k in range(6):
            cv2.imwrite(str(tmp_path / sub / f"{k}.png"), rng.integers(0, 256, (120, 160), dtype=np.uint8))
    read, original = [], data.load_gray

    def load_gray_noting_paths(paths, *args, **kwargs):
        read.extend(paths)
        return original(paths, *args, **kwargs)

    monkeypatch.setattr(data, "load_gray", load_gray_noting_paths)   # whiten_weights imports it when called
    out = tmp_path / "w.pt"
    whiten_weights(str(BUNDLED_WEIGHTS), str(out), str(tmp_path), 0.2, n_photos=100, data_subsets=("a",))
    assert read and all(Path(p).parent.name == "a" for p in read)
    meta = torch.load(out, weights_only=True)["meta"]["whitening"]
    assert meta["data_subsets"] == ["a"] and meta["photos"] == len(read)
