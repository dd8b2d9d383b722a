"""eval.bench.memory: bytes per stored image and what float16 storage changes."""
from __future__ import annotations

import numpy as np

from bench_descriptions import D, description
from eval.bench.databases import PerturbedStream
from eval.bench.memory import bench_float16, peak_rss_mb, storage_bytes_per_image
from landmarks import PlaceDatabase


def test_storage_bytes_per_image_counts_every_array(grid_recognizer):
    db = PlaceDatabase(grid_recognizer, storage="float16")
    PerturbedStream([description(s) for s in range(4)], np.random.default_rng(0)).fill(db, 5)
    mem = storage_bytes_per_image(db)
    pad = 12
    # float16 landmarks, float32 box sizes and boxes, an int32 count, the float32 holistic, the image size
    assert mem["bytes_per_image"] == pad * D * 2 + pad * 2 * 4 + pad * 4 * 4 + 4 + D * 4 + 2 * 4
    assert mem["bytes_per_image_allocated"] >= mem["bytes_per_image"]
    assert mem["bytes_db_images"] == 5 and mem["bytes_db_padding"] == pad
    assert sum(mem["bytes_per_image_by_array"].values()) == mem["bytes_per_image"]


def test_float16_storage_barely_moves_scores(grid_recognizer):
    queries = [description(s + 100) for s in range(2)]
    near = PerturbedStream(queries, np.random.default_rng(5), noise=0.002)
    truth = [near.next() for _ in queries]
    f = bench_float16(grid_recognizer, truth, queries)
    assert 0 <= f["fp16_max_abs_score_diff"] < 0.1 and f["fp16_n_pairs"] == 2
    assert f["recall_at_1_fp32_storage"] == 1.0     # near copies are found first
    assert f["fp16_recall_at_1_diff"] == (f["recall_at_1_fp32_storage"] - f["recall_at_1_fp16_storage"]) * 100
    assert peak_rss_mb() > 0
