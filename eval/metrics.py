"""The precision-recall metrics of the evaluation; they live in :mod:`calc_core.metrics` (the
bottom layer) so that training can log them without calc_core importing eval."""
from calc_core.metrics import (OpenSetMetrics, PRCurve, RetrievalMetrics, best_matches, evaluate_scores,  # noqa: F401
                               open_set_metrics, pr_auc, pr_curve, recall_at_full_precision, recall_at_k)
