"""eval.bench.shortlist_scale: the shortlist section yields its keys at tiny sizes, its synthetic
descriptors have the statistics it claims, and without FAISS it says so instead of failing."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from eval.bench.output import shortlist_scale_rows
from eval.bench.params import BenchParams
from eval.bench.shortlist_scale import bench_shortlist_scale, descriptor_stats, size_name, synthetic_holistic

TINY = BenchParams(shortlist=5, shortlist_scale_sizes=(400, 200), shortlist_scale_queries=3, hnsw_ef_sweep=(8, 256))


def test_the_section_yields_its_keys_at_tiny_sizes():
    pytest.importorskip("faiss")
    res = bench_shortlist_scale(TINY)
    assert set(res["shortlist_scale"]) == {200, 400}
    for n in ("200", "400"):
        assert res[f"shortlist_{n}_query_ms"] > 0 and 0 <= res[f"shortlist_{n}_recall"] <= 1
    # 1M not run: its keys stay None, and a note says which sizes ran
    assert res["shortlist_1m_query_ms"] is None and res["shortlist_1m_recall"] is None
    assert res["shortlist_1m_note"] == "1M images not run (sizes run: 200, 400)"
    for s in res["shortlist_scale"].values():
        assert s["flat_same_shortlist"] == 1.0                       # exact: the numpy shortlist
        assert s["hnsw_ratio_to_numpy"] == pytest.approx(s["faiss_hnsw_ms"] / s["numpy_ms"])
        assert s["flat_ratio_to_numpy"] == pytest.approx(s["faiss_flat_ms"] / s["numpy_ms_beside_flat"])
        assert s["hnsw_build_s"] > 0 and s["flat_build_s"] > 0
        # every efSearch searched on the same graph; a larger one finds at least as much here
        by_ef = s["hnsw_by_ef_search"]
        assert set(by_ef) == {8, 256, 512} and by_ef[8]["recall"] <= by_ef[512]["recall"]
    for n in ("200", "400"):   # the headline: the cheapest efSearch reaching 95 %, else the largest
        by_ef = res["shortlist_scale"][int(n)]["hnsw_by_ef_search"]
        reaching = sorted(e for e in by_ef if by_ef[e]["recall"] >= 0.95)
        assert res[f"shortlist_{n}_ef_search"] == (reaching[0] if reaching else 512)
        assert res[f"shortlist_{n}_recall"] == by_ef[res[f"shortlist_{n}_ef_search"]]["recall"]
    assert res["shortlist_isotropic_size"] == 200 and 0 <= res["shortlist_isotropic_recall"] <= 1
    assert res["shortlist_scale_k"] == 5 and res["shortlist_scale_hnsw_m"] == 32
    rows = list(shortlist_scale_rows(res))
    assert rows[0][0] == "shortlist of 5, 200 synthetic images: faiss_hnsw" and "recall@5" in rows[0][2]
    assert rows[-1][1] == "not run" and all("{" not in cell for row in rows for cell in row)


def test_synthetic_descriptors_have_the_statistics_of_real_calc_ones():
    x = synthetic_holistic(1_000, seed=0, chunk=300)           # several chunks
    assert x.dtype == np.float32 and x.shape == (1_000, 1064)
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), 1, rtol=1e-5)
    stats = descriptor_stats(x)
    # real CALC on Gardens Point: mean cosine 0.82, participation ratio 18 (the module docstring)
    assert 0.77 <= stats["mean_cosine"] <= 0.87 and 12 <= stats["participation_ratio"] <= 25
    assert x.min() >= 0 and 0.2 <= stats["zero_fraction"] <= 0.6
    iso = descriptor_stats(synthetic_holistic(1_000, seed=0, structured=False))
    assert abs(iso["mean_cosine"]) < 0.01 and iso["participation_ratio"] > 500   # no structure at all


def test_one_million_is_named_1m():
    assert [size_name(n) for n in (300, 10_000, 100_000, 1_000_000)] == ["300", "10k", "100k", "1m"]


def test_without_faiss_the_section_says_so(monkeypatch):
    monkeypatch.setitem(sys.modules, "faiss", None)
    res = bench_shortlist_scale(TINY)
    assert "pip install faiss-cpu" in res["shortlist_scale_note"] and res["shortlist_1m_query_ms"] is None
    assert list(shortlist_scale_rows(res)) == [("holistic shortlist at scale", "skipped", res["shortlist_scale_note"])]
