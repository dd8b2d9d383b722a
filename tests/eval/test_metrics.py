"""Precision-recall metrics against hand-computed examples, including queries without a true match."""
import numpy as np
import pytest

from eval.metrics import evaluate_scores, open_set_metrics

# 4 queries x 3 database images. q0 -> d0 right (0.9); q1's true d1 loses to d2 (0.5, wrong);
# q2 -> d2 right (0.7); q3 has no true match and scores 0.8 at its best.
SCORES = np.array([[0.9, 0.1, 0.2],
                   [0.1, 0.3, 0.5],
                   [0.0, 0.2, 0.7],
                   [0.8, 0.1, 0.0]])
GT = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]], bool)


def test_curve_counts_unmatched_queries_as_wrong_acceptances():
    m = evaluate_scores(SCORES, GT)
    # thresholds 0.9, 0.8, 0.7, 0.5 accept q0; +q3 (wrong); +q2; +q1 (wrong): recall over 3 matched queries
    np.testing.assert_allclose(m.curve.precision, [1, 1 / 2, 2 / 3, 2 / 4])
    np.testing.assert_allclose(m.curve.recall, [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    assert m.recall_at_1 == pytest.approx(2 / 3)
    assert (m.recall_at_100p, m.threshold_at_100p) == (pytest.approx(1 / 3), 0.9)


def test_open_set_threshold_is_calibrated_on_the_matched_queries_by_hand():
    o = open_set_metrics(SCORES, GT)
    # matched only: 0.9 right, 0.7 right, 0.5 wrong -> the lowest 100 %-precision threshold is 0.7;
    # over all queries it accepts q0, q3 (no match: a false relocalisation) and q2
    assert (o.n_unmatched, o.threshold, o.unmatched_accepted) == (1, 0.7, 1)
    assert (o.precision, o.recall) == (pytest.approx(2 / 3), pytest.approx(2 / 3))
    assert evaluate_scores(SCORES, GT).open_set == o


def test_open_set_rejecting_every_unmatched_query():
    scores = SCORES.copy()
    scores[3] = [0.6, 0.1, 0.0]          # below the calibrated 0.7
    o = open_set_metrics(scores, GT)
    assert (o.unmatched_accepted, o.precision, o.recall) == (0, 1.0, pytest.approx(2 / 3))


def test_open_set_without_a_threshold_and_without_unmatched_queries():
    scores = SCORES.copy()
    scores[0] = [0.1, 0.95, 0.0]         # the top matched query is now wrong: no 100 % threshold
    o = open_set_metrics(scores, GT)
    assert o.threshold is None and (o.unmatched_accepted, o.precision, o.recall) == (0, None, 0.0)   # not 0: undefined
    assert open_set_metrics(SCORES[:3], GT[:3]) is None and evaluate_scores(SCORES[:3], GT[:3]).open_set is None
