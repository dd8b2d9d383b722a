"""Wall-clock medians, with the functions compared called in turn so that machine drift hits them alike."""
from __future__ import annotations

import itertools
import statistics
import time
from typing import Callable, Sequence


def interleaved_median_ms(fns: Sequence[Callable[[], object]], warmup: int, repeats: int
                          ) -> list[tuple[float, object]]:
    """Per function: the median wall-clock ms of ``repeats`` calls after ``warmup`` calls, and
    its last result. The functions are called in turn, round after round, so a machine that
    speeds up or slows down during the measurement affects them alike."""
    for _ in range(warmup):
        for fn in fns:
            fn()
    times: list[list[float]] = [[] for _ in fns]
    outs: list[object] = [None] * len(fns)
    for _ in range(max(repeats, 1)):
        for k, fn in enumerate(fns):
            t = time.perf_counter()
            outs[k] = fn()
            times[k].append((time.perf_counter() - t) * 1000)
    return [(statistics.median(t), o) for t, o in zip(times, outs)]


def median_ms(fn: Callable[[], object], warmup: int, repeats: int) -> tuple[float, object]:
    """interleaved_median_ms of one function."""
    return interleaved_median_ms([fn], warmup, repeats)[0]


def cycled(items: Sequence, fn: Callable[[object], object]) -> Callable[[], object]:
    """A no-argument call of ``fn`` on the next of ``items``, round and round (timed queries vary)."""
    it = itertools.cycle(items)
    return lambda: fn(next(it))
