"""Step 6: spatial verification — do an image pair's landmark matches agree on one placement?

A true pair of views of one place sees its landmarks in roughly the same arrangement: the boxes
of image b are those of image a shifted and scaled by one common amount (the camera moved and
zoomed), give or take parallax. Chance matches under condition change scatter instead.

Model: b ~ s * a + t, with one isotropic scale s and a shift t, in coordinates divided by each
image's diagonal (so images of different resolution compare). Every match (box i of a, box j of
b) proposes one model by itself: s from the ratio of the two box sizes, t from their centres.
All proposals are tried (a deterministic one-point RANSAC; a pair has at most a few dozen
matches), and the one whose consistent matches carry the largest total match weight wins. A match
is consistent with a model when the model places its box centre within ``position_tolerance``
(a fraction of the diagonal) of where it is, and its own size ratio differs from the model's by
less than a factor ``scale_tolerance``. No rotation: cameras of VPR data hardly roll, and a loose
translation tolerance absorbs the rest.

The verified score counts each consistent match's score term in full and each inconsistent one's
times ``inconsistent_weight`` (0.1 by default; 0: hard verification; 1: every match in full, the
scores of verification off, though the consistent ones are still counted as inliers). Between the
two, a true pair whose matches the one placement explains only in part (parallax, forward motion,
few landmarks kept across a condition change) keeps some credit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import MatchConfig, VerifyConfig
from .match import cosine_similarity
from .recognizer import ImageDescription
from .score import LandmarkMatches, match_terms


def normalised_geometry(boxes: np.ndarray, image_size) -> tuple[np.ndarray, np.ndarray]:
    """Box centres (..., m, 2) and log box sizes (..., m) in units of the image diagonal.

    boxes (..., m, 4) are x0, y0, x1, y1 in pixels; image_size (..., 2) is (width, height), one
    per leading index. The size of a box is the square root of its area (at least one pixel)."""
    boxes = np.asarray(boxes, np.float64)
    boxes = boxes.reshape(-1, 4) if boxes.ndim < 2 else boxes
    size = np.asarray(image_size, np.float64)
    diagonal = np.maximum(np.hypot(size[..., 0], size[..., 1]), 1.0)[..., None]     # (..., 1)
    x0, y0, x1, y1 = (boxes[..., k] for k in range(4))
    centres = np.stack([x0 + x1, y0 + y1], axis=-1) / (2 * diagonal[..., None])
    area = np.maximum((x1 - x0) * (y1 - y0), 1.0)
    return centres, 0.5 * np.log(area) - np.log(diagonal)


def scale_limit(cfg: VerifyConfig) -> float:
    """The largest |log size ratio| two matches may differ by: just below log(scale_tolerance).
    BING's box sides step by factors of 2, so size ratios of exactly 2 are common; the margin,
    far above float32 rounding, keeps them out whatever the precision of the arithmetic (a
    ratio below the tolerance is required; measured on the development sets, letting exact
    factor-2 ratios in was no better)."""
    return float(np.log(cfg.scale_tolerance)) - 1e-4


def position_limit(cfg: VerifyConfig) -> float:
    """The largest centre error allowed; the margin as in :func:`scale_limit` (boxes lie on a
    pixel grid, so errors of exactly the tolerance happen)."""
    return cfg.position_tolerance + 1e-5


def verification_factors(consistent: np.ndarray, cfg: VerifyConfig) -> np.ndarray:
    """The factor each match's score term gets in the verified score: 1 when consistent, else
    ``inconsistent_weight``; float64, the shape of ``consistent``."""
    return np.where(consistent, 1.0, cfg.inconsistent_weight)


def consistent_matches(boxes_a: np.ndarray, size_a, boxes_b: np.ndarray, size_b,
                       weights: np.ndarray, cfg: VerifyConfig) -> np.ndarray:
    """Which of m matches agree on the best shift-and-scale model; (m,) bool.

    boxes_a[k] of image a was matched to boxes_b[k] of image b with weight weights[k] (its
    score term). Ties between models go to the first proposing match. No match: an empty mask;
    no match with a positive weight (every term at or below its chance term, say): no model, so
    none is consistent.
    """
    weights = np.asarray(weights, np.float64).reshape(-1)
    if len(weights) == 0:
        return np.zeros(0, bool)
    centres_a, log_a = normalised_geometry(boxes_a, size_a)
    centres_b, log_b = normalised_geometry(boxes_b, size_b)
    if not len(centres_a) == len(centres_b) == len(weights):
        raise ValueError(f"matches disagree in number: {len(centres_a)} boxes of a, {len(centres_b)} "
                         f"boxes of b, {len(weights)} weights")
    log_scale = log_b - log_a                                      # each match's own scale (m,)
    scale = np.exp(log_scale)
    shift = centres_b - scale[:, None] * centres_a                 # each match's model (m, 2)
    # placed[h, k]: where model h puts match k's box centre of a
    placed = scale[:, None, None] * centres_a[None] + shift[:, None]
    near = np.linalg.norm(placed - centres_b[None], axis=2) <= position_limit(cfg)
    alike = np.abs(log_scale[None, :] - log_scale[:, None]) <= scale_limit(cfg)
    agree = near & alike                                           # (models, matches)
    support = agree.astype(np.float64) @ np.maximum(weights, 0.0)
    best = int(np.argmax(support))
    return agree[best] if support[best] > 0 else np.zeros(len(weights), bool)


def verified_scores(query_boxes: np.ndarray, query_size, db_boxes: np.ndarray, db_image_sizes: np.ndarray,
                    matches: LandmarkMatches, normalisers: np.ndarray, cfg: VerifyConfig, chunk: int = 128
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Landmark scores with each match weighted by :func:`verification_factors`, and the number of
    spatially consistent matches.

    One query against B images at once, equal to :func:`consistent_matches` image by image:
    db_boxes (B, P, 4) and db_image_sizes (B, 2) as stored, ``matches`` from
    ``score.landmark_matches``, normalisers (B,) the score's 1/sqrt(n_a n_b). Returns (B,) float64
    verified scores and (B,) int64 inlier counts. Images are taken ``chunk`` at a time, each
    chunk as (images, models, matches) arrays over the query's n landmarks.
    """
    n, B = matches.matched.shape
    scores, inliers = np.zeros(B), np.zeros(B, np.int64)
    if n == 0 or B == 0:
        return scores, inliers
    centres_a, log_a = normalised_geometry(query_boxes, query_size)             # (n, 2), (n,)
    tolerance2 = np.float32(position_limit(cfg)) ** 2
    log_tolerance = np.float32(scale_limit(cfg))
    for start in range(0, B, chunk):
        stop = min(start + chunk, B)
        matched = matches.matched[:, start:stop].T                             # (b, n)
        m = int(matched.sum(axis=1).max(initial=0))
        if m == 0:
            continue
        # each image's matched query landmarks first (ascending, so ties still go to the first
        # proposing match), cut to the most any image has: (b, m) instead of (b, n)
        order = np.argsort(~matched, axis=1, kind="stable")[:, :m]
        valid = np.take_along_axis(matched, order, axis=1)
        terms = np.take_along_axis(matches.terms[:, start:stop].T, order, axis=1)
        j = np.take_along_axis(matches.j[:, start:stop].T, order, axis=1)
        boxes = np.take_along_axis(np.asarray(db_boxes[start:stop]), j[:, :, None], axis=1)   # (b, m, 4)
        centres_b, log_b = normalised_geometry(boxes, db_image_sizes[start:stop])
        ca, cb = centres_a[order].astype(np.float32), centres_b.astype(np.float32)           # (b, m, 2)
        log_scale = (log_b - log_a[order]).astype(np.float32)                                # (b, m)
        # model h (from match h) places match k's centre at s_h ca_k + t_h, t_h = cb_h - s_h ca_h;
        # x and y apart, as (b, h, k) arrays
        scale = np.exp(log_scale)
        shift = cb - scale[..., None] * ca
        squared = np.zeros((stop - start, m, m), np.float32)
        for c in range(2):
            error = scale[:, :, None] * ca[:, None, :, c] + (shift[:, :, None, c] - cb[:, None, :, c])
            squared += error * error
        near = squared <= tolerance2
        alike = np.abs(log_scale[:, None, :] - log_scale[:, :, None]) <= log_tolerance
        agree = near & alike & valid[:, None, :]                                # (b, models, matches)
        support = np.einsum("bhk,bk->bh", agree.astype(np.float64), np.maximum(terms, 0.0))   # as the reference
        support[~valid] = -np.inf                                               # no model from padding
        rows, best = np.arange(stop - start), np.argmax(support, axis=1)
        # no match with a positive term supports a model: none is consistent (as the reference)
        keep = agree[rows, best] & valid & (support[rows, best] > 0)[:, None]
        weights = np.where(valid, verification_factors(keep, cfg), 0.0)
        scores[start:stop] = (terms * weights).sum(axis=1) * normalisers[start:stop]
        inliers[start:stop] = keep.sum(axis=1)
    return scores, inliers


@dataclass(frozen=True)
class PairMatches:
    """Two images' mutual landmark matches (query index i, stored index j, score term) and which
    of them are spatially consistent."""

    i: np.ndarray
    j: np.ndarray
    terms: np.ndarray
    consistent: np.ndarray   # bool, one per match

    def verified_term_sum(self, cfg: VerifyConfig) -> float:
        """The pair's verified score before normalisation: the terms weighted by :func:`verification_factors`."""
        return float((self.terms * verification_factors(self.consistent, cfg)).sum())


def verify_pair(desc_a: ImageDescription, desc_b: ImageDescription, match_cfg: MatchConfig,
                verify_cfg: VerifyConfig) -> PairMatches:
    """The reference path for one pair (``match`` and its pictures): match_terms, then
    consistent_matches."""
    i, j, terms = match_terms(cosine_similarity(desc_a.landmarks, desc_b.landmarks), desc_a.box_sizes,
                              desc_b.box_sizes, match_cfg)
    keep = consistent_matches(desc_a.boxes[i], desc_a.image_size, desc_b.boxes[j], desc_b.image_size, terms,
                              verify_cfg)
    return PairMatches(i, j, terms, keep)
