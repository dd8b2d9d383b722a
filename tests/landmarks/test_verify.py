"""Spatial verification: hand-made box layouts with known consistent matches, then real images."""
import math
import re

import numpy as np
import pytest

from landmarks.config import MatchConfig, RecognizerConfig, VerifyConfig
from landmarks.score import LandmarkMatches
from landmarks.verify import consistent_matches, verification_factors, normalised_geometry, verified_scores
from shared_data import SHARED, needs_bing

SIZE = (300, 400)          # width, height: diagonal 500 pixels
CFG = VerifyConfig(inconsistent_weight=0.0)   # hard; position_tolerance 0.1 (50 px here), scale_tolerance 2


def _boxes(centres, sides):
    """Square boxes of the given sides around the given centres (pixels)."""
    c = np.asarray(centres, np.float64)
    h = np.asarray(sides, np.float64)[:, None] / 2
    return np.concatenate([c - h, c + h], axis=1).astype(np.float32)


A = _boxes([[50, 50], [250, 60], [150, 300], [40, 350]], [40, 60, 30, 50])


def test_normalised_geometry_by_hand():
    centres, log_size = normalised_geometry(np.array([[0, 0, 30, 40]], np.float32), SIZE)
    np.testing.assert_allclose(centres, [[15 / 500, 20 / 500]])
    np.testing.assert_allclose(log_size, [math.log(math.sqrt(1200) / 500)])
    # a degenerate box counts as one pixel, not log(0)
    assert np.isfinite(normalised_geometry(np.array([[5, 5, 5, 5]], np.float32), SIZE)[1]).all()


def test_a_common_shift_and_scale_keeps_every_match():
    b = _boxes(np.array([[50, 50], [250, 60], [150, 300], [40, 350]]) * 0.8 + [20, -10], [32, 48, 24, 40])
    assert consistent_matches(A, SIZE, b, SIZE, np.ones(4), CFG).all()


def test_the_same_layout_at_another_resolution_is_consistent():
    half = A / 2
    assert consistent_matches(A, SIZE, half, (150, 200), np.ones(4), CFG).all()


def test_a_displaced_match_is_rejected_at_the_tolerance_by_hand():
    for dx, inlier in [(45.0, True), (55.0, False)]:     # 0.09 and 0.11 of the 500 px diagonal
        b = A.copy()
        b[3, [0, 2]] += dx
        got = consistent_matches(A, SIZE, b, SIZE, np.ones(4), CFG)
        assert got.tolist() == [True, True, True, inlier]


def test_a_match_of_another_size_is_rejected_unless_the_tolerance_allows_it():
    b = A.copy()
    b[1] = _boxes([[250, 60]], [60 * 3])[0]               # same centre, three times the side
    assert consistent_matches(A, SIZE, b, SIZE, np.ones(4), CFG).tolist() == [True, False, True, True]
    loose = VerifyConfig(scale_tolerance=4.0)
    assert consistent_matches(A, SIZE, b, SIZE, np.ones(4), loose).all()


def test_the_heavier_placement_wins():
    # matches 0, 1 agree with each other, 2, 3 with each other (another shift), far apart
    b = A.copy()
    b[2:, [0, 2]] += 200
    assert consistent_matches(A, SIZE, b, SIZE, [1.0, 1.0, 0.5, 0.5], CFG).tolist() == [True, True, False, False]
    assert consistent_matches(A, SIZE, b, SIZE, [0.5, 0.5, 1.0, 1.0], CFG).tolist() == [False, False, True, True]


def test_no_matches_and_mismatched_inputs():
    assert consistent_matches(np.zeros((0, 4)), SIZE, np.zeros((0, 4)), SIZE, np.zeros(0), CFG).shape == (0,)
    # matches that carry nothing (terms at or below 0) support no placement: none is consistent,
    # though all four agree on one (the first model used to win the tie)
    assert not consistent_matches(A, SIZE, A.copy(), SIZE, np.zeros(4), CFG).any()
    assert not consistent_matches(A, SIZE, A.copy(), SIZE, [-0.2, 0.0, -0.1, 0.0], CFG).any()
    with pytest.raises(ValueError, match="disagree"):
        consistent_matches(A, SIZE, A[:3], SIZE, np.ones(4), CFG)


def test_verified_scores_by_hand():
    # query landmarks 0..3 = A; image 0 holds A with box 3 moved far away, image 1 has no match
    db_boxes = np.zeros((2, 4, 4), np.float32)
    db_boxes[0] = A
    db_boxes[0, 3, [0, 2]] += 200
    matched = np.zeros((4, 2), bool)
    matched[:, 0] = True
    j = np.tile(np.arange(4)[:, None], (1, 2))
    terms = np.where(matched, [[0.9], [0.8], [0.7], [0.6]], 0.0)
    scores, inliers = verified_scores(A, SIZE, db_boxes, np.array([SIZE, SIZE]), LandmarkMatches(matched, j, terms),
                                      np.array([0.25, 0.5]), CFG)
    np.testing.assert_allclose(scores, [(0.9 + 0.8 + 0.7) * 0.25, 0.0])
    assert inliers.tolist() == [3, 0]


def test_an_inconsistent_match_counts_its_weight_by_hand():
    # as above: box 3 of image 0 is displaced, so match 3 (term 0.6) is the one inconsistent match
    db_boxes = A.copy()[None]
    db_boxes[0, 3, [0, 2]] += 200
    matches = LandmarkMatches(np.ones((4, 1), bool), np.arange(4)[:, None], np.array([[0.9], [0.8], [0.7], [0.6]]))
    for weight, expected in [(0.0, 2.4), (0.25, 2.4 + 0.15), (1.0, 3.0)]:
        cfg = VerifyConfig(inconsistent_weight=weight)
        scores, inliers = verified_scores(A, SIZE, db_boxes, np.array([SIZE]), matches, np.array([0.5]), cfg)
        assert scores[0] == pytest.approx(expected * 0.5) and inliers.tolist() == [3]   # inliers do not change
    np.testing.assert_array_equal(verification_factors(np.array([True, False]), VerifyConfig(inconsistent_weight=0.3)),
                                  [1.0, 0.3])


def test_config_rejects_bad_tolerances():
    with pytest.raises(Exception, match="position_tolerance"):
        RecognizerConfig.from_dict({"verification": {"position_tolerance": 0.0}})
    with pytest.raises(Exception, match="scale_tolerance"):
        RecognizerConfig.from_dict({"verification": {"scale_tolerance": 1.0}})
    for bad in (-0.1, 1.5):
        with pytest.raises(Exception, match="inconsistent_weight"):
            RecognizerConfig.from_dict({"verification": {"inconsistent_weight": bad}})


# -- through the database -------------------------------------------------------------------
@pytest.fixture
def recognizer():
    from calc_core import CalcEncoder
    from landmarks.recognizer import PlaceRecognizer

    # match terms as they are: these tests work out verified scores by hand (the default baseline
    # would take each landmark's term in the other image off, ~1 for these copied descriptors)
    return PlaceRecognizer(RecognizerConfig(matching=MatchConfig(match_baseline="none")),
                           encoder=CalcEncoder.untrained(0, precision="fp32"))


def _description(rng, boxes, size=SIZE):
    from landmarks.recognizer import ImageDescription

    lm = rng.random((len(boxes), 1064)).astype(np.float32)
    lm /= np.linalg.norm(lm, axis=1, keepdims=True)
    h = rng.random(1064).astype(np.float32)
    return ImageDescription(boxes=np.asarray(boxes, np.float32), landmarks=lm, holistic=h / np.linalg.norm(h),
                            image_size=size)


def test_database_reports_inliers_and_ranks_the_consistent_layout_first(recognizer):
    from landmarks.database import PlaceDatabase

    rng = np.random.default_rng(3)
    boxes = _boxes(rng.uniform(40, 260, (8, 2)), rng.uniform(20, 60, 8))
    stored = _description(rng, boxes)
    scrambled = _description(rng, boxes[::-1].copy())          # same descriptors, boxes swapped around
    scrambled.landmarks, scrambled.holistic = stored.landmarks.copy(), stored.holistic.copy()
    db = PlaceDatabase(recognizer)
    db.add("same layout", stored)
    db.add("scrambled", scrambled)
    query = _description(rng, boxes)
    query.landmarks, query.holistic = stored.landmarks.copy(), stored.holistic.copy()
    recognizer.config.verification.inconsistent_weight = 0.0    # hard verification first
    best, second = db.query(query, k=2, method="landmarks")
    assert best.key == "same layout" and best.n_mutual == best.inliers == 8
    assert best.verified_score == pytest.approx(best.score) and best.score == pytest.approx(1.0, abs=1e-5)
    assert second.key == "scrambled" and second.n_mutual == 8 and second.inliers < 8
    assert second.score < best.score
    recognizer.config.verification.enabled = False
    try:
        unverified = db.query(query, k=2, method="landmarks")
    finally:
        recognizer.config.verification.enabled = True
    # unverified, the two tie: every mutual match counts whatever its place
    assert [m.inliers for m in unverified] == [0, 0] and unverified[0].verified_score is None
    assert unverified[0].score == pytest.approx(unverified[1].score)
    # soft verification: the scrambled layout gets back a share of its inconsistent matches
    recognizer.config.verification.inconsistent_weight = 1.0
    try:
        every = {m.key: m for m in db.query(query, k=2, method="landmarks")}
        recognizer.config.verification.inconsistent_weight = 0.5
        half = {m.key: m for m in db.query(query, k=2, method="landmarks")}
    finally:
        recognizer.config.verification.inconsistent_weight = VerifyConfig().inconsistent_weight
    assert every["scrambled"].score == pytest.approx(unverified[1].score)      # weight 1 = verification off
    assert every["scrambled"].inliers == second.inliers                        # still counted as verified
    assert half["scrambled"].score == pytest.approx((second.score + every["scrambled"].score) / 2)
    assert half["same layout"].score == pytest.approx(best.score)              # nothing inconsistent to add


@needs_bing
def test_a_true_real_pair_keeps_more_inliers_than_a_wrong_one(bing_dir):
    """Gardens Point day_left vs day_right, frames 100: the same place from the other side of the
    path keeps more spatially consistent landmark matches than a place 60 frames away."""
    from landmarks.database import PlaceDatabase
    from landmarks.images import load_image
    from landmarks.recognizer import PlaceRecognizer

    root = SHARED / "data" / "GardensPoint"
    if not (root / "day_right").is_dir():
        pytest.skip(f"Gardens Point not found at {root}")
    cfg = RecognizerConfig()
    cfg.proposals.bing_dir = str(bing_dir)
    rec = PlaceRecognizer(cfg)
    db = PlaceDatabase(rec)
    for frame in (100, 160):
        db.add(str(frame), load_image(root / "day_right" / f"Image{frame:03d}.jpg"))
    matches = {m.key: m for m in db.query(load_image(root / "day_left" / "Image100.jpg"), k=2, method="landmarks")}
    assert matches["100"].inliers > matches["160"].inliers
    assert matches["100"].score > matches["160"].score


@needs_bing
def test_the_default_counts_a_tenth_of_the_inconsistent_matches_and_match_prints_it(bing_dir, capsys, monkeypatch,
                                                                                     tmp_path):
    """A real true pair (Gardens Point frame 100 from both sides of the path) has inconsistent
    matches: its default verified score lies a tenth of the way from the hard one to the
    unverified one, and ``match A B`` prints the pair's scores as the database gives them (it scores
    the float32 descriptions, the map its float16 copy: a near-tie may flip a match or two)."""
    from landmarks.cli import main
    from landmarks.database import PlaceDatabase
    from landmarks.images import load_image
    from landmarks.recognizer import PlaceRecognizer

    root = SHARED / "data" / "GardensPoint"
    if not (root / "day_right").is_dir():
        pytest.skip(f"Gardens Point not found at {root}")
    a, b = root / "day_left" / "Image100.jpg", root / "day_right" / "Image100.jpg"
    cfg = RecognizerConfig()
    cfg.proposals.bing_dir = str(bing_dir)
    rec = PlaceRecognizer(cfg)
    db = PlaceDatabase(rec)
    db.add("b", load_image(b))
    query = rec.describe(load_image(a))
    soft = db.query(query, k=1, method="landmarks")[0]
    rec.config.verification.inconsistent_weight = 0.0
    hard = db.query(query, k=1, method="landmarks")[0]
    rec.config.verification.enabled = False
    every = db.query(query, k=1, method="landmarks")[0]
    assert soft.n_mutual > soft.inliers == hard.inliers > 0                  # some matches are off the placement
    assert hard.verified_score < soft.verified_score < every.score
    assert soft.verified_score == pytest.approx(hard.verified_score + 0.1 * (every.score - hard.verified_score))
    monkeypatch.setenv("LANDMARKS_BING_DIR", str(bing_dir))
    assert main(["match", str(a), str(b)]) == 0
    printed = capsys.readouterr().out
    got = re.fullmatch(r"landmark score ([0-9.]+) \((\d+) mutual matches of \d+ x \d+ landmarks\); verified ([0-9.]+) "
                       r"\((\d+) spatially consistent\); holistic cosine [0-9.]+\n", printed)
    assert got, printed
    score, mutual, verified, consistent = float(got[1]), int(got[2]), float(got[3]), int(got[4])
    assert score == pytest.approx(every.score, abs=1e-3) and abs(mutual - every.n_mutual) <= 2
    assert verified == pytest.approx(soft.verified_score, abs=1e-3) and abs(consistent - soft.inliers) <= 2
    off = tmp_path / "off.toml"
    off.write_text("[verification]\nenabled = false\n")
    assert main(["match", str(a), str(b), "--config", str(off)]) == 0
    printed = capsys.readouterr().out
    assert "verification off" in printed and "verified" not in printed


def test_batched_verification_equals_the_per_pair_reference():
    """verified_scores over many images at once = consistent_matches image by image, including
    images without matches, ties, and chunk boundaries."""
    rng = np.random.default_rng(11)
    n, B, P = 9, 7, 6
    query_boxes = _boxes(rng.uniform(50, 250, (n, 2)), rng.uniform(20, 60, n))
    db_boxes = np.zeros((B, P, 4), np.float32)
    for b in range(B):
        db_boxes[b] = _boxes(rng.uniform(50, 250, (P, 2)), rng.uniform(20, 60, P))
    db_boxes[2, :3] = query_boxes[:3] + 10          # one image with a consistent subset
    sizes = np.array([SIZE] * B)
    sizes[4] = (600, 800)
    matched = rng.random((n, B)) < 0.6
    matched[:, 5] = False                           # an image without matches
    j = rng.integers(0, P, (n, B))
    j[:3, 2] = np.arange(3)
    matched[:3, 2] = True
    terms = np.where(matched, np.round(rng.uniform(0.2, 1.0, (n, B)), 1), 0.0)   # rounded: ties happen
    matched[:4, 6] = True
    terms[:, 6] = 0.0                               # matches whose terms are all 0 (match_baseline "mean")
    m = LandmarkMatches(matched, j, terms)
    # junk in the unmatched entries (their terms are 0 by contract): padding must count for nothing
    junk = LandmarkMatches(matched, j, np.where(matched, terms, rng.uniform(0.2, 1.0, (n, B))))
    norm = rng.uniform(0.1, 1.0, B)
    for chunk, cfg, given in [(1, CFG, m), (3, CFG, m), (128, CFG, m), (3, VerifyConfig(inconsistent_weight=0.2), m),
                              (3, VerifyConfig(inconsistent_weight=0.2), junk)]:
        scores, inliers = verified_scores(query_boxes, SIZE, db_boxes, sizes, given, norm, cfg, chunk=chunk)
        for b in range(B):
            i, jj, t = m.pairs(b)
            keep = consistent_matches(query_boxes[i], SIZE, db_boxes[b][jj], sizes[b], t, cfg)
            assert inliers[b] == keep.sum()
            weighted = t[keep].sum() + cfg.inconsistent_weight * t[~keep].sum()
            assert scores[b] == pytest.approx(weighted * norm[b])
    assert inliers[5] == 0 and inliers[2] >= 3 and inliers[6] == 0 and m.matched[:, 6].sum() >= 4


def test_a_size_ratio_of_exactly_the_tolerance_is_out_in_both_implementations():
    """BING's boxes come in sizes a factor 2 apart: a ratio of exactly scale_tolerance must fall
    on the same side whatever the float precision (float32 rounding once split such pairs)."""
    b = A.copy()
    b[1] = _boxes([[250, 60]], [60 * 2])[0]               # same centre, exactly twice the side
    assert consistent_matches(A, SIZE, b, SIZE, np.ones(4), CFG).tolist() == [True, False, True, True]
    matches = LandmarkMatches(np.ones((4, 1), bool), np.arange(4)[:, None], np.ones((4, 1)))
    _, inliers = verified_scores(A, SIZE, b[None], np.array([SIZE]), matches, np.ones(1), CFG)
    assert inliers.tolist() == [3]
    nearly = b.copy()
    nearly[1] = _boxes([[250, 60]], [60 * 1.95])[0]
    assert consistent_matches(A, SIZE, nearly, SIZE, np.ones(4), CFG).all()
