"""Step 4: matching — small tensor-in/tensor-out functions over L2-normalised descriptors.

All functions take numpy arrays and never loop in Python over landmarks.
"""
from __future__ import annotations

import numpy as np


def cosine_similarity(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(na, D) x (nb, D) L2-normalised rows -> (na, nb) cosine similarities, float32."""
    a = np.asarray(a, np.float32)
    b = np.asarray(b, np.float32)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"descriptors must be (n, D) arrays of equal D, got {a.shape} and {b.shape}")
    return a @ b.T


def nearest_neighbours(sim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For a (na, nb) similarity matrix: best b for each a, and best a for each b (first on ties)."""
    sim = np.asarray(sim)
    if sim.shape[0] == 0 or sim.shape[1] == 0:
        return np.zeros(sim.shape[0], np.int64), np.zeros(sim.shape[1], np.int64)
    return sim.argmax(axis=1), sim.argmax(axis=0)


def mutual_nearest_neighbours(sim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) where j is i's best match and i is j's best match (ascending i)."""
    sim = np.asarray(sim)
    if sim.shape[0] == 0 or sim.shape[1] == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    ab, ba = nearest_neighbours(sim)
    i = np.arange(sim.shape[0])
    mutual = ba[ab] == i
    return i[mutual], ab[mutual]


def shape_penalty(wh_a: np.ndarray, wh_b: np.ndarray) -> np.ndarray:
    """Sünderhauf et al.'s shape term s = exp(0.5 * (|wa-wb|/max(wa,wb) + |ha-hb|/max(ha,hb))).

    Elementwise over broadcastable (..., 2) width/height arrays; 1 for equal boxes, at most e.
    It multiplies the cosine distance, so boxes of different size must look more alike to match.
    """
    wh_a = np.asarray(wh_a, np.float32)
    wh_b = np.asarray(wh_b, np.float32)
    rel = np.abs(wh_a - wh_b) / np.maximum(np.maximum(wh_a, wh_b), np.float32(1e-9))
    return np.exp(0.5 * rel.sum(axis=-1))
