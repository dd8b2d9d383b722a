"""eval.loop_check's replay of a detector's decisions, by hand."""
import numpy as np

from eval.loop_check import replay
from landmarks.loops import FrameResult, LoopConfig


def frame(index, best, score, inliers=10):
    return FrameResult(str(index), index, best, score, inliers, True, 30, False, None, np.zeros(0, np.float32))


def test_replay_counts_true_false_and_near_closures():
    # stream: day_left frames 0..9 at positions 0..9, then day_right frames 0..9 at 10..19
    labels = [("day_left", i) for i in range(10)] + [("day_right", i) for i in range(10)]
    history = [frame(i, None, None) for i in range(10)]
    # revisit frames right 0-6 match left 0-6 (one run advancing by 1); right 7-9 all match left 0
    history += [frame(10 + k, k, 0.5) for k in range(7)]
    history += [frame(17 + k, 0, 0.5) for k in range(3)]
    cfg = LoopConfig(threshold=0.3, consecutive=3, min_candidates=1)
    r = replay(history, cfg, labels)
    # closures from the third frame of a run on: positions 12-16 (5, true); 17-19 jump back to
    # left 0 (more than max_jump 3 from 6): a new run that closes at 19 (right 9 -> left 0: false)
    assert r["closures"] == 6
    assert r["true"] == 5 and r["false"] == 1 and r["near_misses"] == 0     # right 9 -> left 0 is far
    assert r["recall"] == 5 / 10
    assert replay(history, LoopConfig(threshold=0.6, consecutive=3, min_candidates=1), labels)["closures"] == 0
