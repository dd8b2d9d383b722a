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


def test_a_tie_never_counts_for_the_method():
    """A blank query scores the same everywhere: its best match is wrong, for R@k and the PR curve alike."""
    blank = evaluate_scores(np.zeros((1, 4)), np.array([[1, 0, 0, 0]], bool))
    assert blank.recall_at_1 == 0 and blank.recall_at_100p == 0 and blank.auc == 0
    assert blank.recall_at_5 == 1            # 4 entries: any top 4 holds the true one
    # the true match ties a wrong one at the top: rank 2, so R@1 0 and R@100P 0 (R@100P <= R@1)
    tied = evaluate_scores(np.array([[0.0, 0.0, 1.0, 1.0]]), np.array([[0, 0, 1, 0]], bool))
    assert (tied.recall_at_1, tied.recall_at_100p, tied.recall_at_5) == (0.0, 0.0, 1.0)
    # ties below the true match do not matter; two true matches tied at the top count as right
    assert evaluate_scores(np.array([[1.0, 0.5, 0.5]]), np.array([[1, 0, 0]], bool)).recall_at_1 == 1
    assert evaluate_scores(np.array([[1.0, 1.0, 0.0]]), np.array([[1, 1, 0]], bool)).recall_at_100p == 1


def test_recall_at_k_counts_wrong_entries_tied_with_the_true_one():
    from eval.metrics import recall_at_k
    scores = np.array([[0.9, 0.5, 0.5, 0.5, 0.1]])
    gt = np.array([[0, 0, 0, 1, 0]], bool)      # the true one ties two wrong ones: rank 1 + 2 = 3
    assert [recall_at_k(scores, gt, k) for k in (1, 3, 4)] == [0.0, 0.0, 1.0]


def test_pr_curve_keeps_a_run_of_minus_infinity_together_and_refuses_nan():
    from eval.metrics import pr_curve
    curve = pr_curve(np.array([1.0, -np.inf, -np.inf]), np.array([True, True, False]), 3)
    np.testing.assert_allclose(curve.precision, [1, 2 / 3])       # -inf accepts both at once
    np.testing.assert_allclose(curve.recall, [1 / 3, 2 / 3])
    with pytest.raises(ValueError, match="NaN"):
        pr_curve(np.array([1.0, np.nan]), np.array([True, False]), 2)


def test_a_query_whose_true_match_is_missing_counts_as_a_miss_not_as_unmatched():
    """q1's true database image (say unreadable) is not among the columns: has_match keeps q1
    among the matched queries, so every recall is over 3 queries and the open set holds q3 alone."""
    keep = [0, 2]                                    # d1 dropped
    scores, gt = SCORES[:, keep], GT[:, keep]
    has_match = np.array([1, 1, 1, 0], bool)
    m = evaluate_scores(scores, gt, has_match)
    # best: q0 0.9 right, q1 0.5 wrong, q2 0.7 right, q3 0.8 wrong (no match)
    assert m.recall_at_1 == pytest.approx(2 / 3) and m.recall_at_5 == pytest.approx(2 / 3)   # 2 columns: still a miss
    np.testing.assert_allclose(m.curve.recall, [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    assert (m.open_set.n_unmatched, m.open_set.threshold, m.open_set.unmatched_accepted) == (1, 0.7, 1)
    # without has_match q1 would look unmatched: recall over 2 queries, 2 unmatched
    plain = evaluate_scores(scores, gt)
    assert plain.recall_at_1 == 1.0 and plain.open_set.n_unmatched == 2
    with pytest.raises(ValueError, match="one entry per query"):
        evaluate_scores(scores, gt, has_match[:3])
    with pytest.raises(ValueError, match="every query with a true entry"):
        evaluate_scores(scores, gt, np.array([0, 1, 1, 0], bool))


def test_correct_at_k_is_per_matched_query_with_ties_against_the_method():
    from eval.metrics import correct_at_k
    # SCORES: q0 right, q1 wrong (d2 above its d1), q2 right; q3 has no true match and is left out
    assert correct_at_k(SCORES, GT, 1).tolist() == [True, False, True]
    assert correct_at_k(SCORES, GT, 2).tolist() == [True, True, True]
    tied = np.array([[1.0, 1.0, 0.0]])            # the true d0 ties the wrong d1 at the top
    assert correct_at_k(tied, np.array([[1, 0, 0]], bool), 1).tolist() == [False]
    # a query flagged as matched whose true match is not among the columns is a miss
    assert correct_at_k(SCORES, GT, 3, has_match=np.array([1, 1, 1, 1], bool)).tolist() == [True, True, True, False]


def test_sign_test_p_by_hand():
    from eval.metrics import sign_test_p
    assert sign_test_p(0, 0) == 1.0
    assert sign_test_p(6, 0) == pytest.approx(2 / 64)                   # 2 * 0.5^6
    assert sign_test_p(0, 6) == sign_test_p(6, 0)                       # two-sided
    assert sign_test_p(2, 1) == 1.0                                     # 2 * (1 + 3) / 8
    assert sign_test_p(1, 1) == 1.0 and sign_test_p(3, 3) == 1.0         # 2 * 3/4 and 2 * 42/64, capped
    assert sign_test_p(10, 2) == pytest.approx(2 * (1 + 12 + 66) / 4096)
    with pytest.raises(ValueError, match="counts of queries"):
        sign_test_p(-1, 3)


def test_correct_at_k_refuses_nan_scores_and_a_k_that_is_not_a_whole_number():
    from eval.metrics import correct_at_k
    gt = np.array([[True, False]])
    # nothing compares above NaN: a NaN true match would otherwise rank first and count as found
    with pytest.raises(ValueError, match="NaN"):
        correct_at_k(np.array([[np.nan, 0.9]]), gt, 1)
    for k in (0, 1.5, True):
        with pytest.raises(ValueError, match="k must be a whole number"):
            correct_at_k(np.array([[0.1, 0.9]]), gt, k)
    assert correct_at_k(np.array([[0.1, 0.9]]), gt, np.int64(2)).tolist() == [True]


def test_paired_recall_counts_the_queries_only_one_method_gets_right():
    from eval.metrics import paired_recall
    this = np.array([1, 1, 0, 0, 1, 1, 1], bool)
    other = np.array([1, 0, 1, 0, 0, 0, 0], bool)
    p = paired_recall(this, other)
    assert (p.only_this, p.only_other) == (4, 1)       # queries 1, 4, 5, 6 against query 2
    assert p.p_value == pytest.approx(2 * (1 + 5) / 32)
    with pytest.raises(ValueError, match="different queries"):
        paired_recall(this, other[:5])
