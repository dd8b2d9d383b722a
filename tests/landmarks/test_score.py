import math

import numpy as np
import pytest

from landmarks.config import MatchConfig
import torch

from landmarks.score import (Quantized, code_sums, first_index_of_max, holistic_scores, landmark_scores, normaliser,
                             pair_score, quantize_8bit)


def _unit(v):
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_score_by_hand():
    # a0 matches b0 exactly (same box); a1 matches b1 at cosine 0.6 with boxes of different width
    a = _unit([[1, 0, 0], [0, 1, 0]])
    b = _unit([[1, 0, 0], [0, 0.6, 0.8]])
    wh_a = np.array([[10, 10], [10, 10]], np.float32)
    wh_b = np.array([[10, 10], [20, 10]], np.float32)
    s, n = pair_score(a, wh_a, b, wh_b, MatchConfig())
    term1 = 1.0
    term2 = 1 - (1 - 0.6) * math.exp(0.5 * 0.5)
    assert n == 2
    assert s == pytest.approx((term1 + term2) / math.sqrt(4), rel=1e-5)
    s_noshape, _ = pair_score(a, wh_a, b, wh_b, MatchConfig(shape_term=False))
    assert s_noshape == pytest.approx((1 + 0.6) / 2, rel=1e-5)
    s_none, _ = pair_score(a, wh_a, b, wh_b, MatchConfig(normalization="none"))
    assert s_none == pytest.approx(term1 + term2, rel=1e-5)


def test_match_baseline_subtracts_each_query_landmarks_mean_term_elsewhere_by_hand():
    # query a0 = e0, a1 = e1; image 0 holds e0, image 1 one landmark at cosines 0.6 (a0) and 0.8
    # (a1), image 2 none (never counted). Mutual matches: a0-image 0 (term 1), a1-image 1 (0.8).
    # Each term loses its landmark's mean nearest-neighbour term in the *other* images with
    # landmarks: a0 in image 1 (0.6), a1 in image 0 (0).
    q = _unit([[1, 0, 0], [0, 1, 0]])
    db = np.zeros((3, 1, 3), np.float32)
    db[0, 0], db[1, 0] = [1, 0, 0], [0.6, 0.8, 0.0]
    wh = np.ones((3, 1, 2), np.float32)
    counts = np.array([1, 1, 0])
    qwh = np.ones((2, 2), np.float32)
    plain, n = landmark_scores(q, qwh, db, wh, counts, MatchConfig(shape_term=False, match_baseline="none"))
    based, n_based = landmark_scores(q, qwh, db, wh, counts, MatchConfig(shape_term=False, match_baseline="mean"))
    np.testing.assert_allclose(plain, [1 / math.sqrt(2), 0.8 / math.sqrt(2), 0], atol=1e-6)
    np.testing.assert_allclose(based, [0.4 / math.sqrt(2), 0.8 / math.sqrt(2), 0], atol=1e-6)
    assert n.tolist() == n_based.tolist() == [1, 1, 0]   # the same mutual matches, other terms
    # a map of one image has no other image: its terms stay as they are
    alone, _ = landmark_scores(q, qwh, db[:1], wh[:1], counts[:1], MatchConfig(shape_term=False))
    np.testing.assert_allclose(alone, plain[:1], atol=1e-9)
    # a term below its landmark's chance counts 0, never less: a0 = e0 is nearest to image 0's
    # landmark (cosine 1/sqrt 2) but that one's mutual match is a1; a0's mutual match in image 1
    # has cosine 0.3 / sqrt(1.09), below a0's term in image 0. a1's term elsewhere (image 1) is
    # negative, so its match in image 0 gains.
    q2 = _unit([[1, 0, 0], [1, 1, 0]])
    db2 = np.zeros((2, 1, 3), np.float32)
    db2[0, 0], db2[1, 0] = _unit([1, 1, 0]), _unit([0.3, -1, 0])
    c0, c1 = 1 / math.sqrt(2), 0.3 / math.sqrt(1.09)            # a0's cosines with images 0 and 1
    d1 = (0.3 - 1) / math.sqrt(2) / math.sqrt(1.09)             # a1's cosine with image 1
    based2, n2 = landmark_scores(q2, qwh, db2, wh[:2], np.array([1, 1]),
                                 MatchConfig(shape_term=False, match_baseline="mean"))
    assert n2.tolist() == [1, 1] and c1 < c0 and d1 < 0
    np.testing.assert_allclose(based2, [(1 - d1) / math.sqrt(2), 0.0], atol=1e-6)


def test_cross_check_off_counts_every_query_landmark():
    a = _unit([[1, 0], [0.9, 0.1]])   # both prefer b0; only a0 is mutual
    b = _unit([[1, 0], [0, 1]])
    wh = np.ones((2, 2), np.float32)
    _, n_on = pair_score(a, wh, b, wh, MatchConfig(cross_check=True))
    _, n_off = pair_score(a, wh, b, wh, MatchConfig(cross_check=False))
    assert (n_on, n_off) == (1, 2)


def test_identical_images_score_one():
    rng = np.random.default_rng(0)
    d = _unit(rng.random((7, 16)))
    wh = rng.uniform(5, 50, (7, 2)).astype(np.float32)
    s, n = pair_score(d, wh, d, wh, MatchConfig())
    assert n == 7 and s == pytest.approx(1.0, abs=1e-5)


def test_empty_sides_score_zero():
    d = _unit(np.ones((3, 4)))
    wh = np.ones((3, 2), np.float32)
    e, ewh = np.zeros((0, 4), np.float32), np.zeros((0, 2), np.float32)
    assert pair_score(d, wh, e, ewh, MatchConfig()) == (0.0, 0)
    assert pair_score(e, ewh, d, wh, MatchConfig()) == (0.0, 0)
    assert pair_score(e, ewh, e, ewh, MatchConfig(normalization="none")) == (0.0, 0)


def test_symmetry():
    rng = np.random.default_rng(1)
    a, b = _unit(rng.random((5, 8))), _unit(rng.random((9, 8)))
    wa, wb = rng.uniform(1, 9, (5, 2)), rng.uniform(1, 9, (9, 2))
    assert pair_score(a, wa, b, wb, MatchConfig())[0] == pytest.approx(pair_score(b, wb, a, wa, MatchConfig())[0])


# the pairwise reference scores a pair alone, so with match terms as they are: the default
# match_baseline "mean" takes each landmark's mean over the images scored together
# (test_match_baseline_subtracts_each_query_landmarks_mean_term_elsewhere_by_hand)
PLAIN = dict(match_baseline="none")


@pytest.mark.parametrize("cfg", [MatchConfig(**PLAIN), MatchConfig(cross_check=False, **PLAIN),
                                 MatchConfig(shape_term=False, **PLAIN), MatchConfig(normalization="query", **PLAIN),
                                 MatchConfig(normalization="none", **PLAIN)])
def test_vectorised_database_scores_equal_the_pairwise_reference(cfg):
    rng = np.random.default_rng(2)
    P, D = 6, 12
    counts = np.array([6, 3, 0, 1, 5])
    db = np.zeros((len(counts), P, D), np.float32)
    wh = np.zeros((len(counts), P, 2), np.float32)
    for b, c in enumerate(counts):
        db[b, :c] = _unit(rng.random((c, D))) if c else 0
        wh[b, :c] = rng.uniform(1, 30, (c, 2))
    q, qwh = _unit(rng.random((4, D))), rng.uniform(1, 30, (4, 2)).astype(np.float32)
    scores, n_mutual = landmark_scores(q, qwh, db.astype(np.float16), wh, counts, cfg)
    for b, c in enumerate(counts):
        ref, n = pair_score(q, qwh, db[b, :c].astype(np.float16).astype(np.float32), wh[b, :c], cfg)
        # float16 storage is widened to float32 before the product: same numbers as the reference
        assert scores[b] == pytest.approx(ref, abs=1e-5)
        assert n_mutual[b] == n
    assert scores.dtype == np.float64 and n_mutual.dtype == np.int64
    chunked, chunked_n = landmark_scores(q, qwh, db.astype(np.float16), wh, counts, cfg, chunk=2)  # 2+2+1 images
    np.testing.assert_allclose(chunked, scores, atol=1e-6)
    np.testing.assert_array_equal(chunked_n, n_mutual)
    exact, _ = landmark_scores(q, qwh, db, wh, counts, cfg)  # float32 storage: float32 product
    for b, c in enumerate(counts):
        assert exact[b] == pytest.approx(pair_score(q, qwh, db[b, :c], wh[b, :c], cfg)[0], abs=1e-5)


@pytest.mark.parametrize("cross_check", [True, False])
def test_vectorised_scores_equal_the_reference_with_exact_ties(cross_check):
    """Duplicated and one-hot landmarks tie exactly (cosines 1 and 0 everywhere): the first of the
    tied neighbours must win in both directions, as in the reference, whatever the block size."""
    rng = np.random.default_rng(7)
    cfg = MatchConfig(cross_check=cross_check, **PLAIN)
    P, D = 5, 4
    eye = np.eye(D, dtype=np.float32)
    for trial in range(30):
        counts = rng.integers(0, P + 1, 6)
        db = np.zeros((len(counts), P, D), np.float32)
        wh = np.zeros((len(counts), P, 2), np.float32)
        for b, c in enumerate(counts):
            db[b, :c] = eye[rng.integers(0, D, c)]           # repeats: exact ties among database rows
            wh[b, :c] = rng.integers(1, 4, (c, 2))
        n = int(rng.integers(1, 6))
        q, qwh = eye[rng.integers(0, D, n)], rng.integers(1, 4, (n, 2)).astype(np.float32)
        for chunk in (1, 2, 64):
            scores, n_mutual = landmark_scores(q, qwh, db.astype(np.float16), wh, counts, cfg, chunk=chunk)
            for b, c in enumerate(counts):
                ref, n_ref = pair_score(q, qwh, db[b, :c], wh[b, :c], cfg)
                assert n_mutual[b] == n_ref, (trial, chunk, b)
                assert scores[b] == pytest.approx(ref, abs=1e-6), (trial, chunk, b)


def test_landmark_scores_on_empty_database_and_query():
    cfg = MatchConfig()
    s, n = landmark_scores(np.zeros((3, 4), np.float32), np.ones((3, 2)), np.zeros((0, 5, 4)), np.zeros((0, 5, 2)),
                           np.zeros(0, int), cfg)
    assert s.shape == (0,) and n.shape == (0,)
    s, n = landmark_scores(np.zeros((0, 4), np.float32), np.ones((0, 2)), np.zeros((2, 5, 4)), np.zeros((2, 5, 2)),
                           np.array([5, 5]), cfg)
    assert s.tolist() == [0, 0]


def test_normaliser_values():
    np.testing.assert_allclose(normaliser(4, np.array([9, 0]), "sqrt"), [1 / 6, 0])
    np.testing.assert_allclose(normaliser(4, np.array([9]), "query"), [0.25])
    np.testing.assert_allclose(normaliser(0, np.array([9]), "none"), [0])
    with pytest.raises(ValueError, match="accepted"):
        normaliser(1, 1, "max")


def test_holistic_scores_are_cosines():
    db = _unit([[1, 0], [0, 1], [1, 1]])
    np.testing.assert_allclose(holistic_scores(_unit([1, 0]), db), [1, 0, math.sqrt(0.5)], atol=1e-6)
    assert holistic_scores(_unit([1, 0]), np.zeros((0, 2))).shape == (0,)


def test_first_index_of_max_takes_the_first_of_ties():
    x = torch.tensor([[[1.0, 3.0, 3.0], [2.0, 2.0, 0.0]], [[3.0, 3.0, 1.0], [2.0, -1.0, 5.0]]])   # (2, 2, 3)
    assert first_index_of_max(x, x.amax(dim=2, keepdim=True), dim=2).tolist() == [[1, 0], [0, 2]]
    assert first_index_of_max(x, x.amax(dim=0, keepdim=True), dim=0).tolist() == [[1, 0, 0], [0, 0, 1]]
    rng = np.random.default_rng(0)
    y = torch.from_numpy(rng.integers(0, 4, (7, 5, 9)).astype(np.float32))    # many ties
    for dim in (0, 1, 2):
        expected = np.argmax(y.numpy(), axis=dim)                               # numpy: first of ties
        assert first_index_of_max(y, y.amax(dim=dim, keepdim=True), dim).numpy().tolist() == expected.tolist()
    neg = torch.tensor([[-torch.inf, -torch.inf], [-2.0, -torch.inf]])
    assert first_index_of_max(neg, neg.amax(dim=1, keepdim=True), 1).tolist() == [0, 0]
    # the arithmetic test for "equals the max" must tell apart neighbours one subnormal apart
    sub = float(np.finfo(np.float32).smallest_subnormal)
    tiny = torch.tensor([[0.0, sub, sub, 0.0], [sub, 0.0, 2 * sub, 2 * sub]])
    assert first_index_of_max(tiny, tiny.amax(dim=1, keepdim=True), 1).tolist() == [1, 2]
    one = torch.tensor([[np.nextafter(np.float32(1), np.float32(0)), 1.0, 1.0]])
    scratch = torch.empty_like(one)
    assert first_index_of_max(one, one.amax(dim=1, keepdim=True), 1, scratch=scratch).tolist() == [1]
    # float64 needs its own scale: with float32's 2^127, a 1e-320 gap would not outweigh an index
    wide = torch.tensor([[0.0, 1e-320, 1e-320], [0.5, 0.5, 1.0]], dtype=torch.float64)
    assert first_index_of_max(wide, wide.amax(dim=1, keepdim=True), 1).tolist() == [1, 2]
    with pytest.raises(ValueError, match="scratch must match"):
        first_index_of_max(one, one.amax(dim=1, keepdim=True), 1, scratch=torch.empty(3))
    with pytest.raises(TypeError, match="float16"):
        first_index_of_max(one.half(), one.half().amax(dim=1, keepdim=True), 1)


def test_quantize_8bit_by_hand():
    q = quantize_8bit(np.array([[0.0, 0.25, 1.0], [0.0, 0.0, 0.0], [0.2, 0.0, 0.05]], np.float32))
    assert q.codes.dtype == np.int8 and q.scale.dtype == np.float32 and q.code_sum.dtype == np.int32
    np.testing.assert_allclose(q.scale, [1 / 255, 0, 0.2 / 255], rtol=1e-6)
    u = q.codes.astype(int) + 128
    assert u.tolist() == [[0, 64, 255], [0, 0, 0], [255, 0, 64]]       # 63.75 -> 64
    assert q.code_sum.tolist() == [319, 0, 319] == code_sums(q.codes).tolist()
    np.testing.assert_allclose(q.dequantize(), [[0, 64 / 255, 1], [0, 0, 0], [0.2, 0, 0.2 * 64 / 255]], atol=1e-7)
    assert quantize_8bit(np.zeros((2, 4, 8), np.float32)).scale.shape == (2, 4)
    with pytest.raises(ValueError, match="non-negative"):
        quantize_8bit(np.array([[0.5, -0.1]], np.float32))


def test_8bit_storage_scores_equal_float_when_quantisation_is_exact():
    """Descriptors whose entries are integer multiples of max/255 quantise without error, so the
    integer product (with its offset terms) gives the float scores up to float rounding."""
    rng = np.random.default_rng(3)

    def exact(shape):
        v = rng.integers(0, 200, shape).astype(np.float32)
        v[..., 0] = 255
        return v / np.linalg.norm(v, axis=-1, keepdims=True)
    db = exact((70, 5, 32))                   # 70 images: more than one 64-image block
    counts = rng.integers(0, 6, 70)
    counts[:3] = [5, 3, 0]
    db[np.arange(5)[None, :] >= counts[:, None]] = 0
    wh = rng.uniform(10, 50, (70, 5, 2)).astype(np.float32)
    q = np.concatenate([db[0, :4], exact((2, 32))])
    q_wh = rng.uniform(10, 50, (6, 2)).astype(np.float32)
    db8 = quantize_8bit(db)
    np.testing.assert_allclose(db8.dequantize(), db, atol=1e-6)
    for cfg in (MatchConfig(), MatchConfig(cross_check=False), MatchConfig(shape_term=False)):
        s_ref, n_ref = landmark_scores(q, q_wh, db, wh, counts, cfg)
        s8, n8 = landmark_scores(q, q_wh, db8, wh, counts, cfg)
        np.testing.assert_allclose(s8, s_ref, atol=1e-5)
        assert n8.tolist() == n_ref.tolist()
        assert isinstance(db8[2:9], Quantized) and landmark_scores(q, q_wh, db8[2:9], wh[2:9], counts[2:9], cfg)[1].tolist() == n_ref[2:9].tolist()


def test_landmark_scores_input_checks():
    rng = np.random.default_rng(4)
    db = _unit(rng.random((3, 4, 8)))
    wh = np.full((3, 4, 2), 10, np.float32)
    q = _unit(rng.random((5, 8)))
    q_wh = np.full((5, 2), 10, np.float32)
    counts = np.array([4, 2, 0])
    ref = landmark_scores(q, q_wh, db, wh, counts, MatchConfig())
    wide = landmark_scores(q[::-1].copy()[::-1], q_wh, db.astype(np.float64), wh, counts, MatchConfig())
    np.testing.assert_allclose(wide[0], ref[0], atol=1e-6)        # float64 storage, strided query
    bad = q.copy()
    bad[2, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        landmark_scores(bad, q_wh, db, wh, counts, MatchConfig())
    with pytest.raises(TypeError, match="Quantized"):
        landmark_scores(q, q_wh, (db * 100).astype(np.int8), wh, counts, MatchConfig())
    np.testing.assert_allclose(holistic_scores(q[0][::-1], q[:, ::-1]), q @ q[0], atol=1e-6)
