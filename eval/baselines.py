"""Baseline whole-image place descriptors for the evaluation: raw pixels, HOG, bag of ORB words.

Each method is a small object with ``name``, ``describe(images) -> descriptors`` and
``score(query_descs, db_descs) -> (Q, D) float64`` similarities (higher = more similar).

* :class:`PixelsMethod` - SeqSLAM's single-image matcher: gray, 32x24 thumbnail (INTER_AREA),
  8x8 patch normalisation, score = minus the mean absolute difference (SAD).
* :class:`HogMethod` - the 3,648-D HOG of ``calc_core.hog_descriptor``, cosine similarity.
* :class:`BowMethod` - DBoW2-style bag of binary words over ORB with a vocabulary tree
  (:mod:`eval.vocabulary`), tf-idf weights and DBoW2's L1 score.

BoW scoring: for L1-normalised nonnegative vectors a, b the DBoW2 score
1 - 0.5 * ||a - b||_1 equals sum_i min(a_i, b_i) (since |a - b| = a + b - 2 min(a, b) and both sum
to 1). :func:`bow_l1_scores` evaluates that sum for all query/database pairs with an inverted-file
join on the sparse vectors: only words present in both images contribute, so the work is
proportional to the number of shared (query entry, database entry) pairs, done in vectorised
chunks, never with a dense (Q, D, n_words) array.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np
import scipy.sparse as sp
from scipy.spatial.distance import cdist

from calc_core import hog_descriptor
from calc_core.preprocess import to_gray
from calc_core.progress import progress

from .vocabulary import DEFAULT_NFEATURES, Vocabulary, default_vocabulary, make_orb, orb_descriptors

PIXELS_WIDTH, PIXELS_HEIGHT, PIXELS_PATCH = 32, 24, 8


def _check_images(images) -> list:
    if isinstance(images, np.ndarray):
        raise TypeError("describe() takes a list of images, not a single array")
    return list(images)


# ----------------------------------------------------------------------------- pixels (SeqSLAM)


def patch_normalize(gray: np.ndarray, patch: int = PIXELS_PATCH) -> np.ndarray:
    """Normalise each non-overlapping patch x patch block to zero mean and unit (population) std.

    A constant block (std 0) becomes all zeros. The image size must be a multiple of ``patch``.
    Returns float32 of the input's shape.
    """
    a = np.asarray(gray, dtype=np.float64)
    h, w = a.shape
    if h % patch or w % patch:
        raise ValueError(f"image {w}x{h} is not a whole number of {patch}x{patch} patches")
    blocks = a.reshape(h // patch, patch, w // patch, patch)
    mean = blocks.mean(axis=(1, 3), keepdims=True)
    std = blocks.std(axis=(1, 3), keepdims=True)
    out = np.divide(blocks - mean, std, out=np.zeros_like(blocks), where=std > 1e-12)
    return out.reshape(h, w).astype(np.float32)


class PixelsMethod:
    """SeqSLAM's image-difference matcher on patch-normalised 32x24 thumbnails."""

    name = "pixels"

    def __init__(self, width: int = PIXELS_WIDTH, height: int = PIXELS_HEIGHT, patch: int = PIXELS_PATCH):
        self.width, self.height, self.patch = width, height, patch
        self.cache_params = {"width": width, "height": height, "patch": patch}  # descriptor-cache key

    def describe_one(self, image: np.ndarray, name: str = "image") -> np.ndarray:
        gray = to_gray(image, name)
        small = cv2.resize(gray, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return patch_normalize(small, self.patch).reshape(-1)

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """(N, width*height) float32."""
        images = _check_images(images)
        out = np.zeros((len(images), self.width * self.height), np.float32)
        for i, im in enumerate(progress(images, f"describing ({self.name})")):
            out[i] = self.describe_one(im, f"image {i}")
        return out

    def score(self, query_descs: np.ndarray, db_descs: np.ndarray) -> np.ndarray:
        """Minus the mean absolute difference: (Q, D) float64, 0 for identical thumbnails."""
        q = np.asarray(query_descs, dtype=np.float64).reshape(len(query_descs), -1)
        d = np.asarray(db_descs, dtype=np.float64).reshape(len(db_descs), -1)
        if q.shape[0] == 0 or d.shape[0] == 0:
            return np.zeros((q.shape[0], d.shape[0]), np.float64)
        return -cdist(q, d, metric="cityblock") / q.shape[1]


# ----------------------------------------------------------------------------- HOG


def _l2_rows(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return np.divide(x, n, out=np.zeros_like(x), where=n > 0)


class HogMethod:
    """calc_core's 3,648-D HOG (same preprocessing as CALC), cosine similarity.

    ``name`` is "hog" either way (the method's name in eval.methods); ``cache_params`` tells the
    equalised and plain variants apart.
    """

    name = "hog"

    def __init__(self, equalize: bool = False):
        self.equalize = bool(equalize)
        self.cache_params = {"equalize": self.equalize}

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """(N, 3648) float32, L2-normalised (an all-zero HOG stays zero)."""
        images = _check_images(images)
        if not images:
            return np.zeros((0, 3648), np.float32)
        return np.stack([hog_descriptor(im, equalize=self.equalize, normalize=True)
                         for im in progress(images, f"describing ({self.name})")])

    def score(self, query_descs: np.ndarray, db_descs: np.ndarray) -> np.ndarray:
        """Cosine similarity (Q, D) float64 by one matrix product (rows re-normalised; zero rows -> 0)."""
        q = _l2_rows(np.asarray(query_descs, dtype=np.float64))
        d = _l2_rows(np.asarray(db_descs, dtype=np.float64))
        return q @ d.T


# ----------------------------------------------------------------------------- bag of words


def l1_score(v1: np.ndarray, v2: np.ndarray) -> float:
    """DBoW2's L1 score of two nonnegative vectors: 1 - 0.5 * ||v1/|v1|_1 - v2/|v2|_1||_1.

    Reference (dense, one pair) implementation; 0 when either vector is all zero.
    """
    a = np.asarray(v1, dtype=np.float64).ravel()
    b = np.asarray(v2, dtype=np.float64).ravel()
    sa, sb = np.abs(a).sum(), np.abs(b).sum()
    if sa == 0 or sb == 0:
        return 0.0
    return float(1.0 - 0.5 * np.abs(a / sa - b / sb).sum())


def _l1_rows(m: sp.csr_matrix) -> sp.csr_matrix:
    m = sp.csr_matrix(m, dtype=np.float64, copy=True)
    m.sum_duplicates()
    m.eliminate_zeros()
    if m.nnz and m.data.min() < 0:
        raise ValueError("bag-of-words vectors must be nonnegative")
    s = np.asarray(m.sum(axis=1)).ravel()
    inv = np.divide(1.0, s, out=np.zeros_like(s), where=s > 0)
    m.data *= np.repeat(inv, np.diff(m.indptr))
    return m


def bow_l1_scores(query, db, max_pairs: int = 4_000_000) -> np.ndarray:
    """DBoW2 L1 scores (Q, D) float64 in [0, 1] between the rows of two nonnegative matrices.

    Rows are L1-normalised here (an all-zero row scores 0 against everything), then
    score = sum_w min(q_w, d_w), computed by an inverted-file join over the sparse entries in
    vectorised chunks of at most ~``max_pairs`` (query entry, database entry) pairs.
    """
    q = _l1_rows(query)
    d = _l1_rows(db)
    if q.shape[1] != d.shape[1]:
        raise ValueError(f"vocabulary sizes differ: {q.shape[1]} vs {d.shape[1]}")
    nq, nd = q.shape[0], d.shape[0]
    out = np.zeros(nq * nd, np.float64)
    if q.nnz == 0 or d.nnz == 0:
        return out.reshape(nq, nd)
    dc = d.tocsc()
    dc.sort_indices()
    qrow = np.repeat(np.arange(nq, dtype=np.int64), np.diff(q.indptr))
    qword, qval = q.indices.astype(np.int64), q.data
    starts = dc.indptr[qword].astype(np.int64)
    lengths = dc.indptr[qword + 1].astype(np.int64) - starts
    keep = lengths > 0
    qrow, qval, starts, lengths = qrow[keep], qval[keep], starts[keep], lengths[keep]
    if lengths.size == 0:
        return out.reshape(nq, nd)
    # chunk the entries by where their run of pairs starts: each chunk has <= max_pairs + nd pairs
    chunk = (np.cumsum(lengths) - lengths) // max(int(max_pairs), 1)
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(chunk)) + 1, [lengths.size]])
    for a, b in zip(bounds[:-1], bounds[1:]):
        ln = lengths[a:b]
        tot = int(ln.sum())
        if tot == 0:
            continue
        offs = np.cumsum(ln) - ln  # start of each entry's run in the expanded arrays
        pos = np.repeat(starts[a:b] - offs, ln) + np.arange(tot)
        mins = np.minimum(np.repeat(qval[a:b], ln), dc.data[pos])
        flat = np.repeat(qrow[a:b] * nd, ln) + dc.indices[pos]
        out += np.bincount(flat, weights=mins, minlength=nq * nd)
    return np.clip(out.reshape(nq, nd), 0.0, 1.0)


class BowMethod:
    """DBoW2-style bag of ORB words: vocabulary-tree words, tf-idf, L1 score."""

    name = "bow"
    cacheable = False   # sparse vectors, cheap to recompute: the descriptor cache does not keep them

    def __init__(self, vocabulary: Vocabulary | None = None, nfeatures: int = DEFAULT_NFEATURES):
        """``vocabulary=None`` uses :func:`eval.vocabulary.default_vocabulary` (cached or trained once)."""
        self.vocabulary = default_vocabulary() if vocabulary is None else vocabulary
        self.nfeatures = int(nfeatures)
        self._orb = make_orb(self.nfeatures)
        self.cache_params = {"nfeatures": self.nfeatures, "vocabulary": self.vocabulary.fingerprint}

    @property
    def n_words(self) -> int:
        return self.vocabulary.n_words

    def bow_vector(self, descriptors: np.ndarray) -> np.ndarray:
        """Dense tf-idf vector (n_words,) of one image's ORB descriptors, L1-normalised (or all zero)."""
        v = np.zeros(self.n_words, np.float64)
        if len(descriptors):
            counts = np.bincount(self.vocabulary.transform(descriptors), minlength=self.n_words)
            v = counts / len(descriptors) * self.vocabulary.idf  # tf (n_wi / n_i) times idf
            s = v.sum()
            v = v / s if s > 0 else v
        return v

    def describe(self, images: Sequence[np.ndarray]) -> sp.csr_matrix:
        """Sparse (N, n_words) float64 rows: L1-normalised tf-idf; a featureless image gives a zero row."""
        images = _check_images(images)
        rows, cols, vals = [], [], []
        for i, im in enumerate(progress(images, f"describing ({self.name})")):
            v = self.bow_vector(orb_descriptors(im, self._orb, name=f"image {i}"))
            nz = np.flatnonzero(v)
            rows.append(np.full(nz.size, i, np.int64))
            cols.append(nz)
            vals.append(v[nz])
        cat = (lambda xs, dt: np.concatenate(xs) if xs else np.zeros(0, dt))
        return sp.csr_matrix((cat(vals, np.float64), (cat(rows, np.int64), cat(cols, np.int64))),
                             shape=(len(images), self.n_words))

    def score(self, query_descs, db_descs) -> np.ndarray:
        """DBoW2 L1 scores (Q, D) float64 in [0, 1] (see :func:`bow_l1_scores`)."""
        return bow_l1_scores(query_descs, db_descs)


__all__ = ["PixelsMethod", "HogMethod", "BowMethod", "patch_normalize", "l1_score", "bow_l1_scores"]
