import numpy as np
import pytest

from calc_core import CalcEncoder
from landmarks import (DatabaseError, ImageDescription, PlaceDatabase, PlaceRecognizer, RecognizerConfig,
                       calibrate_threshold)
from landmarks.config import CropConfig, MatchConfig, ProposalConfig, VerifyConfig


def _desc(rng, n, image_size=(640, 480)):
    lm = rng.random((n, 1064)).astype(np.float32)
    lm /= np.linalg.norm(lm, axis=1, keepdims=True)
    x0 = rng.uniform(0, 300, n)
    y0 = rng.uniform(0, 200, n)
    boxes = np.stack([x0, y0, x0 + rng.uniform(20, 300, n), y0 + rng.uniform(20, 250, n)], 1).astype(np.float32)
    h = rng.random(1064).astype(np.float32)
    return ImageDescription(boxes=boxes, landmarks=lm, holistic=h / np.linalg.norm(h), image_size=image_size)


def _database(recognizer, descs):
    """A database holding ``descs`` under the keys "0", "1", ..."""
    db = PlaceDatabase(recognizer)
    for k, d in enumerate(descs):
        db.add(str(k), d)
    return db


@pytest.fixture
def recognizer():
    # landmark scoring itself is tested here, so the method is landmarks rather than the default fusion
    # (and uncentred, as int8 storage needs), with the match terms as they are, so that scores can be
    # worked out pair by pair (the default baseline: test_match_baseline_is_taken_over_the_images_scored)
    return PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=8),
                                            crops=CropConfig(centre=False),
                                            matching=MatchConfig(method="landmarks", match_baseline="none")),
                           encoder=CalcEncoder.untrained(0, precision="fp32"))


def test_query_ranks_the_same_place_first(recognizer):
    rng = np.random.default_rng(0)
    db = PlaceDatabase(recognizer)
    descs = [_desc(rng, 8) for _ in range(5)]
    for k, d in enumerate(descs):
        db.add(f"place{k}", d)
    assert len(db) == 5 and "place3" in db
    matches = db.query(descs[3], k=3)
    assert [m.key for m in matches][0] == "place3"
    assert matches[0].method == "landmarks" and matches[0].n_mutual == 8
    assert matches[0].score == pytest.approx(1.0, abs=1e-3)  # float16 storage
    assert matches[0].score >= matches[1].score >= matches[2].score


def test_match_baseline_is_taken_over_the_images_scored():
    """With the default match_baseline "mean" a query's landmark scores are landmark_scores over
    the images it scores: the whole map exhaustively, the holistic shortlist in a two-stage query
    (so the same stored image scores otherwise in a larger list)."""
    from landmarks.score import landmark_scores, pad_landmarks

    rng = np.random.default_rng(3)
    descs = [_desc(rng, 8) for _ in range(6)]
    q = _desc(rng, 8)
    for shortlist in (0, 3):
        matching = MatchConfig(method="landmarks", shortlist=shortlist)
        assert matching.match_baseline == "mean"
        rec = PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=8),
                                               crops=CropConfig(centre=False), matching=matching,
                                               verification=VerifyConfig(enabled=False)),
                              encoder=CalcEncoder.untrained(0, precision="fp32"))
        db = _database(rec, descs)
        got = {m.key: m.score for m in db.query(q, k=6) if m.method == "landmarks"}
        scored = sorted(got, key=int) if shortlist else [str(k) for k in range(6)]
        assert len(got) == (3 if shortlist else 6)
        stored = [descs[int(k)] for k in scored]
        lm, wh, counts = pad_landmarks([d.landmarks.astype(np.float16).astype(np.float32) for d in stored],
                                       [d.box_sizes for d in stored])
        want, _ = landmark_scores(q.landmarks, q.box_sizes, lm, wh, counts, matching)
        np.testing.assert_allclose([got[k] for k in scored], want, atol=1e-6)
        plain, _ = landmark_scores(q.landmarks, q.box_sizes, lm, wh, counts, MatchConfig(match_baseline="none"))
        assert (want < plain).all()    # every image's terms lose their landmarks' means


def test_fallback_to_holistic_when_few_landmarks(recognizer):
    rng = np.random.default_rng(1)
    db = PlaceDatabase(recognizer)
    db.add("rich", _desc(rng, 8))
    db.add("poor", _desc(rng, 2))
    q = _desc(rng, 8)
    used = {m.key: m.method for m in db.query(q, k=2)}
    assert used == {"rich": "landmarks", "poor": "holistic"}
    assert all(m.method == "holistic" for m in db.query(_desc(rng, 1), k=2))
    assert all(m.method == "holistic" for m in db.query(q, k=2, method="holistic"))


def test_empty_database_and_duplicate_keys(recognizer):
    db = PlaceDatabase(recognizer)
    rng = np.random.default_rng(2)
    assert db.query(_desc(rng, 5)) == []
    assert db.relocalise(_desc(rng, 5), 0.0) is None
    db.add("a", _desc(rng, 5))
    with pytest.raises(KeyError, match="already"):
        db.add("a", _desc(rng, 5))
    with pytest.raises(ValueError, match="k must"):
        db.query(_desc(rng, 5), k=0)


def test_growth_beyond_capacity_and_more_landmarks_than_padding(recognizer):
    rng = np.random.default_rng(3)
    descs = [_desc(rng, 8 if k % 7 else 20) for k in range(40)]
    db = _database(recognizer, descs)
    for k in (0, 7, 39):
        assert db.query(descs[k], k=1)[0].key == str(k)
        np.testing.assert_allclose(db.description(str(k)).landmarks, descs[k].landmarks, atol=1e-3)


def test_save_load_round_trip(recognizer, tmp_path):
    rng = np.random.default_rng(4)
    db = PlaceDatabase(recognizer)
    descs = [_desc(rng, 3 + k) for k in range(6)]
    for k, d in enumerate(descs):
        db.add(f"k{k}", d)
    db.save(tmp_path / "db.npz")
    loaded = PlaceDatabase.load(tmp_path / "db.npz", recognizer)
    assert loaded.keys == db.keys
    for d in descs:
        assert [(m.key, m.score, m.method) for m in loaded.query(d, k=6)] == \
               [(m.key, m.score, m.method) for m in db.query(d, k=6)]
    assert not list(tmp_path.glob("*.tmp"))


def test_load_refuses_other_weights(recognizer, tmp_path):
    db = PlaceDatabase(recognizer)
    db.add("a", _desc(np.random.default_rng(5), 4))
    db.save(tmp_path / "db.npz")
    other = PlaceRecognizer(recognizer.config, encoder=CalcEncoder.untrained(1))
    with pytest.raises(DatabaseError, match="db.npz.*weights"):
        PlaceDatabase.load(tmp_path / "db.npz", other)


def test_load_of_a_folder_says_so_and_points_at_shardedmap(recognizer, tmp_path):
    from landmarks import write_sharded

    (tmp_path / "plain").mkdir()
    with pytest.raises(DatabaseError, match=r"plain: a folder, not a map file$"):
        PlaceDatabase.load(tmp_path / "plain", recognizer)
    db = PlaceDatabase(recognizer)
    db.add("a", _desc(np.random.default_rng(5), 4))
    write_sharded(db, tmp_path / "sharded")
    with pytest.raises(DatabaseError, match="a sharded map: open it with ShardedMap.open"):
        PlaceDatabase.load(tmp_path / "sharded", recognizer)


def test_relocalise_threshold(recognizer):
    rng = np.random.default_rng(6)
    db = PlaceDatabase(recognizer)
    d = _desc(rng, 8)
    db.add("home", d)
    assert db.relocalise(d, threshold=0.99).key == "home"
    other = _desc(rng, 8)
    assert db.relocalise(other, threshold=0.99) is None
    # a miss with the best match all the same, as query gives it; a hit is both
    assert db.relocalise_with_best(other, threshold=0.99) == (None, db.query(other, k=1)[0])
    hit, best = db.relocalise_with_best(d, threshold=0.99)
    assert hit == best and best.key == "home"
    assert PlaceDatabase(recognizer).relocalise_with_best(d, threshold=0.99) == (None, None)


def test_fusion_mixes_landmark_and_holistic(recognizer):
    rng = np.random.default_rng(7)
    db = PlaceDatabase(recognizer)
    a, q = _desc(rng, 8), _desc(rng, 8)
    db.add("a", a)
    lm = db.scores(q, "landmarks")[0][0]
    hol = db.scores(q, "holistic")[0][0]
    matching = recognizer.config.matching
    saved = matching.fusion_weight, matching.fusion_rule
    matching.fusion_weight, matching.fusion_rule = 0.25, "raw"
    try:
        assert db.scores(q, "fusion")[0][0] == pytest.approx(0.25 * lm + 0.75 * hol)
    finally:
        matching.fusion_weight, matching.fusion_rule = saved
    with pytest.raises(ValueError, match="accepted"):
        db.scores(q, "magic")


def test_fusion_rules_on_per_query_z_scores(recognizer):
    rng = np.random.default_rng(8)
    db = PlaceDatabase(recognizer)
    for k in range(4):
        db.add(str(k), _desc(rng, 8))
    q = _desc(rng, 8)
    lm = db.scores(q, "landmarks")[0]
    hol = db.scores(q, "holistic")[0]
    z = lambda x: (x - x.mean()) / x.std()
    np.testing.assert_allclose(db.scores(q, "fusion")[0], 0.5 * z(lm) + 0.5 * z(hol), rtol=1e-9)
    # by hand: landmark scores 1, 2, 3, 2 -> z = -1.414, 0, 1.414, 0; holistic 0, 0, 0, 4 -> z = -0.577 x3, 1.732
    from landmarks.config import MatchConfig
    from landmarks.database import combine_scores
    lm_hand, hol_hand = np.array([1.0, 2, 3, 2]), np.array([0.0, 0, 0, 4])
    got = combine_scores(lm_hand, hol_hand, "fusion", MatchConfig(fusion_rule="zmax"))
    np.testing.assert_allclose(got, [-0.57735, 0.0, 1.41421, 1.73205], atol=1e-5)
    got = combine_scores(lm_hand, hol_hand, "fusion", MatchConfig())   # the default: equal weights
    np.testing.assert_allclose(got, [-0.99578, -0.28868, 0.41843, 0.86603], atol=1e-5)
    got = combine_scores(lm_hand, hol_hand, "fusion", MatchConfig(fusion_rule="zscore", fusion_weight=0.25))
    np.testing.assert_allclose(got, [-0.78656, -0.43301, -0.07946, 1.29904], atol=1e-5)
    # "confidence": weights 1.41421 and 1.73205 (each cue's top z-score), so (sqrt2 zl + sqrt3 zh) / 3.14626:
    # -(2 + 1) / 3.14626, -1 / 3.14626, (2 - 1) / 3.14626, 3 / 3.14626
    got = combine_scores(lm_hand, hol_hand, "fusion", MatchConfig(fusion_rule="confidence"))
    np.testing.assert_allclose(got, [-0.95351, -0.31784, 0.31784, 0.95351], atol=1e-5)


def test_confidence_weighted_follows_the_cue_whose_best_stands_out():
    from landmarks.database import confidence_weighted
    peaked, flat = np.array([3.0, -1, -1, -1]), np.zeros(4)
    np.testing.assert_array_equal(confidence_weighted(peaked, flat), peaked)   # a flat cue has no say
    np.testing.assert_array_equal(confidence_weighted(flat, peaked), peaked)
    np.testing.assert_array_equal(confidence_weighted(flat, flat), flat)
    mild = np.array([-1.0, 1, -1, 1])   # top z-score 1 against 3: the peaked cue weighs three times as much
    np.testing.assert_allclose(confidence_weighted(peaked, mild), (3 * peaked + mild) / 4)
    # a convex mix: never above the larger of the two (the relocalise ceiling relies on it)
    rng = np.random.default_rng(3)
    for _ in range(20):
        a, b = rng.normal(size=(2, 9))
        assert (confidence_weighted(a, b) <= np.maximum(a, b) + 1e-12).all()


@pytest.mark.parametrize("moments", ["scored", "map"])
def test_fusion_takes_the_holistic_z_scores_over_the_shortlist_or_the_whole_map(recognizer, moments):
    """With a shortlist (5 of 30 images), "scored" standardises the holistic cosines over the five
    shortlisted images, "map" over all thirty; the landmark cue is standardised over the five."""
    rng = np.random.default_rng(12)
    db = _database(recognizer, [_desc(rng, 8) for _ in range(30)])
    cfg = recognizer.config.matching
    cfg.shortlist, cfg.fusion_moments = 5, moments
    q = _desc(rng, 8)
    s = db.score_images(q, "fusion")
    listed = ~np.isnan(s.landmark)
    hol = db.scores(q, "holistic")[0]
    assert listed.sum() == 5 and set(np.flatnonzero(listed)) == set(np.argsort(-hol)[:5])
    z = lambda x, over: (x - over.mean()) / over.std()
    over = hol if moments == "map" else hol[listed]
    want = 0.5 * z(s.landmark[listed], s.landmark[listed]) + 0.5 * z(hol[listed], over)
    np.testing.assert_allclose(s.scores[listed], want, rtol=1e-6, atol=1e-9)
    cfg.shortlist = 0   # exhaustive: every image is scored, and the two are one
    hol_all, lm_all = hol, db.score_images(q, "landmarks").scores
    np.testing.assert_allclose(db.scores(q, "fusion")[0], 0.5 * z(lm_all, lm_all) + 0.5 * z(hol_all, hol_all),
                               rtol=1e-6, atol=1e-9)


def test_calibrate_threshold_by_hand():
    scores = [0.9, 0.8, 0.7, 0.6, 0.5]
    assert calibrate_threshold(scores, [True, True, False, True, True]) == 0.8
    assert calibrate_threshold(scores, [True] * 5) == 0.5
    assert calibrate_threshold(scores, [False, True, True, True, True]) is None
    # a wrong match tied with a right one at the top: no threshold separates them
    assert calibrate_threshold([0.9, 0.9, 0.1], [True, False, True]) is None
    assert calibrate_threshold([], []) is None
    with pytest.raises(ValueError):
        calibrate_threshold([0.1, float("nan")], [True, True])


def test_two_stage_shortlist_matches_exhaustive_inside_the_list(recognizer):
    rng = np.random.default_rng(8)
    descs = [_desc(rng, 8) for _ in range(30)]
    db = _database(recognizer, descs)
    q = descs[11]
    recognizer.config.matching.shortlist = 0
    full = db.scores(q)[0]
    recognizer.config.matching.shortlist = 5
    two, used, n_mutual, _ = db.scores(q)
    hol = db.scores(q, "holistic")[0]
    listed = np.argsort(-hol)[:5]
    np.testing.assert_allclose(two[listed], full[listed])
    others = np.setdiff1d(np.arange(30), listed)
    assert two[others].max() < two[listed].min()
    assert (n_mutual[others] == 0).all() and set(used[others]) == {"holistic"}
    assert db.query(q, k=1)[0].key == "11"


def test_zscore_query_normalisation(recognizer):
    rng = np.random.default_rng(9)
    descs = [_desc(rng, 8) for _ in range(6)]
    db = _database(recognizer, descs)
    raw = db.scores(descs[2])[0]
    recognizer.config.matching.query_norm = "zscore"
    z = db.scores(descs[2])[0]
    np.testing.assert_allclose(z, (raw - raw.mean()) / raw.std())
    assert z.mean() == pytest.approx(0, abs=1e-12) and z.std() == pytest.approx(1)
    assert db.query(descs[2], k=1)[0].key == "2"  # ranking unchanged
    hol = db.scores(descs[2], "holistic")[0]
    assert hol.mean() == pytest.approx(0, abs=1e-12)
    one = PlaceDatabase(recognizer)
    one.add("only", descs[0])
    assert one.scores(descs[0])[0].tolist() == [0.0]  # a constant row: zeros, not NaN


def test_int8_storage_add_query_save_load(recognizer, tmp_path):
    rng = np.random.default_rng(7)
    descs = [_desc(rng, 8) for _ in range(6)] + [_desc(rng, 3)]
    db = PlaceDatabase(recognizer, storage="int8")
    for k, d in enumerate(descs):
        db.add(str(k), d)
    assert db._arrays["landmarks"].dtype == np.int8
    # stored descriptors come back within half a quantisation step
    back = db.description("2").landmarks
    step = descs[2].landmarks.max(axis=1, keepdims=True) / 255
    assert np.all(np.abs(back - descs[2].landmarks) <= step / 2 + 1e-7)
    ref = _database(recognizer, descs)                      # float16 storage
    for k in (0, 4):
        got, want = db.scores(descs[k])[0], ref.scores(descs[k])[0]
        assert np.argmax(got) == np.argmax(want) == k
        # these random descriptors all lie at cosine ~0.75 from each other, so quantisation
        # noise (~2e-4) can flip a nearest neighbour: a score then moves by a matched term or
        # two (1/8 each here); the others move by the noise only
        diff = np.abs(got - want)
        assert np.median(diff) < 1e-3 and diff.max() <= 2 / 8
    db.save(tmp_path / "db8.npz")
    loaded = PlaceDatabase.load(tmp_path / "db8.npz", recognizer)   # config says float16: the file wins
    assert loaded.storage == "int8" and loaded.keys == db.keys
    np.testing.assert_array_equal(loaded.scores(descs[1])[0], db.scores(descs[1])[0])
    with np.load(tmp_path / "db8.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "scales"}
    np.savez(tmp_path / "noscales.npz", **arrays)
    with pytest.raises(DatabaseError, match="missing scales"):
        PlaceDatabase.load(tmp_path / "noscales.npz", recognizer)
    with pytest.raises(ValueError, match="unknown landmark storage"):
        PlaceDatabase(recognizer, storage="int4")
    negative = _desc(rng, 8)
    negative.landmarks[0, 0] = -0.1
    with pytest.raises(ValueError, match="non-negative"):
        db.add("neg", negative)
    assert "neg" not in db and len(db) == 7               # refused before anything was written
    # padding grows after 8-bit rows were stored: their scores do not change (beyond the float
    # rounding of a product of another shape, which BLAS may block differently)
    before = db.scores(descs[0])[0]
    db.add("wide", _desc(rng, 12))
    np.testing.assert_allclose(db.scores(descs[0])[0][:7], before, rtol=0, atol=1e-6)


def test_float16_databases_are_still_written_as_version_1(recognizer, tmp_path):
    import json

    db = _database(recognizer, [_desc(np.random.default_rng(8), 8)])
    db.save(tmp_path / "db.npz")
    with np.load(tmp_path / "db.npz", allow_pickle=False) as z:
        header = json.loads(str(z["header"]))
        assert "scales" not in z.files
    assert header["version"] == 1 and header["storage"] == "float16"


def test_fallback_scores_share_the_landmark_scale(recognizer):
    """An image too small for landmarks must not outrank a true landmark match (issue: a 1x1
    image scored by raw holistic cosine beat every landmark score)."""
    rng = np.random.default_rng(7)
    true = _desc(rng, 8)
    db = PlaceDatabase(recognizer)
    db.add("true", true)
    poor = _desc(rng, 2)
    poor.holistic = true.holistic.copy()   # holistically identical: cosine 1.0 with the query
    db.add("poor", poor)
    q = _desc(rng, 8)
    q.landmarks, q.holistic, q.boxes = true.landmarks.copy(), true.holistic.copy(), true.boxes.copy()
    best, second = db.query(q, k=2)
    assert (best.key, best.method) == ("true", "landmarks") and best.score == pytest.approx(1.0, abs=1e-3)
    # the pair counts as one matched pair of cosine 1 among 8 landmarks a side: 1 / 8 by hand
    assert (second.key, second.method) == ("poor", "holistic")
    assert second.score == pytest.approx(1.0 / 8.0, abs=1e-5)


def test_fallback_scores_by_hand():
    from landmarks.config import MatchConfig
    from landmarks.database import fallback_scores

    # each side counted with the larger side's landmarks (at least 1): 4, 4 and 9 here
    got = fallback_scores(np.array([0.5, 0.9, 0.2]), 4, np.array([0, 1, 9]), MatchConfig())
    np.testing.assert_allclose(got, [0.5 / 4, 0.9 / 4, 0.2 / 9])
    got = fallback_scores(np.array([0.5, 0.9]), 4, np.array([0, 9]), MatchConfig(normalization="query"))
    np.testing.assert_allclose(got, [0.5 / 4, 0.9 / 9])
    got = fallback_scores(np.array([0.6]), 0, np.array([0]), MatchConfig(normalization="query"))
    np.testing.assert_allclose(got, [0.6])
    got = fallback_scores(np.array([0.6]), 3, np.array([2]), MatchConfig(normalization="none"))
    np.testing.assert_allclose(got, [0.6])


def test_query_norm_standardises_the_shortlisted_scores_not_the_filler(recognizer):
    rng = np.random.default_rng(11)
    db = PlaceDatabase(recognizer)
    for k in range(12):
        db.add(str(k), _desc(rng, 8))
    cfg = recognizer.config.matching
    cfg.query_norm, cfg.shortlist = "zscore", 5
    try:
        scores = db.scores(_desc(rng, 8))[0]
    finally:
        cfg.query_norm, cfg.shortlist = "none", 100
    top = np.sort(scores)[-5:]                 # the 5 shortlisted images rank above the other 7
    assert top.mean() == pytest.approx(0.0, abs=1e-9) and top.std() == pytest.approx(1.0)
    assert np.sort(scores)[:7].max() < top.min()


def test_calibrate_threshold_refuses_labels_that_are_not_booleans():
    # "no" and "False" (labels read from a CSV) are truthy: taken as right, they would lower tau
    for labels in (["yes", "no"], ["False", "True"], [0.5, 1.0], [2, 1]):
        with pytest.raises(ValueError, match="correct must hold booleans"):
            calibrate_threshold([0.9, 0.5], labels)
    assert calibrate_threshold([0.9, 0.5], [1, 0]) == 0.9 and calibrate_threshold([0.9, 0.5], np.array([1, 1])) == 0.5
    assert calibrate_threshold([0.9, 0.5], [1.0, 0.0]) == 0.9


def test_query_mistakes_are_refused_naming_the_argument(recognizer):
    rng = np.random.default_rng(11)
    descs = [_desc(rng, 8) for _ in range(3)]
    db = _database(recognizer, descs)
    for k in (2.5, "3", None, True, 0):
        with pytest.raises(ValueError, match="k must be a positive integer"):
            db.query(descs[0], k=k)
    assert [m.key for m in db.query(descs[0], k=np.int64(2))][0] == "0"
    with pytest.raises(KeyError, match="no image 'nope' in the database"):
        db.description("nope")
    with pytest.raises(TypeError, match="query must be an ImageDescription"):
        db.scores(np.zeros((48, 64), np.uint8))


@pytest.mark.parametrize("change, mentions", [
    (lambda d: {"landmarks": d.landmarks[:, :500]}, "do not fit"),        # reached torch as a shape error
    (lambda d: {"boxes": d.boxes[:3]}, "do not fit"),
    (lambda d: {"image_size": (0, 0)}, "image_size must be two positive integers"),
    (lambda d: {"boxes": np.full_like(d.boxes, np.nan)}, "boxes hold NaN"),
    (lambda d: {"boxes": d.boxes[:, [2, 1, 0, 3]]}, "a box has a negative width"),   # its shape term: NaN
])
def test_a_damaged_query_description_is_refused_before_scoring(recognizer, change, mentions):
    from dataclasses import replace
    rng = np.random.default_rng(12)
    descs = [_desc(rng, 8) for _ in range(3)]
    db = _database(recognizer, descs)
    with pytest.raises(ValueError, match=f"cannot score 'query': .*{mentions}"):
        db.query(replace(descs[0], **change(descs[0])))


def test_relocalise_takes_any_real_threshold_but_a_bool(recognizer):
    """numpy integers were refused with a false reason ('needs a finite threshold'); True was taken as 1."""
    from fractions import Fraction

    rng = np.random.default_rng(6)
    db = PlaceDatabase(recognizer)
    d = _desc(rng, 8)
    db.add("home", d)
    score = db.query(d, k=1)[0].score
    assert 0.99 < score < 1000
    for low in (np.int64(0), np.int32(0), np.uint8(0), 0, np.float32(0.99), Fraction(99, 100)):
        assert db.relocalise(d, threshold=low).key == "home", low
    for high in (np.int64(1000), np.int16(1000), 1000):
        assert db.relocalise(d, threshold=high) is None, high
    for bad in (True, False, np.bool_(True), np.float64("nan"), np.inf, -np.inf, "0.5", None, 1j):
        with pytest.raises(ValueError, match="relocalise needs a finite threshold"):
            db.relocalise(d, threshold=bad)


# -- what a map records of how its images were described -----------------------------------------

def _with_landmarks(recognizer, n_landmarks, **config):
    """The fixture's recogniser (same encoder) with ``n_landmarks`` per image."""
    return PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=n_landmarks),
                                            crops=CropConfig(centre=False), matching=MatchConfig(method="landmarks"),
                                            **config), encoder=recognizer.encoder)


def _header(path):
    import json

    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["header"]))


def _rewrite_header(path, change):
    """Rewrite a saved map's header with ``change(header)`` (an older map, say)."""
    import json

    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(str(arrays["header"]))
    change(header)
    arrays["header"] = np.array(json.dumps(header))
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def test_an_allowed_config_change_keeps_the_maps_own_options_and_records_a_mix(recognizer, tmp_path):
    """A map of 8-landmark images saved by a 20-landmark recogniser (allowed) recorded 20: then
    the map refused its real config and silently took the wrong one."""
    rng = np.random.default_rng(21)
    path = tmp_path / "m.npz"
    _database(recognizer, [_desc(rng, 8) for _ in range(3)]).save(path)
    wide = _with_landmarks(recognizer, 20)
    PlaceDatabase.load(path, wide, allow_config_change=True).save(path)   # nothing added: the map's own options
    header = _header(path)
    assert header["config"]["proposals"]["n_landmarks"] == 8
    assert [s["proposals.n_landmarks"] for s in header["describing_configs"]] == [8]
    assert len(PlaceDatabase.load(path, recognizer)) == 3                  # its own config needs no flag
    with pytest.raises(DatabaseError, match=r"other describing options \(proposals.n_landmarks = 8 in the map, 20 now"):
        PlaceDatabase.load(path, wide)

    mixed = PlaceDatabase.load(path, wide, allow_config_change=True)
    mixed.add("wide", _desc(rng, 20))
    mixed.save(path)
    header = _header(path)
    assert header["config"]["proposals"]["n_landmarks"] == 8               # the first images' config
    assert [s["proposals.n_landmarks"] for s in header["describing_configs"]] == [8, 20]
    for rec, now in ((recognizer, 8), (wide, 20)):    # neither describes all its images: refused, saying so
        with pytest.raises(DatabaseError, match=rf"mixes images described with 2 different sets of describing "
                                                rf"options \(proposals.n_landmarks = 8 / 20 in the map, {now} now\)"):
            PlaceDatabase.load(path, rec)
    again = PlaceDatabase.load(path, recognizer, allow_config_change=True)
    assert len(again) == 4 and again.stored_config["proposals.n_landmarks"] == 8
    again.save(path)                                  # a later save keeps the record of the mix
    assert [s["proposals.n_landmarks"] for s in _header(path)["describing_configs"]] == [8, 20]


def test_maps_saved_before_the_mix_record_still_load_and_grow_unmixed(recognizer, tmp_path):
    rng = np.random.default_rng(22)
    path = tmp_path / "old.npz"
    _database(recognizer, [_desc(rng, 8) for _ in range(2)]).save(path)

    def as_before(header):   # written before describing_configs, and before [crops] whiten existed
        del header["describing_configs"], header["config"]["crops"]["whiten"]
        header.pop("encoder_precisions", None)

    _rewrite_header(path, as_before)
    db = PlaceDatabase.load(path, recognizer)
    assert len(db) == 2 and db.stored_config["proposals.n_landmarks"] == 8
    db.add("new", _desc(rng, 8))                      # same options: no mix
    db.save(path)
    assert len(_header(path)["describing_configs"]) == 1
    assert len(PlaceDatabase.load(path, recognizer)) == 3


def test_a_map_records_the_resolved_encoder_precision_and_warns_on_another(recognizer, tmp_path, monkeypatch):
    """precision = "auto" is bf16 on CPUs with fast bf16 and fp32 elsewhere, and the two give
    slightly different descriptors: a map records which one it was described at."""
    import warnings

    import calc_core.encoder as encoder_module
    from landmarks import write_sharded
    from landmarks.database import MapPrecisionWarning
    from landmarks.shards import ShardedMap

    rng = np.random.default_rng(23)
    for fast_bf16, resolved in ((False, "fp32"), (True, "bf16")):
        monkeypatch.setattr(encoder_module, "cpu_has_fast_bf16", lambda: fast_bf16)
        auto = PlaceRecognizer(recognizer.config, encoder=CalcEncoder.untrained(0, precision="auto"))
        _database(auto, [_desc(rng, 8)]).save(tmp_path / f"{resolved}.npz")
        header = _header(tmp_path / f"{resolved}.npz")
        assert header["config"]["precision"] == "auto"
        assert header["encoder_precisions"] == [{"crops": resolved, "holistic": resolved}]
    bf16 = PlaceRecognizer(recognizer.config, encoder=CalcEncoder.untrained(0, precision="bf16"))
    fp32 = PlaceRecognizer(recognizer.config, encoder=CalcEncoder.untrained(0, precision="fp32"))
    write_sharded(PlaceDatabase.load(tmp_path / "fp32.npz", fp32), tmp_path / "sharded")
    for open_map in (lambda rec: PlaceDatabase.load(tmp_path / "fp32.npz", rec),
                     lambda rec: ShardedMap.open(tmp_path / "sharded", rec)):
        with pytest.warns(MapPrecisionWarning, match=r"computed at encoder precision fp32, the recogniser computes "
                                                     r"at bf16 .*set precision = \"fp32\""):
            assert len(open_map(bf16)) == 1           # warned, not refused: the descriptors are close
        with warnings.catch_warnings():
            warnings.simplefilter("error", MapPrecisionWarning)
            assert len(open_map(fp32)) == 1
    # a map from before the record: nothing to compare, no warning
    _rewrite_header(tmp_path / "fp32.npz", lambda h: h.pop("encoder_precisions"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", MapPrecisionWarning)
        old = PlaceDatabase.load(tmp_path / "fp32.npz", bf16)
    old.add("new", _desc(rng, 8))                     # its old images' precision stays unknown
    old.save(tmp_path / "fp32.npz")
    assert _header(tmp_path / "fp32.npz")["encoder_precisions"] == [None, {"crops": "bf16", "holistic": "bf16"}]
    with pytest.warns(MapPrecisionWarning, match="at encoder precision bf16, the recogniser computes at fp32"):
        mixed = PlaceDatabase.load(tmp_path / "fp32.npz", fp32)
    # bf16 and fp32 images in one map: said as both, whichever the recogniser computes at, and no
    # advice to switch to one of them (it would warn about the other)
    mixed.add("fp32 image", _desc(rng, 8))
    mixed.save(tmp_path / "fp32.npz")
    for rec in (bf16, fp32):
        with pytest.warns(MapPrecisionWarning, match="encoder precision bf16 and fp32, the recogniser .*re-add the "
                                                     "images at one precision") as caught:
            PlaceDatabase.load(tmp_path / "fp32.npz", rec)
        assert "set precision" not in str(caught[0].message)


def test_varying_options_ignore_an_option_an_older_set_lacks():
    from landmarks.database import varying_options

    sets = [{"proposals.n_landmarks": 50, "crops.equalize": "encoder"}, {"proposals.n_landmarks": 80},
            {"proposals.n_landmarks": 50, "crops.equalize": "encoder"}]
    assert varying_options(sets) == {"proposals.n_landmarks": [50, 80]}
    assert varying_options(sets[:1]) == {}


def test_the_whiten_option_alone_never_makes_a_map_refused_or_mixed(recognizer, tmp_path):
    """Whitening is compared by its effect (the header's landmarks_whitened): where it takes no
    effect (int8 maps, weights without a whitening) `[crops] whiten` may differ, also in maps
    whose header still records the option, without refusal or a "mixed" map."""
    rng = np.random.default_rng(3)

    def rec(whiten: bool) -> PlaceRecognizer:
        return PlaceRecognizer(replace_crops(recognizer.config, whiten=whiten), encoder=recognizer.encoder)

    db = PlaceDatabase(rec(True), storage="int8")
    db.add("a", _desc(rng, 8))
    db.save(tmp_path / "m.npz")
    # as written before the option left the comparison: the header's option tables record it
    _rewrite_header(tmp_path / "m.npz", lambda h: [s.update({"crops.whiten": True}) for s in h["describing_configs"]])
    other = PlaceDatabase.load(tmp_path / "m.npz", rec(False))
    other.add("b", _desc(rng, 8))
    other.save(tmp_path / "m.npz")
    again = PlaceDatabase.load(tmp_path / "m.npz", rec(True))      # not "mixes two sets of options"
    assert again.keys == ["a", "b"]


def replace_crops(config: RecognizerConfig, **changes) -> RecognizerConfig:
    from dataclasses import replace

    return replace(config, crops=replace(config.crops, **changes))


def test_saving_a_map_whose_name_is_a_glob_pattern_leaves_other_maps_temp_files(recognizer, tmp_path):
    """Stale temp files are found by the map's name: `m[1].npz` once matched m1.npz's, removing
    the file another writer was writing."""
    theirs = tmp_path / ".m1.npz.abcd1234.tmp"
    theirs.write_bytes(b"another writer's half-written map")
    db = _database(recognizer, [_desc(np.random.default_rng(0), 8)])
    db.save(tmp_path / "m[1].npz")
    db.save(tmp_path / "*.npz")
    assert theirs.exists()
    stale = tmp_path / ".m[1].npz.dead0000.tmp"       # its own killed save's leftover still goes
    stale.write_bytes(b"x")
    db.save(tmp_path / "m[1].npz")
    assert not stale.exists()


def test_z_scores_never_exceed_the_ceiling_over_the_images_compared(recognizer):
    """relocalise warns when a threshold lies above score_ceiling(...): the bound must hold for the
    scores a map really gives, shortlist or not, with or without landmarks, the holistic z-scores
    over the shortlist or the whole map."""
    from landmarks.database import n_images_scored, score_ceiling, scores_in_deviations, zscore, zscore_ceiling

    for n in (2, 4, 10):   # one value apart from n - 1 equal ones reaches the bound: sqrt(n - 1)
        assert zscore(np.r_[1.0, np.zeros(n - 1)]).max() == pytest.approx(zscore_ceiling(n)) == pytest.approx(np.sqrt(n - 1))
    assert zscore_ceiling(1) == zscore_ceiling(0) == 0.0
    rng = np.random.default_rng(5)
    descs = [_desc(rng, 8) for _ in range(30)]
    db = _database(recognizer, descs)
    cfg = recognizer.config.matching
    cfg.shortlist = 5
    bare = _desc(rng, 0)   # no landmarks: compared with every image, not the shortlist
    for moments, rule in (("scored", "zscore"), ("map", "zscore"), ("map", "confidence")):
        cfg.fusion_moments, cfg.fusion_rule = moments, rule
        for method in ("fusion", "landmarks"):
            for norm in ("none", "zscore"):
                cfg.query_norm = norm
                assert scores_in_deviations(method, cfg) == (method == "fusion" or norm == "zscore")
                for q in (descs[3], bare, descs[7]):
                    n = n_images_scored(method, cfg, len(db), q.n_landmarks)
                    assert n == (5 if q.n_landmarks else 30)
                    if scores_in_deviations(method, cfg):
                        best = db.scores(q, method)[0].max()
                        assert best <= score_ceiling(method, cfg, len(db), q.n_landmarks) + 1e-9
    cfg.query_norm, cfg.fusion_rule = "none", "confidence"
    assert score_ceiling("fusion", cfg, 30, 8) == pytest.approx(np.sqrt(29))   # the larger of the two ceilings
    cfg.fusion_rule = "zscore"
    assert db.scores(bare, "fusion")[0].max() > zscore_ceiling(5)   # so the shortlist's bound would be wrong here
    # by hand: the mean of sqrt(5 - 1) (landmarks over the shortlist) and sqrt(30 - 1) (holistic over the map)
    assert score_ceiling("fusion", cfg, 30, 8) == pytest.approx(0.5 * 2 + 0.5 * np.sqrt(29))
    cfg.fusion_moments = "scored"
    assert score_ceiling("fusion", cfg, 30, 8) == pytest.approx(2.0) and score_ceiling("fusion", cfg, 30, 0) == pytest.approx(np.sqrt(29))
