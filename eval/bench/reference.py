"""7. Describe and the exhaustive 1k query timed beside the plain fp32 port.

The absolute targets (1,000 crops/s, describe <= 100 ms, 1k query <= 30 ms) assume a machine of
some speed, and a shared machine's speed drifts by 2x between phases of one run; so each figure
is given as raw ms and as its ratio to the port's time in the same rounds, and nothing is
rescaled to another machine."""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from landmarks import ImageDescription, PlaceDatabase, PlaceRecognizer

from .databases import shortlist_of
from .encoder import plain_encode, plain_fp32_twin
from .timing import cycled, interleaved_median_ms


def bench_at_reference_speed(port: Callable[[], object], port_crops: int, timed: dict[str, Callable[[], object]],
                             warmup: int, repeats: int) -> dict:
    """Each function of ``timed`` and the plain fp32 port encoding ``port_crops`` crops, called
    in turn round after round (the port first), so that each figure has the port's speed of the
    same minutes beside it: raw medians (``reference_ms``) and their ratios to the port's median
    (``ratio_to_port``), which drift less than raw times on a shared machine."""
    names = list(timed)
    results = interleaved_median_ms([port, *(timed[k] for k in names)], warmup, repeats)
    port_ms = results[0][0]
    port_cps = port_crops / port_ms * 1000
    ms = {k: results[i + 1][0] for i, k in enumerate(names)}
    return {"reference_port_crops_per_s": port_cps, "reference_port_crops": port_crops, "reference_rounds": repeats,
            "reference_ms": ms,
            "reference_port_ms": port_ms, "ratio_to_port": {k: v / port_ms for k, v in ms.items()}}


def reference_speed_section(recognizer: PlaceRecognizer, image: np.ndarray, port_batch: np.ndarray,
                            db: PlaceDatabase, db8: PlaceDatabase, queries: Sequence[ImageDescription],
                            warmup: int, rounds: int, log: Callable[[str], None] = lambda s: None) -> dict:
    """bench_at_reference_speed for describe(``image``) and the exhaustive query against ``db``
    (float16) and ``db8`` (int8; bench_queries passes its own two at 1,000 images), beside the
    plain port encoding ``port_batch`` (one image's crops). Empty with 0 ``rounds``."""
    if not rounds:
        return {}
    log("describe and the 1k query beside the plain port ...")
    plain = plain_fp32_twin(recognizer.encoder)
    timed = {"describe": lambda: recognizer.describe(image),
             "query_1k_exhaustive_float16": cycled(queries, lambda q: db.query(q, k=5)),
             "query_1k_exhaustive_int8": cycled(queries, lambda q: db8.query(q, k=5))}
    with shortlist_of(db, 0), shortlist_of(db8, 0):
        return bench_at_reference_speed(lambda: plain_encode(plain, port_batch), len(port_batch), timed,
                                        warmup, rounds)
