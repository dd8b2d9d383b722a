"""Smoke test of eval.bench: every piece at tiny sizes (no timing assertions)."""
from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from calc_core import CalcEncoder
from eval import bench
from landmarks import ImageDescription, PlaceDatabase, PlaceRecognizer, RecognizerConfig
from landmarks.config import CropConfig, ProposalConfig

D = 1064


def sparse_descriptors(rng: np.random.Generator, n: int) -> np.ndarray:
    """Non-negative, mostly zero, unit rows: the shape of CALC's ReLU outputs."""
    x = np.maximum(rng.standard_normal((n, D), dtype=np.float32) - 0.7, 0)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def description(seed: int, n: int = 12, size=(320, 240)) -> ImageDescription:
    rng = np.random.default_rng(seed)
    w, h = size
    x0 = rng.uniform(0, w * 0.6, n)
    y0 = rng.uniform(0, h * 0.6, n)
    boxes = np.stack([x0, y0, x0 + rng.uniform(20, w * 0.4, n), y0 + rng.uniform(20, h * 0.4, n)], 1)
    return ImageDescription(boxes=boxes.astype(np.float32), landmarks=sparse_descriptors(rng, n),
                            holistic=sparse_descriptors(rng, 1)[0], image_size=(w, h))


@pytest.fixture(scope="module")
def grid_recognizer():
    """A recogniser that needs no BING files (the descriptions here are made directly)."""
    return PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=12),
                                            crops=CropConfig(centre=False)),   # int8 storage is benched
                           encoder=CalcEncoder.untrained(0))


def test_perturbed_stream_keeps_descriptions_valid(grid_recognizer):
    bases = [description(0), description(1, n=7)]
    stream = bench.PerturbedStream(bases, np.random.default_rng(0), noise=0.01, jitter=0.03, bank_rows=64)
    copies = [stream.next() for _ in range(6)]
    for k, c in enumerate(copies):
        base = bases[k % 2]
        assert c.landmarks.shape == base.landmarks.shape and c.boxes.shape == base.boxes.shape
        assert (c.landmarks >= 0).all() and (c.holistic >= 0).all()
        np.testing.assert_allclose(np.linalg.norm(c.landmarks, axis=1), 1, atol=1e-5)
        assert np.einsum("ij,ij->i", c.landmarks, base.landmarks).min() > 0.8   # a small perturbation
        w, h = c.image_size
        assert (c.boxes[:, :2] >= 0).all() and (c.boxes[:, 2] <= w).all() and (c.boxes[:, 3] <= h).all()
        assert (c.boxes[:, 2:] > c.boxes[:, :2]).all()
    assert not np.array_equal(copies[0].landmarks, copies[2].landmarks)   # copies differ
    db = PlaceDatabase(grid_recognizer)
    stream.fill(db, 9)
    assert len(db) == 9


def test_encoder_benchmark_tiny():
    enc = CalcEncoder.untrained(0)
    rng = np.random.default_rng(0)
    per_image = [rng.integers(0, 256, (5, 120, 160), dtype=np.uint8) for _ in range(2)]
    r = bench.bench_encoder(enc, per_image, (5, 8), warmup=0, repeats=1)
    assert r["encoder_batch"] == 5 and set(r["encoder_by_batch"]) == {5, 8}
    assert r["encoder_crops_per_s"] > 0 and r["encoder_speedup_vs_fp32"] > 0
    assert r["encoder_min_cosine"] >= 0.99


def test_plain_twin_is_the_same_network():
    enc = CalcEncoder.untrained(3, precision="fp32")
    x = np.random.default_rng(1).integers(0, 256, (3, 120, 160), dtype=np.uint8)
    np.testing.assert_allclose(bench.plain_encode(bench.plain_fp32_twin(enc), x), enc.encode_prepared(x), atol=1e-4)


def test_min_cosine_counts_zero_rows_as_equal():
    a = np.array([[1.0, 0.0], [0.0, 0.0]], np.float32)
    assert bench.min_cosine(a, a) == pytest.approx(1.0)
    assert bench.min_cosine(a, np.array([[0.0, 1.0], [0.0, 0.0]], np.float32)) == pytest.approx(0.0)


def test_queries_recall_storage_and_float16_tiny(grid_recognizer):
    bases = [description(s) for s in range(4)]
    queries = [description(s + 100) for s in range(2)]
    p = bench.BenchParams(db_sizes=(5, 20), exhaustive_max=20, shortlist=4, query_warmup=0, query_repeats=1)
    q, db = bench.bench_queries(grid_recognizer, bases, queries, p)
    assert set(q["query_ms_exhaustive"]) == {5, 20} and set(q["query_ms_two_stage"]) == {5, 20}
    assert q["query_ms"][5] == q["query_ms_exhaustive"][5]
    assert grid_recognizer.config.matching.shortlist == 100   # restored after timing
    mem = bench.storage_bytes_per_image(db)
    pad = 12
    assert mem["bytes_per_image"] == pad * D * 2 + pad * 2 * 4 + pad * 4 * 4 + 4 + D * 4 + 2 * 4
    assert mem["bytes_per_image_allocated"] >= mem["bytes_per_image"]
    # int8 twin: 1-byte codes plus a float32 scale and an int32 code sum per landmark
    assert q["bytes_per_image_int8"] == pad * D + pad * 4 + pad * 4 + pad * 2 * 4 + pad * 4 * 4 + 4 + D * 4 + 2 * 4
    assert set(q["query_ms_exhaustive_int8"]) == {5, 20}
    # the scoring breakdown runs at the largest exhaustive size up to 1k
    assert q["scoring_stages_db_size"] == 20
    assert min(q["scoring_ms_float16"], q["scoring_ms_float32_copy"], q["scoring_ms_product_only"]) > 0

    # true matches: slightly perturbed copies of the queries, hidden among distractors
    near = bench.PerturbedStream(queries, np.random.default_rng(5), noise=0.002)
    truth = [near.next() for _ in queries]
    others = bench.PerturbedStream(bases, np.random.default_rng(6))
    r = bench.bench_two_stage_recall(grid_recognizer, truth, queries, (others.next() for _ in range(10)), 4, (2, 50))
    assert r["recall_db_size"] == len(truth) + 10 and r["recall_n_queries"] == 2 and r["shortlist"] == 4
    assert r["recall_at_1_exhaustive"] == 1.0 == r["recall_at_1_exhaustive_int8"]
    assert r["two_stage_recall_drop"] == pytest.approx((r["recall_at_1_exhaustive"] - r["recall_at_1_two_stage"]) * 100)
    assert set(r["two_stage_by_shortlist"]) == {2}            # 50 >= the database: not a shortlist
    # paired counts: the recall difference is exactly the lost minus the gained queries
    assert r["two_stage_lost"] - r["two_stage_gained"] == round(r["two_stage_recall_drop"] / 100 * 2)
    assert 0 <= r["two_stage_by_shortlist"][2]["shortlist_hit_rate"] <= r["shortlist_hit_rate"] <= 1
    # a shortlist of 1 holds exactly the holistic best, so two-stage recall@1 is holistic recall@1
    r1 = bench.bench_two_stage_recall(grid_recognizer, truth, queries, (others.next() for _ in range(10)), 1)
    assert r1["recall_at_1_two_stage"] == r1["recall_at_1_holistic"] == r1["shortlist_hit_rate"]
    assert r["two_stage_measured"] and r["exhaustive_hits"] == 2
    # true matches unrelated to their queries, outranked by near copies of the queries: exhaustive
    # finds none, so there is nothing two-stage could lose and the set cannot measure a loss
    unrelated = [description(s + 200) for s in range(2)]
    r0 = bench.bench_two_stage_recall(grid_recognizer, unrelated, queries, [near.next() for _ in range(4)], 4)
    assert r0["exhaustive_hits"] == 0 and not r0["two_stage_measured"]

    f = bench.bench_float16(grid_recognizer, truth, queries)
    assert 0 <= f["fp16_max_abs_score_diff"] < 0.1 and f["fp16_n_pairs"] == 2
    assert bench.peak_rss_mb() > 0


def test_train_image_sample_spreads_over_folders(tmp_path):
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        for i in range(5):
            (tmp_path / folder / f"{i}.jpg").write_bytes(b"x")
    picked = bench.train_image_sample(4, tmp_path)
    assert len(picked) == 4 and len(set(picked)) == 4
    assert {p.parent.name for p in picked} == {"a", "b"}
    assert bench.train_image_sample(0, tmp_path) == []


def test_run_and_table_end_to_end_tiny(mini_dir, bing_dir, train_dir):
    p = bench.BenchParams(encoder_batches=(8,), encoder_warmup=0, encoder_repeats=1, describe_warmup=0,
                          describe_runs=1, n_pairs=1, n_train_images=1, db_sizes=(10, 30), exhaustive_max=10,
                          shortlist=5, query_warmup=0, query_repeats=1, fresh_process_rounds=0,
                          shortlist_sweep=(8,), recall_distractors=4, recall_shortlist_sweep=(2, 8), heldout_places=3,
                          synthetic_sets=(("mild", 0.5, 0.0), ("harsh", 1.5, 0.05)))
    res = bench.run(p, mini_root=mini_dir, train_root=train_dir, bing_dir=bing_dir)
    for key in ("encoder_crops_per_s", "encoder_speedup_vs_fp32", "encoder_min_cosine", "describe_ms_median",
                "describe_ms_by_stage", "query_ms", "query_ms_exhaustive", "query_ms_two_stage",
                "two_stage_recall_drop", "bytes_per_image", "peak_rss_mb", "fp16_max_abs_score_diff",
                "fp16_recall_at_1_diff", "machine"):
        assert key in res, key
    assert res["describe_image_size"] == [640, 480]
    assert set(res["describe_ms_by_stage"]) >= {"proposals", "crops", "encode"}
    assert set(res["query_ms"]) == {10, 30} and 30 not in res["query_ms_exhaustive"]
    sets = res["recall_sets"]
    assert list(sets) == ["gardens_point_mini", "mild", "harsh"]
    # every set hides its true matches among the same 4 distinct photos
    assert sets["gardens_point_mini"]["recall_n_queries"] == 1 and sets["gardens_point_mini"]["recall_db_size"] == 5
    assert set(sets["gardens_point_mini"]["two_stage_by_shortlist"]) == {2} and set(res["query_ms_largest_by_shortlist"]) == {8}
    for name, strength in (("mild", 0.5), ("harsh", 1.5)):
        held = sets[name]
        assert held["recall_n_queries"] == 3 and held["recall_db_size"] == 7 and set(held["two_stage_by_shortlist"]) == {2}
        assert held["tone_strength"] == strength
        assert held["two_stage_lost_points"] == pytest.approx(held["two_stage_lost"] / 3 * 100)
    drops = res["two_stage_recall_drop_by_set"]
    assert drops.keys() == sets.keys() and drops["harsh"] == sets["harsh"]["two_stage_recall_drop"]
    # a set can show a loss only with a real shortlist (5 < its size) and exhaustive hits
    for v in sets.values():
        assert v["two_stage_measured"] == (v["exhaustive_hits"] > 0 and v["recall_db_size"] > 5)
    assert not sets["gardens_point_mini"]["two_stage_measured"]          # 5 images, shortlist 5
    assert res["two_stage_recall_measured"] == any(v["two_stage_measured"] for v in sets.values())
    if res["two_stage_recall_measured"]:
        assert sets[res["recall_headline_set"]]["two_stage_measured"]
    table = bench.format_table(res)
    mini_row = table.split("[gardens_point_mini] recall@1")[1].split("\n")[0]
    assert ("(two-stage is exhaustive: shortlist 0 or >= size)" if sets["gardens_point_mini"]["exhaustive_hits"]
            else "(nothing that two-stage could lose)") in mini_row
    assert "shortlist 2: recall@1 two-stage" in table and "[harsh] two-stage recall@1 drop" in table
    assert "tone change 1.5, noise 0.05" in table and "{" not in table     # every field formatted
    assert "two-stage recall@1: largest net drop" in table
    # the benchmark page is generated from the JSON, table included, integer keys and all
    from eval.bench_report import report
    page = report(json.loads(json.dumps(bench._jsonable(res))), "bench.json")
    assert page.startswith("# Benchmarks") and "do not edit by hand" in page and table.splitlines()[2] in page
    unmeasured = dict(res, **bench.recall_headline({"gardens_point_mini": sets["gardens_point_mini"]}))
    # the mini set alone cannot show a loss here: the headline row says so instead of a 0.0
    assert "not measured" in bench.format_table(unmeasured).split("largest net drop")[1].split("\n")[0]
    assert "crops/s" in table and "query, 30 images [two-stage (5)]" in table and "points" in table
    assert "exhaustive landmark scoring, 10 images, float16" in table
    assert res["scoring_float16_vs_float32_copy_max_abs_diff"] < 1e-5   # the same numbers, widened or not
    assert json.loads(json.dumps(bench._jsonable(res)))["query_ms"].keys() == {"10", "30"}
    # db_sizes (10, 30) hold no 1k database: no rows beside the port; with them, one per figure,
    # raw ms and the ratio to the port's time (nothing rescaled to another machine)
    assert "reference_ms" not in res and "beside the plain port" not in table
    ref = dict(res, reference_port_crops_per_s=400.0, reference_rounds=2, reference_port_crops=51,
               reference_port_ms=127.5, reference_ms={"describe": 60.0, "query_1k_exhaustive_int8": 14.0},
               ratio_to_port={"describe": 60.0 / 127.5, "query_1k_exhaustive_int8": 14.0 / 127.5})
    lines = [x for x in bench.format_table(ref).splitlines() if x.startswith("beside the plain port")]
    assert len(lines) == 2 and "at the targets' speed" not in bench.format_table(ref)
    assert "describe 640x480" in lines[0] and "60.0 ms" in lines[0] and "x0.47" in lines[0]
    assert "400 crops/s" in lines[0] and "127.5 ms" in lines[0]
    assert "int8" in lines[1] and "14.0 ms" in lines[1] and "x0.11" in lines[1]


def recall_set(drop: float, lost: float, measured: bool) -> dict:
    return {"two_stage_recall_drop": drop, "two_stage_lost_points": lost, "two_stage_measured": measured}


def test_recall_headline_is_the_worst_set_that_can_show_a_loss():
    sets = {"a": recall_set(-5.5, 1.0, True), "b": recall_set(-6.0, 1.5, True), "c": recall_set(9.0, 9.0, False)}
    h = bench.recall_headline(sets)
    # c cannot show a loss (its figures are not a measurement), so it is neither worst nor most lost
    assert h["recall_headline_set"] == "a" and h["two_stage_recall_drop"] == -5.5
    assert h["two_stage_recall_lost_points"] == 1.5 and h["two_stage_recall_measured"]
    assert h["two_stage_recall_drop_by_set"] == {"a": -5.5, "b": -6.0, "c": 9.0}


def test_recall_headline_without_a_measurable_set_is_none_not_zero():
    h = bench.recall_headline({"mini": recall_set(0.0, 0.0, False)})
    assert not h["two_stage_recall_measured"]
    assert h["two_stage_recall_drop"] is None and h["two_stage_recall_lost_points"] is None
    assert h["recall_headline_set"] is None


def test_heldout_places_are_the_held_back_split_and_distractors_are_not(train_dir):
    from calc_core.data import split_images

    places, others = bench.heldout_paths(train_dir, 3, 5)
    train, held = split_images(train_dir, 0.05)
    assert places == held[:3]                            # the model card's check photos, in its order
    assert len(others) == len(set(others)) == 5 and set(others) <= set(train) and not set(others) & set(held)
    assert bench.heldout_paths(train_dir, 2, 0) == (held[:2], [])
    with pytest.raises(ValueError, match="distractors asked for"):
        bench.heldout_paths(train_dir, 1, len(train) + 1)


def test_recall_sets_without_training_photos_skip_with_a_reason(grid_recognizer, tmp_path):
    bases = [description(s) for s in range(3)]
    p = bench.BenchParams(shortlist=2, recall_shortlist_sweep=(), heldout_places=5, recall_distractors=3)
    logged = []
    sets = bench.recall_sets(grid_recognizer, bases[:2], bases[:2], p, tmp_path / "absent", logged.append)
    # the mini set still runs, against its own database images only
    assert set(sets) == {"gardens_point_mini"} and sets["gardens_point_mini"]["recall_db_size"] == 2
    assert any("without distractors" in m and "absent" in m for m in logged)
    assert any("synthetic recall sets skipped" in m and "absent" in m for m in logged)
    (tmp_path / "few").mkdir()
    cv2.imwrite(str(tmp_path / "few" / "a.png"), np.zeros((8, 8), np.uint8))
    logged.clear()
    assert set(bench.recall_sets(grid_recognizer, bases[:2], bases[:2], p, tmp_path / "few", logged.append)) \
        == {"gardens_point_mini"}
    assert any("skipped" in m for m in logged)


def test_recall_sets_skip_reasons_name_the_parameter(grid_recognizer, train_dir):
    night = [description(s) for s in range(2)]
    logged = []
    p = bench.BenchParams(shortlist=2, recall_shortlist_sweep=(), heldout_places=0, recall_distractors=2)
    assert set(bench.recall_sets(grid_recognizer, night, night, p, train_dir, logged.append)) == {"gardens_point_mini"}
    assert any("skipped: heldout_places = 0" in m for m in logged)
    p = bench.BenchParams(shortlist=2, recall_shortlist_sweep=(), heldout_places=2, recall_distractors=0,
                          synthetic_sets=(("s", 1.0, 0.02),))
    sets = bench.recall_sets(grid_recognizer, night, night, p, train_dir)
    assert sets["gardens_point_mini"]["recall_db_size"] == 2 and sets["s"]["recall_db_size"] == 2
    for names in ((("a", 1.0, 0.0), ("a", 2.0, 0.0)), (("gardens_point_mini", 1.0, 0.0),)):
        with pytest.raises(ValueError, match="names must be unique"):
            bench.recall_sets(grid_recognizer, night, night, bench.BenchParams(synthetic_sets=names), train_dir)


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
    p = bench.BenchParams(shortlist=2, recall_shortlist_sweep=(), heldout_places=2, recall_distractors=3,
                          synthetic_sets=(("s", 1.0, 0.02), ("t", 1.6, 0.05)))
    seen = {}
    real = bench.bench_two_stage_recall

    def spy(recognizer, database, queries, distractors, shortlist, sweep=()):
        seen[len(seen)] = distractors
        return real(recognizer, database, queries, distractors, shortlist, sweep)

    monkeypatch.setattr(bench, "bench_two_stage_recall", spy)
    rec = CountingRecognizer(grid_recognizer)
    sets = bench.recall_sets(rec, night, night, p, train_dir)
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


def test_load_resized_scales_the_longer_side_and_skips_bad_files(tmp_path):
    cv2.imwrite(str(tmp_path / "wide.png"), np.zeros((100, 200, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "tall.png"), np.zeros((300, 150, 3), np.uint8))
    (tmp_path / "bad.jpg").write_bytes(b"not an image")
    out = bench.load_resized([tmp_path / "wide.png", tmp_path / "bad.jpg", tmp_path / "tall.png"], 640)
    assert [x.shape for x in out] == [(320, 640, 3), (640, 320, 3)]


def test_quick_recall_sets_are_larger_than_the_shortlist():
    """Else --quick would report two-stage recall that is exhaustive by construction."""
    p = bench.BenchParams.quick()
    assert p.recall_distractors + min(p.n_pairs, p.heldout_places) > p.shortlist
    assert all(k < p.recall_distractors for k in p.recall_shortlist_sweep)


def test_scoring_stages_only_up_to_the_exhaustive_size(grid_recognizer):
    bases = [description(s) for s in range(4)]
    p = bench.BenchParams(db_sizes=(5, 20), exhaustive_max=3, shortlist=4, query_warmup=0, query_repeats=1)
    q, _ = bench.bench_queries(grid_recognizer, bases, bases[:2], p)
    assert "scoring_ms_float16" not in q and q["query_ms_exhaustive"] == {}


def test_fresh_process_malloc_comparison_runs():
    r = bench.bench_fresh_process_malloc(batch=2, repeats=1, rounds=1)
    assert r["fresh_process_encode_ms_retained"] > 0 and r["fresh_process_encode_ms_default"] > 0
    assert r["fresh_process_retain_speedup"] == pytest.approx(
        r["fresh_process_encode_ms_default"] / r["fresh_process_encode_ms_retained"])


def test_reference_speed_gives_ratios_to_the_port_beside_it(monkeypatch):
    """ratio = ms / the port's ms of the same rounds, with the port timed first in every round;
    hand-picked medians stand in for the clock."""
    calls = []

    def fake_interleaved(fns, warmup, repeats):
        calls.append((len(fns), warmup, repeats))
        assert fns[0]() == "port"                      # the port is the first of each round
        return [(40.0, None), (80.0, None), (12.0, None)]

    monkeypatch.setattr(bench, "_interleaved_median_ms", fake_interleaved)
    out = bench.bench_at_reference_speed(lambda: "port", 20, {"describe": lambda: 1, "query": lambda: 2}, 1, 7)
    assert calls == [(3, 1, 7)]
    assert out["reference_port_crops_per_s"] == pytest.approx(500.0)          # 20 crops in 40 ms
    assert out["reference_ms"] == {"describe": 80.0, "query": 12.0}
    assert out["ratio_to_port"] == pytest.approx({"describe": 2.0, "query": 0.3})
    assert out["reference_port_ms"] == 40.0
    assert out["reference_rounds"] == 7 and out["reference_port_crops"] == 20


def test_reference_speed_section_times_exhaustive_1k_queries(grid_recognizer, monkeypatch):
    base = [description(s) for s in range(3)]
    port_batch = np.random.default_rng(0).integers(0, 256, (4, 120, 160), dtype=np.uint8)
    image = np.random.default_rng(1).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    p = bench.BenchParams(db_sizes=(100, 1_000), exhaustive_max=1_000, query_warmup=0, query_repeats=1,
                          shortlist_sweep=(), reference_rounds=2)
    seen, handed, sections, inside = [], [], [], []
    real_query = PlaceDatabase.query
    cfg = grid_recognizer.config.matching

    def spy(self, desc, k=5):
        if inside:           # only the queries of the section, not bench_queries' own timings
            seen.append((self, len(self), self.storage, self.recognizer.config.matching.shortlist))
        return real_query(self, desc, k=k)

    def at_1k(db, db8):
        handed.extend([db, db8])
        before = cfg.shortlist
        inside.append(True)
        sections.append(bench.reference_speed_section(grid_recognizer, image, port_batch, db, db8, base[:2],
                                                       p.query_warmup, p.reference_rounds))
        inside.clear()
        assert cfg.shortlist == before                                 # restored afterwards
        return sections[-1]

    monkeypatch.setattr(PlaceDatabase, "query", spy)
    res, _ = bench.bench_queries(grid_recognizer, base, base[:2], p, at_1k=at_1k)
    assert len(sections) == 1
    out = sections[0]
    assert set(out["reference_ms"]) == {"describe", "query_1k_exhaustive_float16", "query_1k_exhaustive_int8"}
    assert out["reference_port_crops"] == 4 and out["reference_rounds"] == 2
    assert res["ratio_to_port"] == out["ratio_to_port"]                    # joins bench_queries' results
    # every query ran against bench_queries' own databases at 1,000 images with no shortlist,
    # float16 and int8 alike
    assert [d.storage for d in handed] == ["float16", "int8"]
    assert sorted({(s, n, k) for _, n, s, k in seen}) == [("float16", 1_000, 0), ("int8", 1_000, 0)]
    assert len(seen) == 4 and all(d is handed[0] if s == "float16" else d is handed[1] for d, _, s, _ in seen)
    assert out["ratio_to_port"] == pytest.approx({k: v / out["reference_port_ms"] for k, v in out["reference_ms"].items()})
    # without 1k among the exhaustive sizes the section is never called, and with no rounds nothing is timed
    monkeypatch.setattr(PlaceDatabase, "query", real_query)
    for q in (dataclasses.replace(p, exhaustive_max=100), dataclasses.replace(p, db_sizes=(100,))):
        called = []
        bench.bench_queries(grid_recognizer, base, base[:2], q, at_1k=lambda db, db8: called.append(1) or {})
        assert not called
    assert bench.reference_speed_section(grid_recognizer, image, port_batch, handed[0], handed[1], base[:2], 0, 0) == {}


def test_bench_without_its_data_is_one_error_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("LANDMARKS_GP_MINI", str(tmp_path / "nowhere"))
    assert bench.main(["--quick"]) == 2
    err = capsys.readouterr().err
    assert "error: gardens_point_mini not found" in err and "Traceback" not in err
