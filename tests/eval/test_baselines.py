"""Baseline place descriptors (pixels/SeqSLAM, HOG, DBoW2-style BoW) on hand-made inputs."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.sparse as sp

from eval import vocabulary as vocab_mod
from eval.baselines import BowMethod, HogMethod, PixelsMethod, bow_l1_scores, l1_score, patch_normalize
from eval.vocabulary import (FORMAT_VERSION, Vocabulary, VocabularyFormatError, cache_file_name,
                             default_vocabulary, train_vocabulary)

TRAIN_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "train_images"


def synthetic_image(seed: int, h: int = 180, w: int = 240) -> np.ndarray:
    """A textured scene of random shapes: plenty of ORB corners, different for each seed."""
    rng = np.random.default_rng(seed)
    img = rng.integers(60, 120, size=(h, w), dtype=np.uint8)
    img = cv2.GaussianBlur(img, (5, 5), 0)
    for _ in range(25):
        color = int(rng.integers(0, 256))
        kind = rng.integers(3)
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if kind == 0:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(8, 50)), y + int(rng.integers(8, 50))), color, -1)
        elif kind == 1:
            cv2.circle(img, (x, y), int(rng.integers(4, 25)), color, -1)
        else:
            cv2.line(img, (x, y), (int(rng.integers(0, w)), int(rng.integers(0, h))), color, 2)
    return img


def shifted_brighter(img: np.ndarray, dx: int = 4, dy: int = 3, delta: int = 20) -> np.ndarray:
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    moved = cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), borderMode=cv2.BORDER_REPLICATE)
    return np.clip(moved.astype(np.int16) + delta, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def synthetic_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("synthetic_train")
    for i in range(10):
        cv2.imwrite(str(d / f"img_{i:02d}.png"), synthetic_image(i))
    return d


@pytest.fixture(scope="module")
def tiny_vocab(synthetic_dir) -> Vocabulary:
    return train_vocabulary(sorted(synthetic_dir.glob("*.png")), branching=4, depth=3, seed=0)


# ----------------------------------------------------------------------------- pixels


def test_patch_normalize_hand_made():
    a = np.zeros((8, 24), np.float64)
    a[:4, :8] = 0.0
    a[4:, :8] = 2.0                      # mean 1, std 1 -> -1 / +1
    a[:, 8:16] = 7.0                     # constant -> 0 (std 0 guarded)
    a[:, 16:] = np.arange(64).reshape(8, 8)  # mean 31.5, std sqrt((64^2 - 1) / 12)
    out = patch_normalize(a, 8)
    assert out.dtype == np.float32 and out.shape == (8, 24)
    np.testing.assert_allclose(out[:4, :8], -1.0)
    np.testing.assert_allclose(out[4:, :8], 1.0)
    np.testing.assert_array_equal(out[:, 8:16], 0.0)
    expected = (np.arange(64) - 31.5) / np.sqrt((64 ** 2 - 1) / 12.0)
    np.testing.assert_allclose(out[:, 16:].ravel(), expected, rtol=1e-6)


def test_patch_normalize_rejects_partial_patches():
    with pytest.raises(ValueError, match="patches"):
        patch_normalize(np.zeros((10, 16)), 8)


def test_pixels_descriptor_is_patch_normalised_thumbnail():
    img = synthetic_image(3, 480, 640)
    desc = PixelsMethod().describe([img, cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)])
    assert desc.shape == (2, 32 * 24) and desc.dtype == np.float32
    np.testing.assert_allclose(desc[0], desc[1], atol=1e-5)  # gray and BGR of the same picture
    blocks = desc[0].reshape(3, 8, 4, 8)
    np.testing.assert_allclose(blocks.mean(axis=(1, 3)), 0.0, atol=1e-5)
    np.testing.assert_allclose(blocks.std(axis=(1, 3)), 1.0, atol=1e-4)
    # a flat image: every patch constant -> all zeros, finite
    flat = PixelsMethod().describe([np.full((48, 64), 128, np.uint8)])
    assert np.isfinite(flat).all() and not flat.any()


def test_pixels_score_is_negative_mean_absolute_difference():
    q = np.array([[0.0, 0.0, 0.0, 0.0]])
    d = np.array([[1.0, -1.0, 2.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(PixelsMethod().score(q, d), [[-1.0, 0.0]])


def test_pixels_self_score_is_row_max():
    m = PixelsMethod()
    desc = m.describe([synthetic_image(s) for s in range(5)])
    s = m.score(desc, desc)
    assert s.shape == (5, 5) and s.dtype == np.float64
    np.testing.assert_allclose(np.diag(s), 0.0)
    np.testing.assert_array_equal(s.max(axis=1), np.diag(s))
    assert (s[~np.eye(5, dtype=bool)] < 0).all()


# ----------------------------------------------------------------------------- HOG


@pytest.mark.parametrize("equalize", [False, True])
def test_hog_cosine_of_identical_images_is_one(equalize):
    m = HogMethod(equalize=equalize)
    assert m.name == "hog" and m.cache_params == {"equalize": equalize}
    imgs = [synthetic_image(s) for s in range(3)]
    desc = m.describe(imgs)
    assert desc.shape == (3, 3648)
    s = m.score(desc, m.describe([imgs[1]] + imgs))
    assert s.shape == (3, 4) and s.dtype == np.float64
    np.testing.assert_allclose(s[1, 0], 1.0, atol=1e-6)
    np.testing.assert_allclose(np.diag(s[:, 1:]), 1.0, atol=1e-6)
    assert (s[:, 1:][~np.eye(3, dtype=bool)] < 1 - 1e-3).all()
    assert s[0, 0] < 1 - 1e-3 and s[2, 0] < 1 - 1e-3


def test_hog_zero_descriptor_scores_zero_not_nan():
    s = HogMethod().score(np.zeros((1, 3648), np.float32), np.ones((2, 3648), np.float32))
    np.testing.assert_array_equal(s, 0.0)


# ----------------------------------------------------------------------------- BoW: L1 score


def test_l1_score_identity_disjoint_and_hand_computed():
    a = np.array([2.0, 1.0, 1.0])   # -> [0.5, 0.25, 0.25]
    b = np.array([1.0, 1.0, 2.0])   # -> [0.25, 0.25, 0.5]
    assert l1_score(a, a) == pytest.approx(1.0)
    assert l1_score([1.0, 0.0, 0.0], [0.0, 3.0, 1.0]) == pytest.approx(0.0)
    # 1 - 0.5 * (0.25 + 0 + 0.25) = 0.75 = min-sum 0.25 + 0.25 + 0.25
    assert l1_score(a, b) == pytest.approx(0.75)
    assert l1_score(np.zeros(3), a) == 0.0
    s = bow_l1_scores(sp.csr_matrix([a, [1.0, 0, 0], [0, 0, 0]]), sp.csr_matrix([a, b, [0, 3.0, 1.0]]))
    np.testing.assert_allclose(s, [[1.0, 0.75, 0.5], [0.5, 0.25, 0.0], [0.0, 0.0, 0.0]])


@pytest.mark.parametrize("max_pairs", [1, 7, 4_000_000])
def test_sparse_l1_scores_match_dense_reference(max_pairs):
    q = sp.random(6, 40, density=0.25, random_state=1, format="csr")
    d = sp.random(9, 40, density=0.3, random_state=2, format="csr")
    q = sp.vstack([q, sp.csr_matrix((1, 40))]).tocsr()  # plus an empty query
    ref = np.array([[l1_score(q[i].toarray(), d[j].toarray()) for j in range(9)] for i in range(7)])
    s = bow_l1_scores(q, d, max_pairs=max_pairs)
    assert s.shape == (7, 9) and s.dtype == np.float64
    np.testing.assert_allclose(s, ref, atol=1e-12)
    assert bow_l1_scores(q, sp.csr_matrix((0, 40))).shape == (7, 0)


# ----------------------------------------------------------------------------- BoW: vocabulary


def test_tiny_vocabulary_is_deterministic_and_in_range(tiny_vocab, synthetic_dir):
    again = train_vocabulary(sorted(synthetic_dir.glob("*.png")), branching=4, depth=3, seed=0)
    np.testing.assert_array_equal(again.centres, tiny_vocab.centres)
    np.testing.assert_array_equal(again.children, tiny_vocab.children)
    np.testing.assert_array_equal(again.idf, tiny_vocab.idf)
    assert 4 < tiny_vocab.n_words <= 4 ** 3
    assert tiny_vocab.params["n_train_images"] == 10
    assert np.isfinite(tiny_vocab.idf).all() and (tiny_vocab.idf >= 0).all()
    desc = vocab_mod.orb_descriptors(synthetic_image(42))
    assert len(desc) > 50
    words = tiny_vocab.transform(desc)
    assert words.shape == (len(desc),)
    assert words.min() >= 0 and words.max() < tiny_vocab.n_words
    assert tiny_vocab.transform(np.zeros((0, 32), np.uint8)).shape == (0,)


def test_vocabulary_tree_hand_made():
    # two well separated groups of bit patterns -> the root splits them apart
    rng = np.random.default_rng(0)
    a = np.zeros((20, 32), np.uint8)
    b = np.full((20, 32), 255, np.uint8)
    a[np.arange(20), rng.integers(0, 32, 20)] = 1   # one flipped bit each
    b[np.arange(20), rng.integers(0, 32, 20)] = 254
    centres, children, words = vocab_mod.build_tree(np.concatenate([a, b]), branching=2, depth=1)
    assert children[0].tolist() == [1, 2] and (children[1:] == -1).all()
    assert sorted(map(bytes, centres[1:])) == [bytes(32), b"\xff" * 32]  # bitwise majorities
    v = Vocabulary(centres, children, words, np.zeros(2), 2, 1)
    wa, wb = v.transform(a), v.transform(b)
    assert len(set(wa)) == 1 and len(set(wb)) == 1 and wa[0] != wb[0]


def test_vocabulary_save_load_round_trip(tiny_vocab, tmp_path):
    path = tiny_vocab.save(tmp_path / "v.npz")
    loaded = Vocabulary.load(path)
    for f in ("centres", "children", "word_of_node", "idf"):
        np.testing.assert_array_equal(getattr(loaded, f), getattr(tiny_vocab, f))
    assert (loaded.branching, loaded.depth, loaded.params) == (4, 3, tiny_vocab.params)
    assert loaded.fingerprint == tiny_vocab.fingerprint
    desc = vocab_mod.orb_descriptors(synthetic_image(7))
    np.testing.assert_array_equal(loaded.transform(desc), tiny_vocab.transform(desc))


def test_vocabulary_load_refuses_wrong_version(tiny_vocab, tmp_path):
    path = tiny_vocab.save(tmp_path / "v.npz")
    with np.load(path) as z:
        arrays = dict(z)
    arrays["format_version"] = np.int64(FORMAT_VERSION + 98)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(VocabularyFormatError, match=f"version {FORMAT_VERSION + 98}.*rebuild"):
        Vocabulary.load(bad)
    del arrays["format_version"]
    np.savez(tmp_path / "old.npz", **arrays)
    with pytest.raises(VocabularyFormatError, match="format_version"):
        Vocabulary.load(tmp_path / "old.npz")


def test_default_vocabulary_trains_once_then_loads_cache(synthetic_dir, tmp_path, monkeypatch):
    kw = dict(branching=3, depth=2, per_image=50)
    v = default_vocabulary(train_dir=synthetic_dir, cache_dir=tmp_path, **kw)
    cached = tmp_path / cache_file_name(3, 2, per_image=50)
    assert cached.is_file() and "k3_L2" in cached.name and "p50" in cached.name
    monkeypatch.setattr(vocab_mod, "train_vocabulary", lambda *a, **k: pytest.fail("retrained"))
    again = default_vocabulary(train_dir=tmp_path / "nowhere", cache_dir=tmp_path, **kw)
    np.testing.assert_array_equal(again.centres, v.centres)
    with pytest.raises(FileNotFoundError, match="LANDMARKS_TRAIN_DIR"):
        default_vocabulary(train_dir=tmp_path / "nowhere", cache_dir=tmp_path / "empty", **kw)


def test_default_parameters_load_the_shipped_vocabulary(tmp_path, monkeypatch):
    monkeypatch.setattr(vocab_mod, "train_vocabulary", lambda *a, **k: pytest.fail("retrained"))
    v = default_vocabulary(train_dir=tmp_path / "nowhere", cache_dir=tmp_path / "empty")
    assert v.branching == 10 and v.depth == 4 and 5000 < v.n_words <= 10_000


def test_default_dirs_follow_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert vocab_mod.default_cache_dir() == tmp_path / "landmarks"
    monkeypatch.setenv("LANDMARKS_TRAIN_DIR", str(tmp_path / "imgs"))
    assert vocab_mod.default_train_dir() == tmp_path / "imgs"
    monkeypatch.delenv("LANDMARKS_TRAIN_DIR")
    assert vocab_mod.default_train_dir() == TRAIN_DIR


def test_cli_builds_and_saves(synthetic_dir, tmp_path, capsys):
    out = tmp_path / "cli.npz"
    rc = vocab_mod.main(["--train-dir", str(synthetic_dir), "--out", str(out),
                         "--branching", "3", "--depth", "2"])
    assert rc == 0
    assert "words" in capsys.readouterr().out
    assert Vocabulary.load(out).n_words <= 9


# ----------------------------------------------------------------------------- BoW: method


def test_bow_featureless_image_scores_zero(tiny_vocab):
    m = BowMethod(tiny_vocab)
    db = m.describe([synthetic_image(s) for s in range(3)])
    q = m.describe([np.zeros((120, 160), np.uint8), np.zeros((120, 160, 3), np.uint8)])
    assert sp.issparse(q) and q.shape == (2, tiny_vocab.n_words) and q.nnz == 0
    s = m.score(q, db)
    assert s.shape == (2, 3) and np.isfinite(s).all()
    np.testing.assert_array_equal(s, 0.0)
    np.testing.assert_array_equal(m.score(db, q), 0.0)
    np.testing.assert_allclose(np.asarray(db.sum(axis=1)).ravel(), 1.0)  # L1-normalised rows
    np.testing.assert_allclose(np.diag(m.score(db, db)), 1.0)


def test_bow_ranks_shifted_copy_first_synthetic(tiny_vocab):
    m = BowMethod(tiny_vocab)
    imgs = [synthetic_image(s) for s in range(20, 26)]
    s = m.score(m.describe([shifted_brighter(i) for i in imgs]), m.describe(imgs))
    np.testing.assert_array_equal(s.argmax(axis=1), np.arange(6))


@pytest.mark.skipif(not TRAIN_DIR.is_dir(), reason="training images not available")
def test_bow_ranks_shifted_copy_first_real_photos():
    files = vocab_mod.list_images(TRAIN_DIR)
    if len(files) < 30:
        pytest.skip("too few training images")
    picks = files[:: len(files) // 16][:16]
    vocab = train_vocabulary(picks[:10], branching=6, depth=3, seed=0)
    photos = [cv2.imread(str(p)) for p in picks[10:16]]
    m = BowMethod(vocab)
    s = m.score(m.describe([shifted_brighter(p) for p in photos]), m.describe(photos))
    np.testing.assert_array_equal(s.argmax(axis=1), np.arange(len(photos)))
    assert (np.diag(s) > 0.3).all()


def test_baselines_describe_through_the_progress_bar(tiny_vocab, monkeypatch):
    """Each baseline's loop over the images: on a terminal, a bar named after the method."""
    import eval.baselines as baselines

    labels = []
    monkeypatch.setattr(baselines, "progress", lambda items, label, **kw: labels.append(label) or iter(items))
    images = [synthetic_image(s) for s in range(2)]
    for method in (PixelsMethod(), HogMethod(), BowMethod(tiny_vocab)):
        method.describe(images)
    assert labels == ["describing (pixels)", "describing (hog)", "describing (bow)"]
