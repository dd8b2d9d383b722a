"""2. ``PlaceRecognizer.describe`` of one image: total and per stage."""
from __future__ import annotations

import statistics

import numpy as np

from landmarks import PlaceRecognizer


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
