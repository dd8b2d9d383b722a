"""eval.bench.recall: recall@1 lost by the two-stage query, on sets sharing one distractor pool."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from bench_descriptions import description
from calc_core.data import split_images
from eval.bench import recall
from eval.bench.databases import PerturbedStream
from eval.bench.params import BenchParams


def test_two_stage_recall_against_exhaustive(grid_recognizer):
    bases = [description(s) for s in range(4)]
    queries = [description(s + 100) for s in range(2)]
    # true matches: slightly perturbed copies of the queries, hidden among distractors
    near = PerturbedStream(queries, np.random.default_rng(5), noise=0.002)
    truth = [near.next() for _ in queries]
    others = PerturbedStream(bases, np.random.default_rng(6))
    r = recall.bench_two_stage_recall(grid_recognizer, truth, queries, (others.next() for _ in range(10)), 4, (2, 50))
    assert r["recall_db_size"] == len(truth) + 10 and r["recall_n_queries"] == 2 and r["shortlist"] == 4
    assert r["recall_at_1_exhaustive"] == 1.0 == r["recall_at_1_exhaustive_int8"]
    assert r["two_stage_recall_drop"] == pytest.approx((r["recall_at_1_exhaustive"] - r["recall_at_1_two_stage"]) * 100)
    assert set(r["two_stage_by_shortlist"]) == {2}            # 50 >= the database: not a shortlist
    # paired counts: the recall difference is exactly the lost minus the gained queries
    assert r["two_stage_lost"] - r["two_stage_gained"] == round(r["two_stage_recall_drop"] / 100 * 2)
    assert 0 <= r["two_stage_by_shortlist"][2]["shortlist_hit_rate"] <= r["shortlist_hit_rate"] <= 1
    # a shortlist of 1 holds exactly the holistic best, so two-stage recall@1 is holistic recall@1
    r1 = recall.bench_two_stage_recall(grid_recognizer, truth, queries, (others.next() for _ in range(10)), 1)
    assert r1["recall_at_1_two_stage"] == r1["recall_at_1_holistic"] == r1["shortlist_hit_rate"]
    assert r["two_stage_measured"] and r["exhaustive_hits"] == 2
    # true matches unrelated to their queries, outranked by near copies of the queries: exhaustive
    # finds none, so there is nothing two-stage could lose and the set cannot measure a loss
    unrelated = [description(s + 200) for s in range(2)]
    r0 = recall.bench_two_stage_recall(grid_recognizer, unrelated, queries, [near.next() for _ in range(4)], 4)
    assert r0["exhaustive_hits"] == 0 and not r0["two_stage_measured"]


def recall_set(drop: float, lost: float, measured: bool) -> dict:
    return {"two_stage_recall_drop": drop, "two_stage_lost_points": lost, "two_stage_measured": measured}


def test_recall_headline_is_the_worst_set_that_can_show_a_loss():
    sets = {"a": recall_set(-5.5, 1.0, True), "b": recall_set(-6.0, 1.5, True), "c": recall_set(9.0, 9.0, False)}
    h = recall.recall_headline(sets)
    # c cannot show a loss (its figures are not a measurement), so it is neither worst nor most lost
    assert h["recall_headline_set"] == "a" and h["two_stage_recall_drop"] == -5.5
    assert h["two_stage_recall_lost_points"] == 1.5 and h["two_stage_recall_measured"]
    assert h["two_stage_recall_drop_by_set"] == {"a": -5.5, "b": -6.0, "c": 9.0}


def test_recall_headline_without_a_measurable_set_is_none_not_zero():
    h = recall.recall_headline({"mini": recall_set(0.0, 0.0, False)})
    assert not h["two_stage_recall_measured"]
    assert h["two_stage_recall_drop"] is None and h["two_stage_recall_lost_points"] is None
    assert h["recall_headline_set"] is None


def test_heldout_places_are_the_held_back_split_and_distractors_are_not(train_dir):
    places, others = recall.heldout_paths(train_dir, 3, 5)
    train, held = split_images(train_dir, 0.05)
    assert places == held[:3]                            # the model card's check photos, in its order
    assert len(others) == len(set(others)) == 5 and set(others) <= set(train) and not set(others) & set(held)
    assert recall.heldout_paths(train_dir, 2, 0) == (held[:2], [])
    with pytest.raises(ValueError, match="distractors asked for"):
        recall.heldout_paths(train_dir, 1, len(train) + 1)


def test_recall_sets_without_training_photos_skip_with_a_reason(grid_recognizer, tmp_path):
    bases = [description(s) for s in range(3)]
    p = BenchParams(shortlist=2, recall_shortlist_sweep=(), heldout_places=5, recall_distractors=3)
    logged = []
    sets = recall.recall_sets(grid_recognizer, bases[:2], bases[:2], p, tmp_path / "absent", logged.append)
    # the mini set still runs, against its own database images only
    assert set(sets) == {"gardens_point_mini"} and sets["gardens_point_mini"]["recall_db_size"] == 2
    hint = "(--train-dir DIR or $LANDMARKS_TRAIN_DIR names the folder of training photos)"
    assert any("without distractors" in m and "absent" in m and m.endswith(hint) for m in logged)
    assert any(m.startswith("synthetic recall sets (heldout_synthetic, heldout_strong) skipped: ") and "absent" in m
               and m.endswith(hint) for m in logged)
    (tmp_path / "few").mkdir()
    cv2.imwrite(str(tmp_path / "few" / "a.png"), np.zeros((8, 8), np.uint8))
    logged.clear()
    assert set(recall.recall_sets(grid_recognizer, bases[:2], bases[:2], p, tmp_path / "few", logged.append)) \
        == {"gardens_point_mini"}
    assert any("skipped" in m for m in logged)


def test_recall_sets_skip_reasons_name_the_parameter(grid_recognizer, train_dir):
    night = [description(s) for s in range(2)]
    logged = []
    p = BenchParams(shortlist=2, recall_shortlist_sweep=(), heldout_places=0, recall_distractors=2)
    assert set(recall.recall_sets(grid_recognizer, night, night, p, train_dir, logged.append)) == {"gardens_point_mini"}
    assert any("skipped: heldout_places = 0" in m for m in logged)
    p = BenchParams(shortlist=2, recall_shortlist_sweep=(), heldout_places=2, recall_distractors=0,
                    synthetic_sets=(("s", 1.0, 0.02),))
    sets = recall.recall_sets(grid_recognizer, night, night, p, train_dir)
    assert sets["gardens_point_mini"]["recall_db_size"] == 2 and sets["s"]["recall_db_size"] == 2
    for names in ((("a", 1.0, 0.0), ("a", 2.0, 0.0)), (("gardens_point_mini", 1.0, 0.0),)):
        with pytest.raises(ValueError, match="names must be unique"):
            recall.recall_sets(grid_recognizer, night, night, BenchParams(synthetic_sets=names), train_dir)


class CountingRecognizer:
    """Wraps a recogniser: counts describe calls and remembers each described image's shape."""

    def __init__(self, inner):
        self.inner, self.shapes = inner, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def describe(self, image):
        self.shapes.append(image.shape)
        return self.inner.describe(image)


def test_recall_sets_share_one_distractor_pool(grid_recognizer, train_dir, monkeypatch):
    """Every synthetic set gets the very same distractor descriptions; the mini set the same
    photos, in colour at its night images' resolution; each photo described once per resolution."""
    night = [description(s, size=(640, 360)) for s in range(2)]
    p = BenchParams(shortlist=2, recall_shortlist_sweep=(), heldout_places=2, recall_distractors=3,
                    synthetic_sets=(("s", 1.0, 0.02), ("t", 1.6, 0.05)))
    seen = {}
    real = recall.bench_two_stage_recall

    def spy(recognizer, database, queries, distractors, shortlist, sweep=()):
        seen[len(seen)] = distractors
        return real(recognizer, database, queries, distractors, shortlist, sweep)

    monkeypatch.setattr(recall, "bench_two_stage_recall", spy)
    rec = CountingRecognizer(grid_recognizer)
    sets = recall.recall_sets(rec, night, night, p, train_dir)
    mini, s, t = seen[0], seen[1], seen[2]
    assert s is t and len(s) == len(mini) == 3
    assert all(max(d.image_size) == 640 for d in mini) and all(max(d.image_size) <= 320 for d in s)
    # 3 photos at 640 px (colour), then 3 + 2 originals gray at <= 320 px, then 2 queries per set
    assert len(rec.shapes) == 3 + 3 + 2 + 2 * 2
    assert all(len(shape) == 3 for shape in rec.shapes[:3]) and all(len(shape) == 2 for shape in rec.shapes[3:])
    assert sets["gardens_point_mini"]["recall_db_size"] == 2 + 3 and sets["s"]["recall_db_size"] == 2 + 3
    # the mini queries are their own database images: found first either way
    assert sets["gardens_point_mini"]["recall_at_1_exhaustive"] == 1.0
    assert sets["gardens_point_mini"]["exhaustive_hits"] == 2


def test_recall_sets_describe_through_the_progress_bar(grid_recognizer, train_dir, monkeypatch):
    import eval.bench.inputs as inputs

    labels = []
    monkeypatch.setattr(inputs, "progress", lambda items, label, **kw: labels.append(label) or iter(items))
    night = [description(s) for s in range(2)]
    p = BenchParams(shortlist=2, recall_shortlist_sweep=(), heldout_places=2, recall_distractors=2,
                    synthetic_sets=(("s", 1.0, 0.02),))
    recall.recall_sets(grid_recognizer, night, night, p, train_dir)
    assert labels == ["distractors (mini)", "distractors", "held-back photos", "s queries"]


def test_load_resized_scales_the_longer_side_and_skips_bad_files(tmp_path):
    cv2.imwrite(str(tmp_path / "wide.png"), np.zeros((100, 200, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "tall.png"), np.zeros((300, 150, 3), np.uint8))
    (tmp_path / "bad.jpg").write_bytes(b"not an image")
    out = recall.load_resized([tmp_path / "wide.png", tmp_path / "bad.jpg", tmp_path / "tall.png"], 640)
    assert [x.shape for x in out] == [(320, 640, 3), (640, 320, 3)]
