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
(a fraction of the diagonal) of where it is, and its own size ratio is within a factor
``scale_tolerance`` of the model's. No rotation: cameras of VPR data hardly roll, and a loose
translation tolerance absorbs the rest.
"""
from __future__ import annotations

import numpy as np

from .config import VerifyConfig
from .score import LandmarkMatches


def normalised_geometry(boxes: np.ndarray, image_size) -> tuple[np.ndarray, np.ndarray]:
    """Box centres (m, 2) and log box sizes (m,) in units of the image diagonal.

    boxes (m, 4) are x0, y0, x1, y1 in pixels; image_size is (width, height). The size of a box
    is the square root of its area (at least one pixel)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    width, height = (float(v) for v in image_size)
    diagonal = max(np.hypot(width, height), 1.0)
    centres = np.stack([boxes[:, 0] + boxes[:, 2], boxes[:, 1] + boxes[:, 3]], axis=1) / (2 * diagonal)
    area = np.maximum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), 1.0)
    return centres, 0.5 * np.log(area) - np.log(diagonal)


def consistent_matches(boxes_a: np.ndarray, size_a, boxes_b: np.ndarray, size_b,
                       weights: np.ndarray, cfg: VerifyConfig) -> np.ndarray:
    """Which of m matches agree on the best shift-and-scale model; (m,) bool.

    boxes_a[k] of image a was matched to boxes_b[k] of image b with weight weights[k] (its
    score term). Ties between models go to the first proposing match. No match: an empty mask.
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
    near = np.linalg.norm(placed - centres_b[None], axis=2) <= cfg.position_tolerance
    alike = np.abs(log_scale[None, :] - log_scale[:, None]) <= np.log(cfg.scale_tolerance)
    agree = near & alike                                           # (models, matches)
    support = agree.astype(np.float64) @ np.maximum(weights, 0.0)
    return agree[int(np.argmax(support))]


def verified_scores(query_boxes: np.ndarray, query_size, db_boxes: np.ndarray, db_image_sizes: np.ndarray,
                    matches: LandmarkMatches, normalisers: np.ndarray, cfg: VerifyConfig
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Landmark scores counting only the spatially consistent matches, and their number.

    One query against B images: db_boxes (B, P, 4) and db_image_sizes (B, 2) as stored,
    ``matches`` from ``score.landmark_matches``, normalisers (B,) the score's 1/sqrt(n_a n_b).
    Returns (B,) float64 verified scores and (B,) int64 inlier counts.
    """
    B = len(normalisers)
    scores, inliers = np.zeros(B), np.zeros(B, np.int64)
    for b in range(B):
        i, j, terms = matches.pairs(b)
        if len(i) == 0:
            continue
        keep = consistent_matches(query_boxes[i], query_size, db_boxes[b][j], db_image_sizes[b], terms, cfg)
        scores[b] = terms[keep].sum() * normalisers[b]
        inliers[b] = int(keep.sum())
    return scores, inliers
