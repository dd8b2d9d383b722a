"""Precision-recall metrics for place recognition, as in the CALC paper.

Protocol: each query keeps its single best database match and that match's score. A query is
*correct* when the best match is a true match. Sweeping a threshold tau over the best-match scores,
a query is *accepted* when its score >= tau;

    precision = correct accepted / accepted
    recall    = correct accepted / queries that have at least one true match in the database

so the curve ends at recall@1 (the convention of Schubert et al.'s VPR tutorial). VPR-Bench divides
by the number of correct best matches instead, which inflates the AUC; we report ours.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PRCurve:
    precision: np.ndarray  # one point per distinct threshold, thresholds descending
    recall: np.ndarray
    thresholds: np.ndarray


def best_matches(scores: np.ndarray, ground_truth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Index and score of each query's best database match; (Q, D) -> (Q,), (Q,).

    Among equal best scores the first index wins; given the ground truth, a wrong match wins
    instead, so that a tie (a blank query scoring 0 everywhere) never counts in the method's
    favour, as in :func:`recall_at_k`. A query with no database entries (D == 0) gets index -1
    and score -inf.
    """
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim != 2:
        raise ValueError(f"scores must be a (queries, database) matrix, got shape {scores.shape}")
    if scores.shape[1] == 0:
        return np.full(scores.shape[0], -1), np.full(scores.shape[0], -np.inf)
    idx = np.argmax(scores, axis=1)
    best = scores[np.arange(scores.shape[0]), idx]
    if ground_truth is not None:
        wrong_tied = (scores == best[:, None]) & ~np.asarray(ground_truth, dtype=bool)
        idx = np.where(wrong_tied.any(axis=1), np.argmax(wrong_tied, axis=1), idx)
    return idx, best


def pr_curve(best_scores: np.ndarray, correct: np.ndarray, n_positive_queries: int) -> PRCurve:
    """Trace precision and recall over every distinct best-match score used as threshold.

    Ties are handled as the protocol says: all queries with score >= tau are accepted together.
    """
    s = np.asarray(best_scores, dtype=np.float64)
    c = np.asarray(correct, dtype=bool)
    if s.shape != c.shape or s.ndim != 1:
        raise ValueError("best_scores and correct must be 1-D arrays of the same length")
    if s.size == 0 or n_positive_queries <= 0:
        return PRCurve(np.zeros(0), np.zeros(0), np.zeros(0))
    order = np.argsort(-s, kind="stable")
    s, c = s[order], c[order]
    tp = np.cumsum(c)
    accepted = np.arange(1, s.size + 1)
    if np.isnan(s).any():
        raise ValueError("best_scores contain NaN")
    # the last index of each run of equal scores: the point where that threshold's queries all count
    # (compared, not differenced: -inf - -inf is NaN and would split a run of -inf)
    last_of_run = np.r_[np.nonzero(s[1:] != s[:-1])[0], s.size - 1]
    return PRCurve(precision=tp[last_of_run] / accepted[last_of_run],
                   recall=tp[last_of_run] / n_positive_queries,
                   thresholds=s[last_of_run])


def pr_auc(curve: PRCurve) -> float:
    """Area under the PR curve: trapezoids from recall 0 (at the first point's precision)."""
    if curve.recall.size == 0:
        return 0.0
    r = np.r_[0.0, curve.recall]
    p = np.r_[curve.precision[0], curve.precision]
    return float(np.sum(np.diff(r) * (p[1:] + p[:-1]) / 2.0))


def recall_at_full_precision(curve: PRCurve) -> tuple[float, float | None]:
    """(highest recall with precision exactly 1, the lowest threshold that achieves it) or (0, None)."""
    ok = curve.precision >= 1.0
    if not ok.any():
        return 0.0, None
    i = int(np.nonzero(ok)[0][np.argmax(curve.recall[ok])])
    if curve.recall[i] == 0:
        return 0.0, None
    return float(curve.recall[i]), float(curve.thresholds[i])


def matched_queries(ground_truth: np.ndarray, has_match: np.ndarray | None = None) -> np.ndarray:
    """Which queries have a true match: ``has_match`` when given (it may flag queries whose true
    matches are missing from ``ground_truth``'s columns, e.g. unreadable database images: they
    count as misses), else the rows of ``ground_truth`` with a true entry."""
    gt = np.asarray(ground_truth, dtype=bool)
    if has_match is None:
        return gt.any(axis=1)
    has_match = np.asarray(has_match, dtype=bool)
    if has_match.shape != gt.shape[:1]:
        raise ValueError(f"has_match {has_match.shape} must have one entry per query ({gt.shape[0]})")
    if (gt.any(axis=1) & ~has_match).any():
        raise ValueError("has_match must include every query with a true entry in the ground truth")
    return has_match


def correct_at_k(scores: np.ndarray, ground_truth: np.ndarray, k: int, has_match: np.ndarray | None = None) -> np.ndarray:
    """Per query with a true match (``has_match``: see :func:`matched_queries`), whether one of
    its top-k database entries is a true match.

    Ties count against the method: a true match's rank is the number of entries scoring above
    it plus the wrong ones scoring the same (one rule with :func:`best_matches`, so R@1 is where
    the PR curve ends)."""
    scores = np.asarray(scores, dtype=np.float64)
    gt = np.asarray(ground_truth, dtype=bool)
    if scores.shape != gt.shape:
        raise ValueError(f"scores {scores.shape} and ground truth {gt.shape} differ in shape")
    if np.isnan(scores).any():   # nothing compares above NaN: a NaN true match would rank first
        raise ValueError("scores contain NaN")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a whole number >= 1, got {k!r}")
    has_match = matched_queries(gt, has_match)
    # the best true match's score per query (-inf without one; also with no database entries at all)
    best_true = np.where(gt, scores, -np.inf).max(axis=1, keepdims=True, initial=-np.inf)
    rank = (scores > best_true).sum(axis=1) + ((scores == best_true) & ~gt).sum(axis=1)
    found = (rank < k) & gt.any(axis=1)      # a query whose true match is not among the columns: a miss
    return found[has_match]


def recall_at_k(scores: np.ndarray, ground_truth: np.ndarray, k: int, has_match: np.ndarray | None = None) -> float:
    """Fraction of queries with a true match whose top-k database entries contain one
    (:func:`correct_at_k`, whose tie rule it shares)."""
    found = correct_at_k(scores, ground_truth, k, has_match)
    return float(found.mean()) if found.size else 0.0


@dataclass(frozen=True)
class PairedRecall:
    """Two methods' R@1 on the same queries, query by query: the queries only one of them gets
    right decide whether the difference is more than chance."""

    only_this: int     # queries this method gets right and the other misses
    only_other: int    # the reverse
    p_value: float     # exact two-sided sign test (McNemar's) on those queries; 1.0 when there are none


def sign_test_p(wins: int, losses: int) -> float:
    """Two-sided exact binomial test of ``wins`` against ``losses`` at even odds (ties dropped)."""
    if min(wins, losses) < 0:
        raise ValueError(f"wins and losses are counts of queries, got {wins} and {losses}")
    n, k = wins + losses, min(wins, losses)
    if n == 0:
        return 1.0
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n)


def paired_recall(correct_this: np.ndarray, correct_other: np.ndarray) -> PairedRecall:
    """:class:`PairedRecall` from two methods' per-query correctness (:func:`correct_at_k`)."""
    a, b = np.asarray(correct_this, dtype=bool), np.asarray(correct_other, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"the two methods were judged on different queries ({a.size} and {b.size})")
    wins, losses = int((a & ~b).sum()), int((b & ~a).sum())
    return PairedRecall(wins, losses, sign_test_p(wins, losses))


@dataclass(frozen=True)
class RetrievalMetrics:
    auc: float
    recall_at_100p: float
    threshold_at_100p: float | None
    recall_at_1: float
    recall_at_5: float
    recall_at_10: float
    curve: PRCurve
    open_set: OpenSetMetrics | None = None   # only when some queries have no true match


@dataclass(frozen=True)
class OpenSetMetrics:
    """A relocaliser over queries with and without a true match, its threshold calibrated on the
    queries with one (the lowest with 100 % precision there, as ``calibrate_threshold`` does)."""

    n_unmatched: int               # queries whose place is not in the database
    threshold: float | None        # None: even the best-scoring matched query is wrong
    unmatched_accepted: int        # unmatched queries at or above the threshold: false relocalisations
    precision: float | None        # correct accepted / accepted, over all queries; None: nothing accepted
    recall: float                  # correct accepted / queries with a true match


def open_set_metrics(scores: np.ndarray, ground_truth: np.ndarray,
                     has_match: np.ndarray | None = None) -> OpenSetMetrics | None:
    """How a calibrated relocaliser treats queries without a true match; None when every query has
    one (``has_match``: see :func:`matched_queries`)."""
    scores = np.asarray(scores, dtype=np.float64)
    gt = np.asarray(ground_truth, dtype=bool)
    has_match = matched_queries(gt, has_match)
    n_unmatched = int((~has_match).sum())
    if n_unmatched == 0 or scores.shape[1] == 0:
        return None
    idx, best = best_matches(scores, gt)
    correct = gt[np.arange(len(idx)), idx]
    _, threshold = recall_at_full_precision(pr_curve(best[has_match], correct[has_match], int(has_match.sum())))
    if threshold is None:
        return OpenSetMetrics(n_unmatched, None, 0, None, 0.0)
    accepted = best >= threshold
    n_correct = int((accepted & correct).sum())
    return OpenSetMetrics(n_unmatched, threshold, int((accepted & ~has_match).sum()),
                          precision=n_correct / max(int(accepted.sum()), 1),
                          recall=n_correct / max(int(has_match.sum()), 1))


def evaluate_scores(scores: np.ndarray, ground_truth: np.ndarray,
                    has_match: np.ndarray | None = None) -> RetrievalMetrics:
    """All metrics from a (Q, D) score matrix (higher = more similar) and a boolean GT matrix;
    ``has_match`` (see :func:`matched_queries`) flags queries whose true match is not among the
    columns, which then count as misses."""
    scores = np.asarray(scores, dtype=np.float64)
    gt = np.asarray(ground_truth, dtype=bool)
    if scores.shape != gt.shape:
        raise ValueError(f"scores {scores.shape} and ground truth {gt.shape} differ in shape")
    if not np.isfinite(scores).all():
        raise ValueError("scores contain NaN or infinity")
    has_match = matched_queries(gt, has_match)
    n_pos = int(has_match.sum())
    if scores.shape[1] == 0:
        curve = PRCurve(np.zeros(0), np.zeros(0), np.zeros(0))
        return RetrievalMetrics(0.0, 0.0, None, 0.0, 0.0, 0.0, curve)
    idx, best = best_matches(scores, gt)
    correct = gt[np.arange(len(idx)), idx]
    curve = pr_curve(best, correct, n_pos)
    r100, t100 = recall_at_full_precision(curve)
    return RetrievalMetrics(auc=pr_auc(curve), recall_at_100p=r100, threshold_at_100p=t100,
                            recall_at_1=recall_at_k(scores, gt, 1, has_match),
                            recall_at_5=recall_at_k(scores, gt, 5, has_match),
                            recall_at_10=recall_at_k(scores, gt, 10, has_match), curve=curve,
                            open_set=open_set_metrics(scores, gt, has_match))


