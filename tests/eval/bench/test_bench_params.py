"""eval.bench.params: the presets measure what they claim to."""
from __future__ import annotations

from eval.bench.params import BenchParams


def test_quick_recall_sets_are_larger_than_the_shortlist():
    """Else --quick would report two-stage recall that is exhaustive by construction."""
    p = BenchParams.quick()
    assert p.recall_distractors + min(p.n_pairs, p.heldout_places) > p.shortlist
    assert all(k < p.recall_distractors for k in p.recall_shortlist_sweep)
