"""landmarks.shortlist and the database's FAISS shortlist: exact indexes agree with brute force,
HNSW finds nearly all of the exact shortlist, the index follows additions, a missing FAISS is a
clear config error."""
from __future__ import annotations

import sys
import threading

import numpy as np
import pytest

from calc_core import CalcEncoder
from eval.bench.shortlist_scale import recall, synthetic_holistic
from landmarks import ConfigError, PlaceDatabase, PlaceRecognizer, RecognizerConfig
from landmarks.config import CropConfig, MatchConfig, ProposalConfig
from landmarks.shortlist import CosineMoments, HolisticIndex, IndexSettings, shortlist, top_k
from test_database import _database, _desc

pytest.importorskip("faiss")   # in the test extra, so CI runs these

FLAT = IndexSettings("faiss_flat")
HNSW = IndexSettings("faiss_hnsw")   # the database's defaults: M 32, efSearch 512


def unit_rows(rng: np.random.Generator, n: int, dim: int = 1064) -> np.ndarray:
    x = rng.standard_normal((n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_four_vectors_come_back_in_cosine_order():
    e = np.eye(4, dtype=np.float32)
    db = np.stack([0.6 * e[0] + 0.8 * e[1], e[0], e[2], -e[0]])   # cosines with e0: 0.6, 1, 0, -1
    for found in (shortlist(e[0], db, 3), HolisticIndex(db, FLAT).search(e[0], 3)):
        assert found.tolist() == [1, 0, 2]
    assert shortlist(e[0], db, 10).tolist() == [1, 0, 2, 3]   # k beyond the map: all of it
    assert HolisticIndex(db, FLAT).search(e[0], 10).tolist() == [1, 0, 2, 3]
    assert top_k(np.array([0.1, 0.3]), 0).size == 0


def test_faiss_flat_gives_the_numpy_shortlist_on_random_unit_vectors():
    rng = np.random.default_rng(0)
    db, queries = unit_rows(rng, 3_000), unit_rows(rng, 20)
    flat = HolisticIndex(db, FLAT)
    assert flat.n == 3_000
    for q in queries:
        # distinct random cosines: no ties, so the same rows in the same order
        assert flat.search(q, 50).tolist() == shortlist(q, db, 50).tolist()


def test_hnsw_finds_at_least_95_percent_of_the_exact_shortlist():
    # CALC-like descriptors (eval.bench.shortlist_scale: low intrinsic dimension, as real ones);
    # isotropic random vectors, which real descriptors are not, are a graph index's worst case
    db = synthetic_holistic(5_000, seed=1)
    queries = synthetic_holistic(30, seed=2)
    graph = HolisticIndex(db, HNSW)
    found = [graph.search(q, 100) for q in queries]
    exact = [shortlist(q, db, 100) for q in queries]
    assert all(len(f) == 100 for f in found)
    assert recall(found, exact) >= 0.95
    assert recall(exact, exact) == 1.0 and recall([f[:50] for f in exact], exact) == 0.5


def test_cosine_moments_give_the_mean_and_deviation_of_every_cosine():
    e = np.eye(3)
    db = np.stack([e[0], e[1], (e[0] + e[1]) / np.sqrt(2)])   # cosines with e0: 1, 0, 0.707
    mean, std = CosineMoments.empty(3).extended(db).mean_std(e[0])
    want = np.array([1.0, 0.0, 1 / np.sqrt(2)])
    assert mean == pytest.approx(want.mean()) and std == pytest.approx(want.std())
    rng = np.random.default_rng(1)
    rows, q = unit_rows(rng, 500), unit_rows(rng, 1)[0]
    whole = CosineMoments.empty(1064).extended(rows)
    parts = CosineMoments.empty(1064).extended(rows[:123], chunk=50).extended(rows[123:], chunk=64)
    cos = rows.astype(np.float64) @ q
    for m in (whole, parts):   # in one go or added in parts, in any chunking: the same sums
        assert m.n == 500
        np.testing.assert_allclose(m.mean_std(q), (cos.mean(), cos.std()), rtol=1e-9)
    assert CosineMoments.empty(4).mean_std(np.ones(4)) == (0.0, 0.0)


def test_an_unknown_index_kind_is_refused():
    with pytest.raises(ValueError, match="faiss_flat"):
        HolisticIndex(np.eye(3, dtype=np.float32), IndexSettings("annoy"))


@pytest.fixture
def recognizer():
    return PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=8),
                                            crops=CropConfig(centre=False), matching=MatchConfig(shortlist=10)),
                           encoder=CalcEncoder.untrained(0, precision="fp32"))


def ranked(db: PlaceDatabase, query, k: int = 5) -> list[tuple[str, float, str, int]]:
    return [(m.key, m.score, m.method, m.n_mutual) for m in db.query(query, k=k)]


@pytest.mark.parametrize("method, moments", [("fusion", "scored"), ("fusion", "map"), ("landmarks", "map")])
def test_the_database_gives_the_same_results_with_either_exact_index(recognizer, method, moments):
    """FAISS scores the shortlist's rows alone: fusion's map-wide holistic moments then come from
    the map's sums (CosineMoments), and give the scores ranking every image gives."""
    rng = np.random.default_rng(3)
    descs = [_desc(rng, 8) for _ in range(60)]
    db = _database(recognizer, descs)
    cfg = recognizer.config.matching
    cfg.method, cfg.fusion_moments = method, moments
    queries = [descs[7], descs[31], _desc(rng, 8)]
    by_numpy = [ranked(db, q) for q in queries]
    full = [db.score_images(q) for q in queries]
    cfg.shortlist_index = "faiss_flat"
    for q, want, every in zip(queries, by_numpy, full):
        got = ranked(db, q)
        assert [g[0] for g in got] == [w[0] for w in want] and [g[2:] for g in got] == [w[2:] for w in want]
        # the shortlist's holistic cosines are taken in float32 over its rows alone: equal to rounding
        # (~1e-7), which fusion's z-scores divide by the cosines' spread over the shortlist (~1e-2)
        tol = 1e-4 if method == "fusion" else 1e-6
        np.testing.assert_allclose([g[1] for g in got], [w[1] for w in want], rtol=1e-5, atol=tol)
        np.testing.assert_array_equal(db.score_images(q).scores, every.scores)   # ranking all: the same path
    assert ranked(db, descs[7], k=1)[0][0] == "7"


def test_the_map_moments_follow_additions(recognizer):
    rng = np.random.default_rng(6)
    db = _database(recognizer, [_desc(rng, 8) for _ in range(30)])
    cfg = recognizer.config.matching
    cfg.method, cfg.fusion_moments, cfg.shortlist_index = "fusion", "map", "faiss_flat"
    q = _desc(rng, 8)
    db.query(q)
    assert db._cosine_moments.n == 30
    db.add("new", _desc(rng, 8))
    got = ranked(db, q)
    assert db._cosine_moments.n == 31                # the new row summed in, not the map again
    cfg.shortlist_index = "numpy"
    want = ranked(db, q)
    assert [g[0] for g in got] == [w[0] for w in want]
    np.testing.assert_allclose([g[1] for g in got], [w[1] for w in want], rtol=1e-5, atol=1e-4)


def test_a_faiss_query_takes_the_holistic_cosine_of_the_shortlist_only(recognizer, monkeypatch):
    import landmarks.database as database

    db = _database(recognizer, [_desc(np.random.default_rng(4), 8) for _ in range(40)])
    seen = []
    real = database.holistic_scores
    monkeypatch.setattr(database, "holistic_scores", lambda q, rows: seen.append(len(rows)) or real(q, rows))
    recognizer.config.matching.shortlist_index = "faiss_hnsw"
    db.query(db.description("3"), k=5)
    db.query(db.description("3"), k=11)     # more than the shortlist: every image ranked
    db.score_images(db.description("3"))    # every image ranked
    assert seen == [10, 40, 40]


def test_the_index_is_built_once_and_rebuilt_after_an_addition(recognizer):
    rng = np.random.default_rng(5)
    db = _database(recognizer, [_desc(rng, 8) for _ in range(30)])
    recognizer.config.matching.shortlist_index = "faiss_flat"
    assert db._holistic_index is None                        # lazily: nothing before the first query
    q = _desc(rng, 8)
    db.query(q)
    first = db._holistic_index
    assert first is not None and first.n == 30
    db.query(q)
    assert db._holistic_index is first                       # reused while nothing was added
    db.add("new", q)
    assert db._holistic_index is None                        # dropped by add
    assert db.query(q, k=1)[0].key == "new"                  # the new image is found
    assert db._holistic_index.n == 31
    recognizer.config.matching.hnsw_ef_search = 64
    recognizer.config.matching.shortlist_index = "faiss_hnsw"
    db.query(q)
    assert db._holistic_index.settings.kind == "faiss_hnsw"  # another index asked for: rebuilt


def test_a_loaded_map_rebuilds_its_index_and_its_file_is_unchanged(recognizer, tmp_path):
    rng = np.random.default_rng(6)
    db = _database(recognizer, [_desc(rng, 8) for _ in range(25)])
    q = _desc(rng, 8)
    db.save(tmp_path / "plain.npz")
    recognizer.config.matching.shortlist_index = "faiss_hnsw"
    want = ranked(db, q)
    db.save(tmp_path / "indexed.npz")
    with np.load(tmp_path / "plain.npz") as a, np.load(tmp_path / "indexed.npz") as b:
        assert sorted(a.files) == sorted(b.files)   # no index member: the format is unchanged
    loaded = PlaceDatabase.load(tmp_path / "indexed.npz", recognizer)
    assert loaded._holistic_index is None and ranked(loaded, q) == want


def test_queries_while_another_thread_adds(recognizer):
    rng = np.random.default_rng(7)
    descs = [_desc(rng, 8) for _ in range(80)]
    db = _database(recognizer, descs[:20])
    recognizer.config.matching.shortlist_index = "faiss_flat"
    errors, wrong = [], []

    def add_the_rest():
        for k in range(20, 80):
            db.add(str(k), descs[k])

    def query_stored():
        try:
            for k in range(0, 20, 2):
                best = db.query(descs[k], k=1)[0].key
                if best != str(k):
                    wrong.append((k, best))
        except Exception as exc:   # noqa: BLE001 - reported below, not lost in the thread
            errors.append(exc)

    threads = [threading.Thread(target=add_the_rest)] + [threading.Thread(target=query_stored) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and wrong == [] and len(db) == 80


def test_a_missing_faiss_is_a_config_error_naming_the_install(recognizer, monkeypatch):
    monkeypatch.setitem(sys.modules, "faiss", None)   # makes `import faiss` raise ImportError
    with pytest.raises(ConfigError, match=r"pip install faiss-cpu.*landmarks\[scale\]"):
        RecognizerConfig.from_dict({"matching": {"shortlist_index": "faiss_hnsw"}})
    assert RecognizerConfig.from_dict({"matching": {"shortlist_index": "numpy"}})   # numpy needs nothing
    # a config changed in code is not validated: the first query that needs the index says it
    db = _database(recognizer, [_desc(np.random.default_rng(8), 8) for _ in range(20)])
    recognizer.config.matching.shortlist_index = "faiss_flat"
    with pytest.raises(ConfigError, match="pip install faiss-cpu"):
        db.query(db.description("0"))


@pytest.mark.parametrize("option, value", [("hnsw_m", 2), ("hnsw_m", 1000), ("hnsw_ef_search", 0),
                                           ("shortlist_index", "annoy")])
def test_index_options_out_of_range_are_refused(option, value):
    with pytest.raises(ConfigError, match=option):
        RecognizerConfig.from_dict({"matching": {option: value}})


def test_an_hnsw_search_may_take_its_own_ef_search_and_leaves_the_index_as_it_was():
    pytest.importorskip("faiss")
    rng = np.random.default_rng(3)
    db = rng.standard_normal((2_000, 64)).astype(np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    q = db[:20] + 0.3 * rng.standard_normal((20, 64)).astype(np.float32)
    index = HolisticIndex(db, IndexSettings("faiss_hnsw", hnsw_m=8, hnsw_ef_search=16))
    exact = [set(shortlist(x, db, 50)) for x in q]
    found = lambda **kw: np.mean([len(set(index.search(x, 50, **kw)) & e) / 50 for x, e in zip(q, exact)])  # noqa: E731
    before = found()
    assert found(ef_search=512) > before                      # a wider search finds more of the exact list
    assert found() == before                                   # and the index's own setting is untouched
