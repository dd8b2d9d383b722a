"""eval.bench.encoder: the optimised encoder against the plain fp32 port (no timing assertions)."""
from __future__ import annotations

import numpy as np
import pytest

from calc_core import CalcEncoder
from eval.bench import encoder


def test_encoder_benchmark_tiny():
    enc = CalcEncoder.untrained(0)
    rng = np.random.default_rng(0)
    per_image = [rng.integers(0, 256, (5, 120, 160), dtype=np.uint8) for _ in range(2)]
    r = encoder.bench_encoder(enc, per_image, (5, 8), warmup=0, repeats=1)
    assert r["encoder_batch"] == 5 and set(r["encoder_by_batch"]) == {5, 8}
    assert r["encoder_crops_per_s"] > 0 and r["encoder_speedup_vs_fp32"] > 0
    assert r["encoder_min_cosine"] >= 0.99


def test_plain_twin_is_the_same_network():
    enc = CalcEncoder.untrained(3, precision="fp32")
    x = np.random.default_rng(1).integers(0, 256, (3, 120, 160), dtype=np.uint8)
    np.testing.assert_allclose(encoder.plain_encode(encoder.plain_fp32_twin(enc), x), enc.encode_prepared(x),
                               atol=1e-4)


def test_min_cosine_counts_zero_rows_as_equal():
    a = np.array([[1.0, 0.0], [0.0, 0.0]], np.float32)
    assert encoder.min_cosine(a, a) == pytest.approx(1.0)
    assert encoder.min_cosine(a, np.array([[0.0, 1.0], [0.0, 0.0]], np.float32)) == pytest.approx(0.0)


def test_fresh_process_malloc_comparison_runs():
    r = encoder.bench_fresh_process_malloc(batch=2, repeats=1, rounds=1)
    assert r["fresh_process_encode_ms_retained"] > 0 and r["fresh_process_encode_ms_default"] > 0
    assert r["fresh_process_retain_speedup"] == pytest.approx(
        r["fresh_process_encode_ms_default"] / r["fresh_process_encode_ms_retained"])
