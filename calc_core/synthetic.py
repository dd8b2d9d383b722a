"""The held-back synthetic retrieval check: each photo is a place; its query is the same photo
under a fresh random homography and a strong brightness/contrast/gamma change."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .warp import photometric_change, random_warp


@dataclass
class RetrievalSet:
    database: list[np.ndarray]  # uint8 gray photos
    queries: list[np.ndarray]
    ground_truth: np.ndarray    # (n_queries, n_database) bool


def make_synthetic_set(photos: list[np.ndarray], seed: int = 1234, photometric: float = 1.0,
                       noise_sigma: float = 0.02) -> RetrievalSet:
    rng = np.random.default_rng(seed)
    queries = [photometric_change(random_warp(p, rng), rng, photometric, noise_sigma) for p in photos]
    return RetrievalSet(list(photos), queries, np.eye(len(queries), len(photos), dtype=bool))


def score_matrix(describe: Callable[[list[np.ndarray]], np.ndarray], rs: RetrievalSet) -> np.ndarray:
    """Cosine similarity of every query to every database photo for L2-normalised descriptors."""
    q = describe(rs.queries)
    d = describe(rs.database)
    return q @ d.T
