"""eval.bench.queries: query timings at every size, float16 beside int8 (no timing assertions)."""
from __future__ import annotations

from bench_descriptions import D, description
from eval.bench.params import BenchParams
from eval.bench.queries import bench_queries


def test_queries_at_every_size_with_their_int8_twin(grid_recognizer):
    bases = [description(s) for s in range(4)]
    queries = [description(s + 100) for s in range(2)]
    p = BenchParams(db_sizes=(5, 20), exhaustive_max=20, shortlist=4, query_warmup=0, query_repeats=1)
    before = grid_recognizer.config.matching.shortlist
    q, db = bench_queries(grid_recognizer, bases, queries, p)
    assert len(db) == 20
    assert set(q["query_ms_exhaustive"]) == {5, 20} and set(q["query_ms_two_stage"]) == {5, 20}
    assert q["query_ms"][5] == q["query_ms_exhaustive"][5]
    assert grid_recognizer.config.matching.shortlist == before != 4   # restored after timing with 4
    # int8 twin: 1-byte codes plus a float32 scale and an int32 code sum per landmark
    pad = 12
    assert q["bytes_per_image_int8"] == pad * D + pad * 4 + pad * 4 + pad * 2 * 4 + pad * 4 * 4 + 4 + D * 4 + 2 * 4
    assert set(q["query_ms_exhaustive_int8"]) == {5, 20}
    # the scoring breakdown runs at the largest exhaustive size up to 1k
    assert q["scoring_stages_db_size"] == 20
    assert min(q["scoring_ms_float16"], q["scoring_ms_float32_copy"], q["scoring_ms_product_only"]) > 0
    assert q["scoring_float16_vs_float32_copy_max_abs_diff"] < 1e-5   # the same numbers, widened or not
    # every shortlisted image is verified
    assert q["verify_pairs_per_query"] == 4 and q["verify_query_ms_on"] > 0


def test_scoring_stages_only_up_to_the_exhaustive_size(grid_recognizer):
    bases = [description(s) for s in range(4)]
    p = BenchParams(db_sizes=(5, 20), exhaustive_max=3, shortlist=4, query_warmup=0, query_repeats=1)
    q, _ = bench_queries(grid_recognizer, bases, bases[:2], p)
    assert "scoring_ms_float16" not in q and q["query_ms_exhaustive"] == {}
