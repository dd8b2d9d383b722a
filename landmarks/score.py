"""Step 5: scores — Sünderhauf et al. (RSS 2015) landmark similarity, and the holistic fallback.

For images a and b with n_a and n_b landmarks:

    S(a, b) = 1/sqrt(n_a n_b) * sum over mutual pairs (i, j) of (1 - d_ij * s_ij)

with d_ij = 1 - cos(x_i, y_j) and s_ij the shape penalty (match.shape_penalty). Each term lies in
[1 - 2e, 1]; with ReLU descriptors (cosine >= 0) in [1 - e, 1]. With ``match_baseline = "mean"``
(the default) a database query takes each term less the query landmark's mean term over the
other images it scores, not below 0 (:func:`chance_terms`); the pairwise reference (``pair_score``,
``match_terms``) scores a pair alone, so with the terms as they are (as a map of one image does).

``landmark_scores`` scores one query against a whole padded database in a few array operations
per block of images: one similarity matmul over the block's stored landmarks, then per-image
maxima along the padded axis.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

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
    # float32 cosines of identical descriptors can exceed 1 by a few ulps; a term must not
    d = 1.0 - np.clip(sim[i, j].astype(np.float64), -1.0, 1.0)
    s = shape_penalty(wh_a[i], wh_b[j]).astype(np.float64) if cfg.shape_term else 1.0
    return i, j, 1.0 - d * s


def pair_score(desc_a: np.ndarray, wh_a: np.ndarray, desc_b: np.ndarray, wh_b: np.ndarray,
               cfg: MatchConfig) -> tuple[float, int]:
    """Reference (unvectorised) landmark score of two images and its number of matched pairs, with
    the match terms as they are (``match_baseline`` needs the other images of a query)."""
    sim = cosine_similarity(desc_a, desc_b)
    _, _, terms = match_terms(sim, np.asarray(wh_a, np.float32), np.asarray(wh_b, np.float32), cfg)
    return float(terms.sum() * normaliser(len(desc_a), len(desc_b), cfg.normalization)), int(len(terms))


@dataclass(frozen=True)
class Quantized:
    """8-bit descriptors: x ~ scale * u with codes u in 0..255, stored as the int8 ``codes`` = u - 128
    (torch's integer matmul takes int8 only), plus each descriptor's scale and code sum."""

    codes: np.ndarray      # (..., D) int8
    scale: np.ndarray      # (...) float32; 0 for an all-zero descriptor
    code_sum: np.ndarray   # (...) int32, sum of u

    def __getitem__(self, index) -> "Quantized":
        return Quantized(self.codes[index], self.scale[index], self.code_sum[index])

    def dequantize(self) -> np.ndarray:
        return (self.codes.astype(np.float32) + 128) * self.scale[..., None]


def code_sums(codes: np.ndarray, rows_per_step: int = 256) -> np.ndarray:
    """sum of u = codes + 128 over the last axis, int32, a few rows at a time (no int32 copy of all)."""
    flat = codes.reshape(-1, codes.shape[-1])
    out = np.empty(len(flat), np.int32)
    for start in range(0, len(flat), rows_per_step):
        out[start:start + rows_per_step] = flat[start:start + rows_per_step].sum(axis=-1, dtype=np.int32)
    return (out + 128 * codes.shape[-1]).reshape(codes.shape[:-1])


def quantize_8bit(x: np.ndarray) -> Quantized:
    """Quantise non-negative descriptors (CALC's are ReLU outputs) to 8 bits each, scale max/255.

    The product of two such descriptors is recovered exactly in integers from the int8 codes:
    sum(u v) = sum((u - 128)(v - 128)) + 128 (sum u + sum v) - 128^2 D.
    """
    x = np.asarray(x, np.float32)
    if x.size and x.min() < 0:
        raise ValueError("8-bit landmark storage needs non-negative descriptors (CALC's are ReLU outputs)")
    scale = x.max(axis=-1, initial=0.0) / np.float32(255)
    u = np.clip(np.rint(x / np.where(scale > 0, scale, 1)[..., None]), 0, 255)
    codes = (u - 128).astype(np.int8)
    return Quantized(codes, scale.astype(np.float32), code_sums(codes))


def first_index_of_max(x: torch.Tensor, x_max: torch.Tensor, dim: int, scratch: torch.Tensor | None = None
                       ) -> torch.Tensor:
    """argmax of ``x`` along ``dim`` (the first index on ties) given its max ``x_max`` (keepdim).

    PyTorch's CPU argmax along an outer axis is unvectorised (~40x slower here than ``amax``), and
    so are its comparisons (a bool result costs ~7x an arithmetic op). So the maxima are found
    with arithmetic only: d = x - x_max is <= 0 and exactly 0 at the maxima (IEEE subtraction of
    unequal floats is never 0 while subnormals are kept, PyTorch's default); d * big^2 is then 0
    there and at most -2^105 elsewhere (big = 2^127 for float32, the smallest gap being 2^-149;
    2^1023 and 2^-1074 for float64), so amax of (size - index) + d * big^2 is the weight of the
    first maximum. inf - inf counts as a tie (an infinite maximum). x must not hold NaN (the
    database never stores any, and queries are checked). ``scratch`` (x's shape and dtype)
    saves an allocation.
    """
    if x.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"first_index_of_max takes float32 or float64, got {x.dtype}")
    size = x.shape[dim]
    shape = [1] * x.ndim
    shape[dim] = size
    weight = torch.arange(size, 0, -1, dtype=x.dtype).view(shape)            # size, ..., 1
    if scratch is not None and (scratch.shape != x.shape or scratch.dtype != x.dtype):
        raise ValueError(f"scratch must match x: {tuple(scratch.shape)} {scratch.dtype} vs {tuple(x.shape)} {x.dtype}")
    d = torch.sub(x, x_max, out=scratch) if scratch is not None else x - x_max
    d.nan_to_num_(nan=0.0, posinf=torch.inf, neginf=-torch.inf)   # inf - inf: an infinite maximum
    big = 2.0 ** (math.frexp(torch.finfo(x.dtype).max)[1] - 1)   # 2^127 for float32: big^2 overflows
    d.mul_(big)
    first = torch.add(weight, d, alpha=big, out=d).amax(dim=dim)
    return (size - first).to(torch.int64)


class BlockSimilarity:
    """Cosines of the query landmarks with database images [start, stop), as (n, b, P) float32.

    float32 storage: one matmul. float16: the block widened into a reused float32 buffer, then
    a float32 matmul (exact: a float16 product would round cosines to ~5e-4 steps, enough to flip
    mutual-nearest-neighbour choices). 8-bit (``Quantized``): the query is quantised too and the
    integer product is exact, so the only error is the quantisation's (eval.bench reports what it
    changes); it reads half the bytes of float16 and runs on int8 units.
    """

    def __init__(self, query_desc: np.ndarray, db_desc: np.ndarray | Quantized, chunk: int):
        self.quantized = isinstance(db_desc, Quantized)
        codes = db_desc.codes if self.quantized else np.asarray(db_desc)
        if not self.quantized and not np.issubdtype(codes.dtype, np.floating):
            raise TypeError(f"database descriptors must be floating point or Quantized, got {codes.dtype}")
        self.db = torch.from_numpy(np.ascontiguousarray(codes))
        self.B, self.P, dim = codes.shape
        n = len(query_desc)
        if self.quantized:
            q = quantize_8bit(query_desc)
            self.q = torch.from_numpy(q.codes)
            self.q_scale = torch.from_numpy(q.scale)[:, None]
            # the integer terms that turn sum((u-128)(v-128)) into sum(u v), per query / database row
            self.q_offset = torch.from_numpy(128 * q.code_sum.astype(np.int32) - 128 * 128 * dim)[:, None]
            self.db_offset = torch.from_numpy(128 * np.ascontiguousarray(db_desc.code_sum, np.int32)).reshape(-1)
            self.db_scale = torch.from_numpy(np.ascontiguousarray(db_desc.scale, np.float32)).reshape(-1)
        else:
            self.q = torch.from_numpy(np.ascontiguousarray(query_desc, np.float32))
        # reused buffers: a fresh allocation per block costs more in page faults than the copy
        rows = min(chunk, self.B) * self.P
        self.out = torch.empty((n, rows), dtype=torch.float32)
        self.widen = not self.quantized and self.db.dtype != torch.float32   # float16 (or float64) storage
        self.wide = torch.empty((rows, dim), dtype=torch.float32) if self.widen else None

    def __call__(self, start: int, stop: int) -> torch.Tensor:
        rows = (stop - start) * self.P
        block = self.db[start:stop].reshape(rows, -1)
        out = self.out[:, :rows]
        if self.quantized:
            uv = torch._int_mm(self.q, block.T)                 # int32, exact
            uv += self.q_offset
            uv += self.db_offset[start * self.P:stop * self.P]
            torch.mul(uv, self.q_scale, out=out)
            out.mul_(self.db_scale[start * self.P:stop * self.P])
        elif self.widen:
            self.wide[:rows].copy_(block)
            torch.matmul(self.q, self.wide[:rows].T, out=out)
        else:
            torch.matmul(self.q, block.T, out=out)
        return out.view(len(self.q), stop - start, self.P)


def pad_landmarks(descriptors, sizes, dtype=np.float32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The padded layout :func:`landmark_scores` takes, from per-image (n_i, D) descriptors and
    (n_i, 2) box sizes: (B, P, D) descriptors, (B, P, 2) sizes and (B,) counts, P = max n_i (>= 1)."""
    counts = np.array([len(d) for d in descriptors], np.int64)
    pad = max(int(counts.max(initial=0)), 1)
    lm = np.zeros((len(descriptors), pad, descriptors[0].shape[1]), dtype)
    wh = np.zeros((len(descriptors), pad, 2), np.float32)
    for i, (d, s) in enumerate(zip(descriptors, sizes)):
        lm[i, :len(d)], wh[i, :len(s)] = d, s
    return lm, wh, counts


@dataclass(frozen=True)
class LandmarkMatches:
    """The matched landmark pairs of one query with B database images, as dense (n, B) arrays."""

    matched: np.ndarray   # (n, B) bool: query landmark i has a (mutual) match in image b
    j: np.ndarray         # (n, B) int64: which landmark of image b (meaningful where matched)
    terms: np.ndarray     # (n, B) float64: the pair's score term 1 - d * s, less its chance term with
                          # match_baseline "mean" (0 where unmatched)

    def pairs(self, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Image b's matches: query indices i, database indices j, terms; ascending i."""
        i = np.flatnonzero(self.matched[:, b])
        return i, self.j[i, b], self.terms[i, b]


def landmark_matches(query_desc: np.ndarray, query_wh: np.ndarray, db_desc: np.ndarray | Quantized,
                     db_wh: np.ndarray, db_counts: np.ndarray, cfg: MatchConfig, chunk: int = 64
                     ) -> LandmarkMatches:
    """The matched pairs and their terms of one query against B database images at once.

    query_desc (n, D), query_wh (n, 2); db_desc (B, P, D) padded to P landmarks per image
    (float32, float16, or 8-bit ``Quantized``), db_wh (B, P, 2), db_counts (B,) how
    many of the P are real. Equal to ``match_terms`` image by image for float storage with
    ``match_baseline = "none"``; with "mean", each term less :func:`chance_terms`, not below 0.

    Blocks of ``chunk`` images are scored in turn, each reduced (best database landmark per
    query landmark, best query landmark per database landmark) while it is in cache.
    """
    n = len(query_desc)
    if n and not np.isfinite(query_desc).all():
        raise ValueError("query landmark descriptors contain NaN or infinity")
    with torch.inference_mode():
        similarity = BlockSimilarity(query_desc, db_desc, chunk)
        B, P = similarity.B, similarity.P
        if B == 0 or n == 0 or P == 0:
            return LandmarkMatches(np.zeros((n, B), bool), np.zeros((n, B), np.int64), np.zeros((n, B)))
        counts = torch.from_numpy(np.asarray(db_counts, np.int64))
        valid = torch.arange(P)[None, :] < counts[:, None]                         # (B, P)
        padded = (counts < P).numpy()
        # padding slots must never be anyone's match: -inf is added there (one broadcast add per
        # block; padding must be finite, as the database's zero rows are), and first_index_of_max
        # takes an all -inf column as a tie
        padding = torch.zeros((B, P), dtype=torch.float32).masked_fill_(~valid, -torch.inf)
        best_sim = torch.empty((n, B), dtype=torch.float32)
        best_j = torch.empty((n, B), dtype=torch.int64)
        best_i = torch.empty((B, P), dtype=torch.int64)
        scratch = torch.empty((n, min(chunk, B), P), dtype=torch.float32) if cfg.cross_check else None
        for start in range(0, B, chunk):
            stop = min(start + chunk, B)
            sim = similarity(start, stop)                                          # (n, b, P)
            if padded[start:stop].any():
                sim.add_(padding[start:stop])
            # along the contiguous axis torch's max (first index on ties) is the fast one
            best_sim[:, start:stop], best_j[:, start:stop] = sim.max(dim=2)
            if cfg.cross_check:
                best_i[start:stop] = first_index_of_max(sim, sim.amax(dim=0, keepdim=True), dim=0,
                                                        scratch=scratch[:, :stop - start])
        matched = (counts > 0)[None, :].expand(n, B).clone()
        if cfg.cross_check:
            back = torch.gather(best_i, 1, best_j.T).T                              # (n, B)
            matched &= back == torch.arange(n)[:, None]
        # each query landmark's distance to its nearest neighbour in every image (an image of
        # padding only has -inf there, clamped finite and never matched); float32 cosines of
        # identical descriptors can exceed 1 by a few ulps, and a term must not
        d = 1.0 - best_sim.double().clamp_(-1.0, 1.0)
        if cfg.shape_term:
            wh_db = torch.from_numpy(np.asarray(db_wh, np.float32))                 # (B, P, 2)
            wh_j = torch.gather(wh_db, 1, best_j.T[:, :, None].expand(B, n, 2))     # (B, n, 2)
            wh_q = torch.from_numpy(np.asarray(query_wh, np.float32))[None]         # (1, n, 2)
            rel = (wh_q - wh_j).abs() / torch.maximum(torch.maximum(wh_q, wh_j), torch.tensor(1e-9))
            s = torch.exp(0.5 * rel.sum(-1)).T.double()                             # (n, B)
        else:
            s = 1.0
        terms = 1.0 - d * s                          # (n, B): the nearest neighbour's term, matched or not
        has_landmarks = counts > 0
        if cfg.match_baseline == "mean" and int(has_landmarks.sum()) > 1:   # one image: nothing to compare with
            terms = (terms - chance_terms(terms, has_landmarks)).clamp_(min=0.0)
        terms = torch.where(matched, terms, torch.zeros((), dtype=torch.float64))
        return LandmarkMatches(matched.numpy(), best_j.numpy(), terms.numpy())


def chance_terms(nearest: torch.Tensor, has_landmarks: torch.Tensor) -> torch.Tensor:
    """What each query landmark scores by chance beside image b: its mean score term with its
    nearest neighbour in the *other* images that have landmarks (nearest (n, B) float64, each
    query landmark's term with its nearest neighbour in each image; has_landmarks (B,); (n, B)
    float64). Leaving b out only rescales a matched term's excess
    by B/(B-1) (its term is its nearest-neighbour term), so rankings are those of the mean over
    all B; it matters for a map of one image, which keeps its terms as they are, unclipped
    (``landmark_matches``). Images with a few landmarks, fewer than ``min_landmarks``, count here
    though the fallback scores them."""
    nearest = torch.where(has_landmarks[None, :], nearest, torch.zeros((), dtype=torch.float64))
    others = int(has_landmarks.sum()) - has_landmarks.double()                  # (B,) other images
    mean = (nearest.sum(dim=1, keepdim=True) - nearest) / others.clamp(min=1.0)
    return torch.where(others > 0, mean, torch.zeros((), dtype=torch.float64))


def landmark_scores(query_desc: np.ndarray, query_wh: np.ndarray, db_desc: np.ndarray | Quantized,
                    db_wh: np.ndarray, db_counts: np.ndarray, cfg: MatchConfig, chunk: int = 64
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Scores of one query against B database images at once (arguments as ``landmark_matches``).

    Returns (B,) float64 scores and (B,) int matched-pair counts, equal to ``pair_score`` image by
    image for float storage with ``match_baseline = "none"``.
    """
    m = landmark_matches(query_desc, query_wh, db_desc, db_wh, db_counts, cfg, chunk)
    scores = m.terms.sum(axis=0) * normaliser(len(query_desc), db_counts, cfg.normalization)
    return scores, m.matched.sum(axis=0).astype(np.int64)


def holistic_scores(query_holistic: np.ndarray, db_holistic: np.ndarray) -> np.ndarray:
    """Cosine similarity of one L2-normalised holistic descriptor to B database ones."""
    if len(db_holistic) == 0:
        return np.zeros(0)
    # in torch, not numpy: numpy's BLAS keeps its own threads spinning for a while after a call,
    # which took the cores from torch's threads in the landmark scoring that follows (2-3x slower)
    with torch.inference_mode():
        db = torch.from_numpy(np.ascontiguousarray(db_holistic, np.float32))
        cos = db @ torch.from_numpy(np.ascontiguousarray(query_holistic, np.float32))
        return cos.double().clamp_(-1.0, 1.0).numpy()   # float32 rounding can pass 1 by a few ulps
