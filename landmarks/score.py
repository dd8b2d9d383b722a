"""Step 5: scores — Sünderhauf et al. (RSS 2015) landmark similarity, and the holistic fallback.

For images a and b with n_a and n_b landmarks:

    S(a, b) = 1/sqrt(n_a n_b) * sum over mutual pairs (i, j) of (1 - d_ij * s_ij)

with d_ij = 1 - cos(x_i, y_j) and s_ij the shape penalty (match.shape_penalty). Each term lies in
[1 - 2e, 1]; with ReLU descriptors (cosine >= 0) in [1 - e, 1].

``landmark_scores`` scores one query against a whole padded database in a few array operations:
one similarity matmul over every stored landmark, then per-image maxima along the padded axis.
"""
from __future__ import annotations

import numpy as np
import torch

from .config import MatchConfig
from .match import cosine_similarity, mutual_nearest_neighbours, nearest_neighbours, shape_penalty


def normaliser(n_a: np.ndarray | int, n_b: np.ndarray | int, mode: str) -> np.ndarray:
    """The score's normalisation factor for n_a query and n_b database landmarks (0 where empty)."""
    n_a = np.asarray(n_a, np.float64)
    n_b = np.asarray(n_b, np.float64)
    if mode == "sqrt":
        denom = np.sqrt(n_a * n_b)
    elif mode == "query":
        denom = n_a * np.ones_like(n_b)
    elif mode == "none":
        denom = np.where((n_a > 0) & (n_b > 0), 1.0, 0.0)
    else:
        raise ValueError(f"unknown normalization {mode!r}; accepted: 'sqrt', 'query', 'none'")
    return np.where(denom > 0, 1.0 / np.where(denom > 0, denom, 1.0), 0.0)


def match_terms(sim: np.ndarray, wh_a: np.ndarray, wh_b: np.ndarray, cfg: MatchConfig):
    """The matched pairs (i, j) of one image pair and each pair's term 1 - d_ij * s_ij."""
    if cfg.cross_check:
        i, j = mutual_nearest_neighbours(sim)
    elif sim.shape[1]:
        i, j = np.arange(sim.shape[0]), nearest_neighbours(sim)[0]
    else:  # nothing on side b to match
        i = j = np.zeros(0, np.int64)
    d = 1.0 - sim[i, j].astype(np.float64)
    s = shape_penalty(wh_a[i], wh_b[j]).astype(np.float64) if cfg.shape_term else 1.0
    return i, j, 1.0 - d * s


def pair_score(desc_a: np.ndarray, wh_a: np.ndarray, desc_b: np.ndarray, wh_b: np.ndarray,
               cfg: MatchConfig) -> tuple[float, int]:
    """Reference (unvectorised) landmark score of two images and its number of matched pairs."""
    sim = cosine_similarity(desc_a, desc_b)
    _, _, terms = match_terms(sim, np.asarray(wh_a, np.float32), np.asarray(wh_b, np.float32), cfg)
    return float(terms.sum() * normaliser(len(desc_a), len(desc_b), cfg.normalization)), int(len(terms))


def landmark_scores(query_desc: np.ndarray, query_wh: np.ndarray, db_desc: np.ndarray,
                    db_wh: np.ndarray, db_counts: np.ndarray, cfg: MatchConfig, chunk: int = 64
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Scores of one query against B database images at once.

    query_desc (n, D), query_wh (n, 2); db_desc (B, P, D) padded to P landmarks per image
    (float16 or float32), db_wh (B, P, 2), db_counts (B,) how many of the P are real. Returns
    (B,) float64 scores and (B,) int matched-pair counts, equal to ``pair_score`` image by image.

    Similarities are computed in float32 whatever the storage: a float16 product rounds cosines
    to ~5e-4 steps, enough to flip mutual-nearest-neighbour choices (measured by eval.bench).
    float16 storage is widened block by block (``chunk`` images at a time) so the float32 copy
    never exists for the whole database at once.
    """
    B, P = db_desc.shape[:2]
    n = len(query_desc)
    if B == 0 or n == 0 or P == 0:
        return np.zeros(B), np.zeros(B, np.int64)
    with torch.inference_mode():
        q = torch.from_numpy(np.asarray(query_desc, np.float32))
        db = torch.from_numpy(np.ascontiguousarray(db_desc))
        sim = torch.empty((n, B, P), dtype=torch.float32)
        if db.dtype == torch.float32:
            torch.matmul(q, db.reshape(B * P, -1).T, out=sim.view(n, B * P))
        else:
            # one matmul per block of images, widened into a reused float32 buffer (a fresh
            # allocation per block costs 4x the copy itself in page faults)
            buf = torch.empty((min(chunk, B) * P, db.shape[-1]), dtype=torch.float32)
            for start in range(0, B, chunk):
                rows = min(chunk, B - start) * P
                buf[:rows].copy_(db[start:start + chunk].reshape(rows, -1))
                torch.matmul(q, buf[:rows].T, out=sim[:, start:start + chunk].reshape(n, rows))
        counts = torch.from_numpy(np.asarray(db_counts, np.int64))
        valid = torch.arange(P)[None, :] < counts[:, None]                         # (B, P)
        sim = sim.masked_fill(~valid[None], -torch.inf)
        best_sim, best_j = sim.max(dim=2)                                           # (n, B)
        matched = (counts > 0)[None, :].expand(n, B).clone()
        if cfg.cross_check:
            best_i = sim.argmax(dim=0)                                              # (B, P)
            back = torch.gather(best_i, 1, best_j.T).T                              # (n, B)
            matched &= back == torch.arange(n)[:, None]
        d = 1.0 - torch.where(matched, best_sim, torch.ones(())).double()
        if cfg.shape_term:
            wh_db = torch.from_numpy(np.asarray(db_wh, np.float32))                 # (B, P, 2)
            wh_j = torch.gather(wh_db, 1, best_j.T[:, :, None].expand(B, n, 2))     # (B, n, 2)
            wh_q = torch.from_numpy(np.asarray(query_wh, np.float32))[None]         # (1, n, 2)
            rel = (wh_q - wh_j).abs() / torch.maximum(torch.maximum(wh_q, wh_j), torch.tensor(1e-9))
            s = torch.exp(0.5 * rel.sum(-1)).T.double()                             # (n, B)
        else:
            s = 1.0
        terms = torch.where(matched, 1.0 - d * s, torch.zeros((), dtype=torch.float64))
        scores = terms.sum(dim=0).numpy() * normaliser(n, db_counts, cfg.normalization)
        return scores, matched.sum(dim=0).numpy().astype(np.int64)


def holistic_scores(query_holistic: np.ndarray, db_holistic: np.ndarray) -> np.ndarray:
    """Cosine similarity of one L2-normalised holistic descriptor to B database ones."""
    if len(db_holistic) == 0:
        return np.zeros(0)
    return (np.asarray(db_holistic, np.float32) @ np.asarray(query_holistic, np.float32)).astype(np.float64)
