"""9. The holistic shortlist at scale: per-query time of the three ``matching.shortlist_index``
ways (numpy brute force, FAISS flat, FAISS HNSW) at 10k / 100k / 1M images, HNSW's recall of the
exact shortlist, and what building each index costs.

The descriptors are synthetic (no real set of 1M images is at hand) but made to share what
matters to a graph index with real CALC holistic descriptors. Measured here on the 600 Gardens
Point images: non-negative, mean pairwise cosine 0.82, and a low intrinsic dimension (the
participation ratio of the centred spectrum, (sum l)^2 / sum l^2, is 18). So: ReLU of a fixed
mean plus a 128-D latent with a decaying spectrum plus a little full-rank noise, L2-normalised
(``descriptor_stats`` reports the same three figures for them). Isotropic random unit vectors
have no such structure and are a graph index's worst case: one row reports HNSW recall on
those at the smallest size. Queries are fresh samples of the same model (places not in the map),
so recall counts the whole top-k, not just an easy nearest neighbour.
"""
from __future__ import annotations

import statistics
import time
from typing import Callable, Sequence

import numpy as np

from calc_core import DESCRIPTOR_DIM
from calc_core.config import ConfigError
from landmarks.config import MatchConfig
from landmarks.shortlist import HolisticIndex, IndexSettings, load_faiss, shortlist

from .params import BenchParams

HEADLINE_RECALL = 0.95  # the per-size keys report the cheapest efSearch reaching this share of the exact shortlist
MODEL_SEED = 1234        # the synthetic model itself (mean, basis); samples take their own seeds
LATENT_RANK, SPECTRUM_DECAY, LATENT_AMPLITUDE, NOISE_SD = 128, 0.55, 0.22, 0.1


def synthetic_holistic(n: int, seed: int, structured: bool = True, chunk: int = 65_536) -> np.ndarray:
    """(n, 1064) float32 unit rows, generated ``chunk`` rows at a time into one array (at 1M
    images the array is 4.3 GB: no second copy of it is ever made). ``structured``: the CALC-like
    model of the module docstring; else isotropic random unit vectors."""
    model = np.random.default_rng(MODEL_SEED)
    mean = model.standard_normal(DESCRIPTOR_DIM, dtype=np.float32)
    spectrum = LATENT_AMPLITUDE * np.arange(1, LATENT_RANK + 1, dtype=np.float32) ** -SPECTRUM_DECAY
    basis = model.standard_normal((LATENT_RANK, DESCRIPTOR_DIM), dtype=np.float32) * spectrum[:, None]
    rng = np.random.default_rng(seed)
    out = np.empty((n, DESCRIPTOR_DIM), np.float32)
    for start in range(0, n, chunk):
        rows = out[start:start + chunk]
        rng.standard_normal(rows.shape, dtype=np.float32, out=rows)
        if structured:
            rows *= NOISE_SD
            rows += rng.standard_normal((len(rows), LATENT_RANK), dtype=np.float32) @ basis
            rows += mean
            np.maximum(rows, 0, out=rows)
        rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    return out


def descriptor_stats(x: np.ndarray) -> dict:
    """The figures the synthetic model is matched to real CALC descriptors on (module docstring)."""
    cos = x @ x.T
    off_diagonal = cos[~np.eye(len(x), dtype=bool)]
    spectrum = np.linalg.svd(x - x.mean(axis=0), compute_uv=False) ** 2
    return {"mean_cosine": float(off_diagonal.mean()),
            "participation_ratio": float(spectrum.sum() ** 2 / (spectrum ** 2).sum()),
            "zero_fraction": float((x == 0).mean())}


def searched_in_turn(searches: Sequence[Callable[[np.ndarray], np.ndarray]], queries: np.ndarray
                     ) -> list[tuple[float, list[np.ndarray]]]:
    """Per search: its median ms over the queries and what it found for each. The searches take
    each query in turn (after one warm-up call each), so machine drift hits them alike."""
    for search in searches:
        search(queries[0])
    times: list[list[float]] = [[] for _ in searches]
    found: list[list[np.ndarray]] = [[] for _ in searches]
    for q in queries:
        for i, search in enumerate(searches):
            t = time.perf_counter()
            found[i].append(search(q))
            times[i].append((time.perf_counter() - t) * 1000)
    return [(statistics.median(t), f) for t, f in zip(times, found)]


def recall(found: Sequence[np.ndarray], exact: Sequence[np.ndarray]) -> float:
    """Mean over queries of the share of the exact shortlist that was found."""
    return float(np.mean([np.intersect1d(f, e).size / max(len(e), 1) for f, e in zip(found, exact)]))


def built(db: np.ndarray, settings: IndexSettings) -> tuple[HolisticIndex, float]:
    """The index of ``db`` and its build time in seconds."""
    t = time.perf_counter()
    index = HolisticIndex(db, settings)
    return index, time.perf_counter() - t


def bench_one_size(db: np.ndarray, queries: np.ndarray, k: int, hnsw: IndexSettings,
                   ef_sweep: Sequence[int] = ()) -> dict:
    """All three ways on one map. Only one index exists at a time (each holds a copy of ``db``),
    so numpy brute force is timed twice, in turn with each, and each ratio is to its own round.
    ``ef_sweep``: other HNSW efSearch values, each searched on the same graph in turn with the default."""
    brute = lambda q: shortlist(q, db, k)  # noqa: E731
    flat, flat_build_s = built(db, IndexSettings("faiss_flat"))
    (numpy_flat_ms, exact), (flat_ms, flat_found) = searched_in_turn([brute, lambda q: flat.search(q, k)], queries)
    del flat
    graph, hnsw_build_s = built(db, hnsw)
    (numpy_ms, _), (hnsw_ms, hnsw_found) = searched_in_turn([brute, lambda q: graph.search(q, k)], queries)
    sweep = {}
    if ef_sweep:
        searches = [lambda q: graph.search(q, k)] + [lambda q, ef=ef: graph.search(q, k, ef_search=ef) for ef in ef_sweep]
        timed = searched_in_turn(searches, queries)
        sweep = {hnsw.hnsw_ef_search: {"ms": timed[0][0], "recall": recall(timed[0][1], exact)},
                 **{ef: {"ms": ms, "recall": recall(found, exact)} for ef, (ms, found) in zip(ef_sweep, timed[1:])}}
    return {"numpy_ms": numpy_ms, "faiss_hnsw_ms": hnsw_ms, "hnsw_ratio_to_numpy": hnsw_ms / numpy_ms,
            "hnsw_recall": recall(hnsw_found, exact), "hnsw_build_s": hnsw_build_s, "hnsw_by_ef_search": sweep,
            "numpy_ms_beside_flat": numpy_flat_ms, "faiss_flat_ms": flat_ms,
            "flat_ratio_to_numpy": flat_ms / numpy_flat_ms, "flat_build_s": flat_build_s,
            # exact both: the same set for every query, barring ties
            "flat_same_shortlist": float(np.mean([set(f) == set(e) for f, e in zip(flat_found, exact)]))}


def size_name(n: int) -> str:
    """10k, 100k, 1m: the size in a JSON key."""
    return f"{n // 1_000_000}m" if n % 1_000_000 == 0 else f"{n // 1_000}k" if n % 1_000 == 0 else str(n)


def bench_shortlist_scale(p: BenchParams, log: Callable[[str], None] = lambda s: None) -> dict:
    """Every size of ``p.shortlist_scale_sizes``, the shortlist of ``p.shortlist`` with HNSW at
    the database's defaults and at the efSearch values of ``p.hnsw_ef_sweep``. Keys
    ``shortlist_<size>_query_ms`` and ``shortlist_<size>_recall`` per size, at
    ``shortlist_<size>_ef_search``: the smallest efSearch tried whose recall reaches
    HEADLINE_RECALL, else the largest; the 1M ones stay None, with ``shortlist_1m_note`` saying
    why, when 1M is not run."""
    res: dict = {"shortlist_1m_query_ms": None, "shortlist_1m_recall": None}
    try:
        load_faiss()
    except ConfigError as exc:
        return {**res, "shortlist_scale_note": str(exc), "shortlist_1m_note": "FAISS is not installed"}
    defaults = MatchConfig()
    hnsw = IndexSettings("faiss_hnsw", defaults.hnsw_m, defaults.hnsw_ef_search)
    k, sizes = p.shortlist, sorted(p.shortlist_scale_sizes)
    queries = synthetic_holistic(p.shortlist_scale_queries, seed=p.seed + 1)
    by_size = {}
    for n in sizes:
        log(f"shortlist at {n:,} synthetic images: generating, then numpy / FAISS flat / FAISS HNSW ...")
        db = synthetic_holistic(n, seed=p.seed + 2)
        by_size[n] = one = bench_one_size(db, queries, k, hnsw, p.hnsw_ef_sweep)
        # the headline: the smallest efSearch that reaches the target recall (else the largest tried)
        tried = one["hnsw_by_ef_search"] or {hnsw.hnsw_ef_search: {"ms": one["faiss_hnsw_ms"],
                                                                    "recall": one["hnsw_recall"]}}
        ef = next((e for e in sorted(tried) if tried[e]["recall"] >= HEADLINE_RECALL), max(tried))
        res[f"shortlist_{size_name(n)}_query_ms"] = tried[ef]["ms"]
        res[f"shortlist_{size_name(n)}_recall"] = tried[ef]["recall"]
        res[f"shortlist_{size_name(n)}_ef_search"] = ef
        del db
    if 1_000_000 not in by_size:
        res["shortlist_1m_note"] = f"1M images not run (sizes run: {', '.join(map(size_name, sizes))})"
    smallest = sizes[0]
    log(f"shortlist: HNSW recall on isotropic random vectors at {smallest:,} images ...")
    iso = synthetic_holistic(smallest, seed=p.seed + 2, structured=False)
    iso_queries = synthetic_holistic(p.shortlist_scale_queries, seed=p.seed + 1, structured=False)
    graph, _ = built(iso, hnsw)
    res["shortlist_isotropic_recall"] = recall([graph.search(q, k) for q in iso_queries],
                                               [shortlist(q, iso, k) for q in iso_queries])
    res.update(shortlist_scale=by_size, shortlist_scale_k=k, shortlist_scale_queries=len(queries),
               shortlist_scale_hnsw_m=hnsw.hnsw_m, shortlist_scale_hnsw_ef_search=hnsw.hnsw_ef_search,
               shortlist_isotropic_size=smallest,
               shortlist_descriptor_stats=descriptor_stats(synthetic_holistic(1_000, seed=p.seed + 3)))
    return res
