"""5. Memory: bytes stored per image, peak RSS, and what float16 storage costs in score and recall@1."""
from __future__ import annotations

import resource
from typing import Sequence

import numpy as np

from eval.metrics import recall_at_k
from landmarks import ImageDescription, PlaceDatabase, PlaceRecognizer
from landmarks.score import landmark_scores, pad_landmarks


def storage_bytes_per_image(db: PlaceDatabase) -> dict:
    """Bytes per stored image from the database's own arrays (filled rows, and as allocated)."""
    snap = db._snapshot()
    n = max(snap.n, 1)
    parts = {name: getattr(snap, name).nbytes / n for name in db._arrays}   # every array of its storage
    allocated = sum(db._arrays[name].nbytes for name in parts) / n
    return {"bytes_per_image": sum(parts.values()), "bytes_per_image_by_array": parts,
            "bytes_per_image_allocated": allocated, "bytes_db_images": snap.n,
            "bytes_db_padding": int(snap.landmarks.shape[1])}


def padded(descs: Sequence[ImageDescription], dtype) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B, P, D) descriptors, (B, P, 2) box sizes and (B,) counts, as the database stores them."""
    return pad_landmarks([d.landmarks for d in descs], [d.box_sizes for d in descs], dtype)


def bench_float16(recognizer: PlaceRecognizer, database: Sequence[ImageDescription],
                  queries: Sequence[ImageDescription]) -> dict:
    """Landmark scores with float16 storage (what the database keeps) vs float32 storage.

    The float16 path is landmark_scores as the database calls it (float16 storage widened to
    float32 block by block); scoring the float16-rounded descriptors given as float32 as well
    separates storage rounding from compute.
    """
    cfg = recognizer.config.matching
    lm32, wh, counts = padded(database, np.float32)
    lm16 = lm32.astype(np.float16)

    def score_all(lm: np.ndarray) -> np.ndarray:
        return np.stack([landmark_scores(q.landmarks, q.box_sizes, lm, wh, counts, cfg)[0] for q in queries])

    s32, s16, s16_in32 = score_all(lm32), score_all(lm16), score_all(lm16.astype(np.float32))
    gt = np.eye(len(queries), len(database), dtype=bool)
    r32, r16 = recall_at_k(s32, gt, 1), recall_at_k(s16, gt, 1)
    diff = np.abs(s32 - s16)
    return {"fp16_max_abs_score_diff": float(diff.max()),
            "fp16_scores_changed_fraction": float((diff > 1e-4).mean()),
            "fp16_storage_only_max_abs_score_diff": float(np.abs(s32 - s16_in32).max()),
            "fp16_storage_only_scores_changed_fraction": float((np.abs(s32 - s16_in32) > 1e-4).mean()),
            "fp16_score_range": [float(s32.min()), float(s32.max())],
            "recall_at_1_fp32_storage": r32, "recall_at_1_fp16_storage": r16,
            "recall_at_1_fp16_storage_fp32_compute": recall_at_k(s16_in32, gt, 1),
            "fp16_recall_at_1_diff": (r32 - r16) * 100, "fp16_n_pairs": len(queries)}


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB
