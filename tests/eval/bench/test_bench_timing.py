"""eval.bench.timing: compared functions are called in turn, round after round."""
from __future__ import annotations

from eval.bench.timing import cycled, interleaved_median_ms, median_ms


def test_interleaved_calls_alternate_and_keep_the_last_results():
    calls = []
    fns = [lambda: calls.append("a") or len(calls), lambda: calls.append("b") or len(calls)]
    out = interleaved_median_ms(fns, warmup=1, repeats=2)
    assert calls == ["a", "b"] * 3                         # warm-up round, then two timed rounds in turn
    assert [result for _, result in out] == [5, 6] and all(ms >= 0 for ms, _ in out)


def test_median_of_one_function_runs_at_least_once_and_cycled_goes_round():
    seen = []
    next_item = cycled([1, 2], seen.append)
    ms, _ = median_ms(next_item, warmup=0, repeats=0)
    next_item(), next_item()
    assert seen == [1, 2, 1] and ms >= 0
