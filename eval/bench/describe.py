"""2. ``PlaceRecognizer.describe`` of one image: total and per stage."""
from __future__ import annotations

import statistics
from dataclasses import replace

import numpy as np

from landmarks import PlaceRecognizer

from .timing import interleaved_median_ms


def bench_describe(recognizer: PlaceRecognizer, image: np.ndarray, warmup: int, runs: int) -> dict:
    """Median ms of ``runs`` descriptions of ``image`` after ``warmup`` ones, total and per stage."""
    for _ in range(warmup):
        recognizer.describe(image)
    timings = [recognizer.describe(image).timings_ms for _ in range(max(runs, 1))]
    stages = [k for k in timings[0] if k != "total"]
    return {"describe_ms_median": statistics.median(t["total"] for t in timings),
            "describe_ms_by_stage": {k: statistics.median(t[k] for t in timings) for k in stages},
            "describe_image_size": [int(image.shape[1]), int(image.shape[0])],
            "describe_n_landmarks": recognizer.config.proposals.n_landmarks, "describe_runs": len(timings)}


def bench_describe_fewer_landmarks(recognizer: PlaceRecognizer, image: np.ndarray, n_landmarks: int,
                                   warmup: int, runs: int) -> dict:
    """describe() of ``image`` with the recogniser's config and with ``n_landmarks`` boxes (the
    same encoders), called in turn: what the default's landmark count costs
    (configs/realtime.toml keeps 50)."""
    cfg = recognizer.config
    fewer = PlaceRecognizer(replace(cfg, proposals=replace(cfg.proposals, n_landmarks=n_landmarks)),
                            encoder=recognizer.encoder, holistic_encoder=recognizer.holistic_encoder)
    (ms_default, d_default), (ms_fewer, d_fewer) = interleaved_median_ms(
        [lambda: recognizer.describe(image), lambda: fewer.describe(image)], warmup, max(runs, 1))
    return {"describe_fewer_n_landmarks": n_landmarks, "describe_fewer_ms": ms_fewer,
            "describe_default_ms_beside_fewer": ms_default,
            "describe_default_over_fewer": ms_default / ms_fewer,
            "describe_fewer_boxes_found": int(d_fewer.n_landmarks), "describe_default_boxes_found": int(d_default.n_landmarks)}
