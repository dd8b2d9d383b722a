"""3. Query time at scale: exhaustive and two-stage queries against growing databases (float16
and int8 storage), where the exhaustive time goes, and what spatial verification costs."""
from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np
import torch

from landmarks import ImageDescription, PlaceDatabase, PlaceRecognizer
from landmarks.score import BlockSimilarity, landmark_scores

from .databases import PerturbedStream, shortlist_of
from .memory import storage_bytes_per_image
from .params import BenchParams
from .timing import cycled, interleaved_median_ms, median_ms


def time_queries(db: PlaceDatabase, queries: Sequence[ImageDescription], shortlist: int,
                 warmup: int, repeats: int) -> float:
    """Median ms of db.query(q, k=5) over ``repeats`` real queries (cycled), after a warm-up."""
    with shortlist_of(db, shortlist):
        ms, _ = median_ms(cycled(queries, lambda q: db.query(q, k=5)), warmup, repeats)
    return ms


def bench_verification(db: PlaceDatabase, queries: Sequence[ImageDescription], shortlist: int,
                       warmup: int, repeats: int) -> dict:
    """Two-stage query time with spatial verification off and on (interleaved, same queries), and
    the difference per verified pair (every shortlisted image is verified)."""
    cfg = db.recognizer.config.verification
    saved = cfg.enabled

    def query_with(enabled: bool) -> Callable[[], object]:
        def one(q):
            cfg.enabled = enabled
            return db.query(q, k=5)
        return cycled(queries, one)

    try:
        with shortlist_of(db, shortlist):
            (off, _), (on, _) = interleaved_median_ms([query_with(False), query_with(True)], warmup, repeats)
    finally:
        cfg.enabled = saved
    pairs = min(shortlist, len(db)) if shortlist else len(db)
    return {"verify_query_ms_off": off, "verify_query_ms_on": on, "verify_pairs_per_query": pairs,
            "verify_ms_per_pair": (on - off) / max(pairs, 1)}


def bench_queries(recognizer: PlaceRecognizer, bases: Sequence[ImageDescription],
                  queries: Sequence[ImageDescription], p: BenchParams,
                  at_1k: Callable[[PlaceDatabase, PlaceDatabase], dict] | None = None) -> tuple[dict, PlaceDatabase]:
    """One database grown to each size in turn (the largest built once); both query modes timed.

    An int8-storage twin holding the same images is timed beside it up to ``exhaustive_max``.
    ``at_1k(db, db8)``, when given, runs on the two while they hold 1,000 images (if 1,000 is
    an exhaustive size), and what it returns joins the results.
    """
    db = PlaceDatabase(recognizer, storage="float16")
    db8 = PlaceDatabase(recognizer, storage="int8")
    stream = PerturbedStream(bases, np.random.default_rng(p.seed + 1), p.descriptor_noise, p.box_jitter)
    exhaustive, two_stage, exhaustive8, two_stage8, build_s, stages, extra = {}, {}, {}, {}, 0.0, {}, {}
    # where the exhaustive query's time goes, at the largest exhaustive size up to 1k (the target's)
    stage_size = max((n for n in p.db_sizes if n <= min(1_000, p.exhaustive_max)), default=None)
    for n in sorted(p.db_sizes):
        t = time.perf_counter()
        stream.fill([db, db8] if n <= p.exhaustive_max else db, n)
        build_s += time.perf_counter() - t
        if n <= p.exhaustive_max:
            exhaustive[n] = time_queries(db, queries, 0, p.query_warmup, p.query_repeats)
            exhaustive8[n] = time_queries(db8, queries, 0, p.query_warmup, p.query_repeats)
            two_stage8[n] = time_queries(db8, queries, p.shortlist, p.query_warmup, p.query_repeats)
        if n == stage_size:
            stages = bench_scoring_stages(db, queries, p.query_warmup, p.query_repeats)
            stages.update(bench_verification(db, queries, p.shortlist, p.query_warmup, p.query_repeats))
        if n == 1_000 and n <= p.exhaustive_max and at_1k is not None:
            extra = at_1k(db, db8)
        two_stage[n] = time_queries(db, queries, p.shortlist, p.query_warmup, p.query_repeats)
    # the shortlist size trades time for recall: other sizes timed on the largest database
    largest = max(p.db_sizes)
    sweep_ms = {k: time_queries(db, queries, k, p.query_warmup, p.query_repeats)
                for k in p.shortlist_sweep if k < largest}
    headline = {n: (exhaustive[n] if n <= 1_000 and n in exhaustive else two_stage[n]) for n in two_stage}
    bytes8 = storage_bytes_per_image(db8)
    return {"query_ms": headline, "query_ms_exhaustive": exhaustive, "query_ms_two_stage": two_stage,
            "query_ms_exhaustive_int8": exhaustive8, "query_ms_two_stage_int8": two_stage8,
            "bytes_per_image_int8": bytes8["bytes_per_image"], "query_ms_largest_by_shortlist": sweep_ms,
            "query_shortlist": p.shortlist, "query_db_build_s": build_s, **stages, **extra}, db


def bench_scoring_stages(db: PlaceDatabase, queries: Sequence[ImageDescription], warmup: int, repeats: int,
                         chunk: int = 64) -> dict:
    """Where an exhaustive query's landmark scoring spends its time, on ``db``'s own float16
    arrays, timed apart from the query rows: three passes called in turn, round after round, on
    the same query each round (cycled): landmark_scores as the database runs it (float16 blocks
    widened to float32), the same from a float32 copy of the store (no widening), and the
    float32 similarity product alone over the same blocks (no reductions). The two scoring
    passes must agree (same numbers, only the widening differs)."""
    snap = db._snapshot()
    cfg = db.recognizer.config.matching
    lm32 = snap.landmarks.astype(np.float32)

    def scores(lm: np.ndarray) -> Callable[[], object]:
        return cycled(queries, lambda q: landmark_scores(q.landmarks, q.box_sizes, lm, snap.sizes, snap.counts, cfg,
                                                         chunk)[0])

    def product(query: ImageDescription) -> None:
        # the blocks landmark_scores computes from the float32 copy, without its reductions
        similarity = BlockSimilarity(query.landmarks, lm32, chunk)
        with torch.inference_mode():
            for start in range(0, similarity.B, chunk):
                similarity(start, min(start + chunk, similarity.B))

    (ms16, s16), (ms32, s32), (ms_prod, _) = interleaved_median_ms(
        [scores(snap.landmarks), scores(lm32), cycled(queries, product)], warmup, repeats)
    return {"scoring_stages_db_size": snap.n, "scoring_ms_float16": ms16, "scoring_ms_float32_copy": ms32,
            "scoring_ms_product_only": ms_prod, "scoring_float16_vs_float32_copy_max_abs_diff": float(np.abs(s16 - s32).max())}


def bench_whitened_landmarks(unwhitened: PlaceRecognizer, whitened: PlaceRecognizer,
                             bases: tuple[Sequence[ImageDescription], Sequence[ImageDescription]],
                             queries: tuple[Sequence[ImageDescription], Sequence[ImageDescription]],
                             p: BenchParams, n: int = 1_000) -> dict:
    """The default recogniser's landmark descriptors (centred, whitened to the crop weights'
    ``landmark_dim``, 128) against the uncentred 1,064-D ones the rest of the bench stores:
    an ``n``-image map of each (perturbed copies of the same images, each described by its own
    recogniser), exhaustive query times interleaved, and the bytes stored per image. ``bases``
    and ``queries``: (unwhitened, whitened) descriptions of the same images."""
    dbs = [PlaceDatabase(rec, storage="float16") for rec in (unwhitened, whitened)]
    for db, base in zip(dbs, bases):
        PerturbedStream(base, np.random.default_rng(p.seed + 1), p.descriptor_noise, p.box_jitter).fill(db, n)

    def exhaustive(db: PlaceDatabase, qs: Sequence[ImageDescription]) -> Callable[[], object]:
        def one(q):
            with shortlist_of(db, 0):
                return db.query(q, k=5)
        return cycled(qs, one)

    (ms_u, _), (ms_w, _) = interleaved_median_ms([exhaustive(dbs[0], queries[0]), exhaustive(dbs[1], queries[1])],
                                                 p.query_warmup, p.query_repeats)
    return {"whitened_db_size": n, "whitened_landmark_dim": dbs[1].landmark_dim,
            "whitened_query_ms_exhaustive": ms_w, "whitened_query_ms_exhaustive_unwhitened": ms_u,
            "whitened_bytes_per_image": storage_bytes_per_image(dbs[1])["bytes_per_image"],
            "whitened_bytes_per_image_unwhitened": storage_bytes_per_image(dbs[0])["bytes_per_image"]}
