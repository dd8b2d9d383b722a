"""Property tests (hypothesis) for matching, scoring and image decoding.

Two kinds of descriptor strategies:

* ``adversarial_descriptors``: hypothesis-chosen values (zeros, duplicates, tiny and extreme
  entries, all-zero rows), L2-normalised in float64. Used for properties that must hold even with
  exact ties: finiteness, bounds, mutuality.
* ``generic_descriptors``: continuous random values from a hypothesis-drawn seed. Used for
  invariances (swap, reorder, vectorised == reference), which hold exactly only up to ties:
  with a tie, "first index wins" depends on the order, so reordering may pick another pair.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from landmarks.config import MatchConfig
from landmarks.images import decode_image
from landmarks.match import cosine_similarity, mutual_nearest_neighbours, shape_penalty
from landmarks.score import landmark_scores, pair_score
from calc_core.preprocess import InvalidImageError

E = math.e
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
DIMS = st.sampled_from([1, 3, 16])
GENERIC_DIMS = st.sampled_from([2, 3, 16])  # D = 1 has only the directions +1/-1: ties everywhere


def normalise(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.where(norm > 0, x / np.where(norm > 0, norm, 1), 0).astype(np.float32)


@st.composite
def adversarial_descriptors(draw, n=None, dim=None, signed=None):
    n = draw(st.integers(0, 8)) if n is None else n
    dim = draw(DIMS) if dim is None else dim
    signed = draw(st.booleans()) if signed is None else signed
    lo = -1.0 if signed else 0.0
    x = draw(hnp.arrays(np.float64, (n, dim), elements=st.floats(lo, 1.0, allow_nan=False, width=32)))
    return normalise(x)


@st.composite
def adversarial_boxes(draw, n):
    """(n, 2) widths/heights >= 0, including zero-sized and equal boxes."""
    return draw(hnp.arrays(np.float32, (n, 2), elements=st.floats(0, 4000, width=32)))


def has_tied_maxima(sim: np.ndarray) -> bool:
    """Does a row or a column of the similarity matrix reach its maximum more than once?"""
    if sim.size == 0:
        return False
    rows = (sim == sim.max(axis=1, keepdims=True)).sum(axis=1) > 1
    cols = (sim == sim.max(axis=0, keepdims=True)).sum(axis=0) > 1
    return bool(rows.any() or cols.any())


def generic(seed: int, n: int, dim: int, signed: bool) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, dim))
    desc = normalise(x if signed else np.maximum(x, 0) + 1e-3 * rng.random((n, dim)))
    wh = rng.uniform(1, 500, (n, 2)).astype(np.float32)
    return desc, wh


# match terms as they are: the pairwise reference scores a pair alone (the default baseline, "mean",
# takes each landmark's mean over the images scored: test_the_mean_baseline_equals_its_definition)
CONFIGS = st.builds(MatchConfig, cross_check=st.booleans(), shape_term=st.booleans(),
                    normalization=st.sampled_from(["sqrt", "query", "none"]), match_baseline=st.just("none"))


def term_bounds(signed: bool) -> tuple[float, float]:
    # cos in [-1, 1] -> d in [0, 2]; s in [1, e]  =>  1 - d s in [1 - 2e, 1]; (ReLU: cos >= 0 -> [1 - e, 1])
    return (1 - 2 * E if signed else 1 - E) - 1e-5, 1 + 1e-5


# ----------------------------------------------------------------------------------------------
# pair_score


@SETTINGS
@given(data=st.data(), signed=st.booleans(), cfg=CONFIGS)
def test_pair_score_is_finite_and_within_bounds(data, signed: bool, cfg: MatchConfig):
    dim = data.draw(DIMS)
    a = data.draw(adversarial_descriptors(dim=dim, signed=signed))
    b = data.draw(adversarial_descriptors(dim=dim, signed=signed))
    wa, wb = data.draw(adversarial_boxes(len(a))), data.draw(adversarial_boxes(len(b)))
    score, n_pairs = pair_score(a, wa, b, wb, cfg)
    assert math.isfinite(score)
    na, nb = len(a), len(b)
    if na == 0 or nb == 0:
        assert score == 0 and n_pairs == 0
        return
    assert 0 <= n_pairs <= (min(na, nb) if cfg.cross_check else na)
    lo, hi = term_bounds(signed)
    norm = {"sqrt": 1 / math.sqrt(na * nb), "query": 1 / na, "none": 1.0}[cfg.normalization]
    assert n_pairs * lo * norm - 1e-5 <= score <= n_pairs * hi * norm + 1e-5


@SETTINGS
@given(data=st.data(), signed=st.booleans())
def test_each_mutual_pair_term_is_within_bounds(data, signed: bool):
    from landmarks.score import match_terms

    dim = data.draw(DIMS)
    a = data.draw(adversarial_descriptors(dim=dim, signed=signed))
    b = data.draw(adversarial_descriptors(dim=dim, signed=signed))
    wa, wb = data.draw(adversarial_boxes(len(a))), data.draw(adversarial_boxes(len(b)))
    i, j, terms = match_terms(cosine_similarity(a, b), wa, wb, MatchConfig())
    lo, hi = term_bounds(signed)
    assert len(i) == len(j) == len(terms)
    assert np.isfinite(terms).all()
    assert ((terms >= lo) & (terms <= hi)).all(), terms
    s = shape_penalty(wa[i], wb[j])
    assert ((s >= 1 - 1e-6) & (s <= E + 1e-5)).all()


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), na=st.integers(0, 12), nb=st.integers(0, 12), dim=GENERIC_DIMS,
       signed=st.booleans(), shape_term=st.booleans())
def test_pair_score_is_symmetric_with_sqrt_normalisation(seed, na, nb, dim, signed, shape_term):
    a, wa = generic(seed, na, dim, signed)
    b, wb = generic(seed + 1, nb, dim, signed)
    cfg = MatchConfig(cross_check=True, shape_term=shape_term, normalization="sqrt")
    s_ab, n_ab = pair_score(a, wa, b, wb, cfg)
    s_ba, n_ba = pair_score(b, wb, a, wa, cfg)
    assert n_ab == n_ba
    assert s_ab == pytest.approx(s_ba, rel=1e-5, abs=1e-6)


@SETTINGS
# not D = 2: unsigned 2-D descriptors tie exactly often enough, and the first of tied neighbours
# wins, so there the order may legitimately change a match
@given(seed=st.integers(0, 2**32 - 1), na=st.integers(0, 12), nb=st.integers(0, 12), dim=st.sampled_from([3, 16]),
       signed=st.booleans(), cfg=CONFIGS, order=st.randoms(use_true_random=False))
def test_pair_score_ignores_landmark_order(seed, na, nb, dim, signed, cfg, order):
    a, wa = generic(seed, na, dim, signed)
    b, wb = generic(seed + 1, nb, dim, signed)
    # nearly one-hot unsigned 3-D rows can still tie in float32 (cosines that round to 1.0)
    assume(not has_tied_maxima(cosine_similarity(a, b)))
    pa, pb = list(range(na)), list(range(nb))
    order.shuffle(pa)
    order.shuffle(pb)
    s1, n1 = pair_score(a, wa, b, wb, cfg)
    s2, n2 = pair_score(a[pa], wa[pa], b[pb], wb[pb], cfg)
    assert n1 == n2
    assert s1 == pytest.approx(s2, rel=1e-5, abs=1e-6)


def test_identical_images_score_one():
    a, wa = generic(0, 10, 16, signed=False)
    score, n = pair_score(a, wa, a, wa, MatchConfig())
    assert n == 10 and score == pytest.approx(1.0, abs=1e-5)


# ----------------------------------------------------------------------------------------------
# landmark_scores (padded database) == pair_score image by image


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n_query=st.integers(0, 10),
       counts=st.lists(st.integers(0, 9), min_size=0, max_size=6), extra_pad=st.integers(0, 3),
       dim=GENERIC_DIMS, signed=st.booleans(), cfg=CONFIGS, garbage=st.booleans())
def test_vectorised_scores_equal_pair_score(seed, n_query, counts, extra_pad, dim, signed, cfg, garbage):
    q, wq = generic(seed, n_query, dim, signed)
    # P >= 1 as in PlaceDatabase (its pad is at least proposals.n_landmarks >= 1)
    B, P = len(counts), max(max(counts, default=0) + extra_pad, 1)
    rng = np.random.default_rng(seed + 7)
    # padding slots hold zeros or junk: either way they must be ignored
    db_desc = (normalise(rng.normal(size=(B, P, dim))) if garbage else np.zeros((B, P, dim), np.float32))
    db_wh = (rng.uniform(1, 500, (B, P, 2)) if garbage else np.zeros((B, P, 2))).astype(np.float32)
    refs = []
    for k, c in enumerate(counts):
        d, wh = generic(seed + 100 + k, c, dim, signed)
        db_desc[k, :c], db_wh[k, :c] = d, wh
        refs.append(pair_score(q, wq, d, wh, cfg))
    scores, n_matched = landmark_scores(q, wq, db_desc, db_wh, np.asarray(counts, np.int64), cfg)
    assert scores.shape == (B,) and n_matched.shape == (B,)
    assert np.isfinite(scores).all()
    for k, (ref_score, ref_n) in enumerate(refs):
        assert n_matched[k] == ref_n
        assert scores[k] == pytest.approx(ref_score, rel=1e-5, abs=1e-6)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n_query=st.integers(0, 8),
       counts=st.lists(st.integers(0, 7), min_size=0, max_size=5), dim=GENERIC_DIMS, signed=st.booleans(),
       cfg=CONFIGS)
def test_the_mean_baseline_equals_its_definition(seed, n_query, counts, dim, signed, cfg):
    """match_baseline "mean", from the pairwise pieces: each mutual match's term less its query
    landmark's mean nearest-neighbour term over the other images that have landmarks (0 when
    there is none), not below 0."""
    from dataclasses import replace
    from landmarks.score import match_terms, normaliser

    q, wq = generic(seed, n_query, dim, signed)
    B, P = len(counts), max(max(counts, default=0), 1)
    db_desc, db_wh = np.zeros((B, P, dim), np.float32), np.zeros((B, P, 2), np.float32)
    images = []
    for k, c in enumerate(counts):
        d, wh = generic(seed + 100 + k, c, dim, signed)
        db_desc[k, :c], db_wh[k, :c] = d, wh
        images.append((d, wh))
    nearest = {}   # per image with landmarks: each query landmark's term with its nearest neighbour
    for k, (d, wh) in enumerate(images):
        if len(d) and n_query:
            sim = cosine_similarity(q, d)
            j = sim.argmax(axis=1)
            s = shape_penalty(wq, wh[j]) if cfg.shape_term else 1.0
            nearest[k] = 1.0 - (1.0 - np.clip(sim[np.arange(n_query), j].astype(np.float64), -1, 1)) * s
    want = []
    for k, (d, wh) in enumerate(images):
        if not len(d) or not n_query:
            want.append(0.0)
            continue
        others = [v for b, v in nearest.items() if b != k]
        i, _, terms = match_terms(cosine_similarity(q, d), wq, wh, cfg)
        if others:   # a map with one image keeps its terms as they are, as the pairwise reference
            terms = np.maximum(terms - np.mean(others, axis=0)[i], 0.0)
        want.append(float(terms.sum() * normaliser(n_query, len(d), cfg.normalization)))
    got, _ = landmark_scores(q, wq, db_desc, db_wh, np.asarray(counts, np.int64), replace(cfg, match_baseline="mean"))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    if len(nearest) > 1:
        assert (got >= 0).all()


@SETTINGS
@given(data=st.data(), signed=st.booleans(), cfg=CONFIGS, baseline=st.sampled_from(["none", "mean"]))
def test_vectorised_scores_stay_finite_on_adversarial_input(data, signed, cfg, baseline):
    from dataclasses import replace

    cfg = replace(cfg, match_baseline=baseline)
    dim = data.draw(DIMS)
    q = data.draw(adversarial_descriptors(dim=dim, signed=signed))
    counts = data.draw(st.lists(st.integers(0, 5), max_size=4))
    P = max(max(counts, default=0), 1)
    db = np.zeros((len(counts), P, dim), np.float32)
    wh = np.zeros((len(counts), P, 2), np.float32)
    for k, c in enumerate(counts):
        db[k, :c] = data.draw(adversarial_descriptors(n=c, dim=dim, signed=signed))
        wh[k, :c] = data.draw(adversarial_boxes(c))
    scores, n_matched = landmark_scores(q, data.draw(adversarial_boxes(len(q))), db, wh,
                                        np.asarray(counts), cfg)
    assert np.isfinite(scores).all()
    assert ((n_matched >= 0) & (n_matched <= len(q))).all()
    if cfg.cross_check:
        assert (n_matched <= np.asarray(counts, np.int64)).all()


# ----------------------------------------------------------------------------------------------
# mutual nearest neighbours


@SETTINGS
@given(sim=hnp.arrays(np.float32, st.tuples(st.integers(0, 9), st.integers(0, 9)),
                      elements=st.floats(-1, 1, width=32) | st.sampled_from([0.0, 0.5, 1.0])))
def test_mutual_nearest_neighbours_are_truly_mutual(sim: np.ndarray):
    i, j = mutual_nearest_neighbours(sim)
    assert i.shape == j.shape and i.dtype.kind == j.dtype.kind == "i"
    assert len(set(i.tolist())) == len(i) and len(set(j.tolist())) == len(j)  # one partner each
    assert list(i) == sorted(i)
    for a, b in zip(i, j):
        assert sim[a, b] == sim[a].max() and sim[a, b] == sim[:, b].max()
    # complete: every pair that is the first-best both ways is listed
    if sim.size:
        expected = [(a, int(sim[a].argmax())) for a in range(sim.shape[0])
                    if int(sim[:, sim[a].argmax()].argmax()) == a]
        assert list(zip(i.tolist(), j.tolist())) == expected
    else:
        assert len(i) == 0


# ----------------------------------------------------------------------------------------------
# image decoding of arbitrary bytes

PREFIXES = [b"", b"\xff\xd8\xff\xe0\x00\x10JFIF\x00", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR",
            b"BM", b"GIF89a", b"II*\x00", b"MM\x00*", b"RIFF\x00\x00\x00\x00WEBPVP8 ", b"P5\n4 4\n255\n",
            b"P6\n2 2\n255\n"]


def _check_decode(data: bytes) -> None:
    try:
        img = decode_image(data, "fuzz.bin")
    except InvalidImageError as exc:
        assert "fuzz.bin" in str(exc)
        return
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8
    assert img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (3, 4))
    assert img.shape[0] >= 1 and img.shape[1] >= 1


@settings(max_examples=100, deadline=None)
@given(prefix=st.sampled_from(PREFIXES), body=st.binary(max_size=600))
def test_decode_image_on_random_bytes_returns_uint8_or_raises_invalid_image(prefix: bytes, body: bytes):
    _check_decode(prefix + body)


@settings(max_examples=60, deadline=None)
@given(ext=st.sampled_from([".png", ".jpg", ".bmp", ".tiff", ".webp", ".pgm"]),
       cut=st.floats(0, 1), flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 7)), max_size=4),
       seed=st.integers(0, 1000))
def test_decode_image_on_damaged_real_files(ext: str, cut: float, flips, seed: int):
    import cv2

    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (12, 16) if ext == ".pgm" else (12, 16, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(ext, img)
    assume(ok)
    data = bytearray(buf.tobytes()[: max(1, int(len(buf) * cut))] if cut < 1 else buf.tobytes())
    for where, bit in flips:
        data[min(int(where * len(data)), len(data) - 1)] ^= 1 << bit
    _check_decode(bytes(data))
