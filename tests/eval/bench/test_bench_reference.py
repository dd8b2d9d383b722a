"""eval.bench.reference: describe and the 1k query as ratios to the plain port's time beside them."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bench_descriptions import description
from eval.bench import reference
from eval.bench.params import BenchParams
from eval.bench.queries import bench_queries
from landmarks import PlaceDatabase


def test_reference_speed_gives_ratios_to_the_port_beside_it(monkeypatch):
    """ratio = ms / the port's ms of the same rounds, with the port timed first in every round;
    hand-picked medians stand in for the clock."""
    calls = []

    def fake_interleaved(fns, warmup, repeats):
        calls.append((len(fns), warmup, repeats))
        assert fns[0]() == "port"                      # the port is the first of each round
        return [(40.0, None), (80.0, None), (12.0, None)]

    monkeypatch.setattr(reference, "interleaved_median_ms", fake_interleaved)
    out = reference.bench_at_reference_speed(lambda: "port", 20, {"describe": lambda: 1, "query": lambda: 2}, 1, 7)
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
    p = BenchParams(db_sizes=(100, 1_000), exhaustive_max=1_000, query_warmup=0, query_repeats=1,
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
        sections.append(reference.reference_speed_section(grid_recognizer, image, port_batch, db, db8, base[:2],
                                                          p.query_warmup, p.reference_rounds))
        inside.clear()
        assert cfg.shortlist == before                                 # restored afterwards
        return sections[-1]

    monkeypatch.setattr(PlaceDatabase, "query", spy)
    res, _ = bench_queries(grid_recognizer, base, base[:2], p, at_1k=at_1k)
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
        bench_queries(grid_recognizer, base, base[:2], q, at_1k=lambda db, db8: called.append(1) or {})
        assert not called
    assert reference.reference_speed_section(grid_recognizer, image, port_batch, handed[0], handed[1], base[:2],
                                             0, 0) == {}
