"""The precision-recall metrics of the evaluation; they live in :mod:`calc_core.metrics` (the
bottom layer) so that training can log them without calc_core importing eval."""
from calc_core.metrics import (OpenSetMetrics, PairedRecall, PRCurve, RetrievalMetrics, best_matches,  # noqa: F401
                               correct_at_k, evaluate_scores, open_set_metrics, paired_recall, pr_auc, pr_curve,
                               recall_at_full_precision, recall_at_k, sign_test_p)
