"""eval.loop_check's replay of a detector's decisions, by hand."""
import re

import numpy as np
import pytest

from eval.loop_check import false_closure_lines, main, replay
from landmarks.loops import FrameResult, LoopConfig
from shared_data import BING_DIR, REPO, SHARED, needs_bing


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
    assert r["false_closures"] == [(("day_right", 9), ("day_left", 0), 0.5, 10)]
    assert false_closure_lines(r["false_closures"]) == [       # what --list-false prints
        "  false: day_right frame 9 -> day_left frame 0 (9 frames apart), score 0.50, 10 consistent matches"]
    assert replay(history, LoopConfig(threshold=0.6, consecutive=3, min_candidates=1), labels)["closures"] == 0



def test_replay_of_three_traversals_counts_a_closure_on_either_earlier_one():
    # left 0-4, right 0-4, night 0-4: night frames may close on left or right, never on night
    labels = [(side, i) for side in ("day_left", "day_right", "night_right") for i in range(5)]
    history = [frame(i, None, None) for i in range(5)] + [frame(5 + k, k, 0.5) for k in range(5)]
    history += [frame(10, 5, 0.5), frame(11, 1, 0.5), frame(12, 7, 0.5), frame(13, 10, 0.5), frame(14, 11, 0.5)]
    r = replay(history, LoopConfig(threshold=0.3, consecutive=1, min_candidates=1, max_jump=9), labels)
    # right 0-4 -> left 0-4: 5 true; night 0 -> right 0, night 1 -> left 1, night 2 -> right 2: true;
    # night 3 -> night 0 and night 4 -> night 1: false (a traversal does not revisit itself)
    assert (r["true"], r["false"], r["near_misses"]) == (8, 2, 0)
    assert r["recall"] == 8 / 10

@needs_bing
@pytest.mark.skipif(not (SHARED / "data" / "GardensPoint").is_dir(), reason="needs ../shared/data/GardensPoint")
def test_the_command_runs_on_a_real_revisit(tmp_path, capsys, monkeypatch):
    # every 40th frame: 5 per traversal, too few candidates to close, but the whole command runs
    # (its record-everything detector once tripped the config check with threshold -inf)
    monkeypatch.setenv("LANDMARKS_BING_DIR", str(BING_DIR))   # the command has no --bing-dir
    # the loop preset (50 landmarks): a quarter of the default's crops to describe
    common = ["--data-root", str(SHARED / "data"), "--step", "40", "--cache-dir", str(tmp_path),
              "--config", str(REPO / "configs" / "loops.toml")]
    rc = main(common)
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "10 frames" in out and out.count("landmarks ") >= 1 and out.count("fusion ") >= 1
    # LoopConfig's default, 10-frame sequences, swept on their own scale: the threshold measured at 50
    assert "; sequences of 10 frames" in out and re.search(r"^auto +9\.000 .*\(default\)$", out, re.M)
    rc = main(common + ["--sequence-length", "1", "--methods", "auto"])
    out = capsys.readouterr().out
    assert rc == 0 and "sequences of" not in out and re.search(r"^auto +3\.750 .*\(default\)$", out, re.M)
    rc = main(common + ["--reverse", "--methods", "auto", "--list-false"])
    out = capsys.readouterr().out
    assert rc == 0 and "; revisits in reverse" in out and "  false:" not in out   # too few frames to close
    assert main(["--sequence-length", "0", "--data-root", str(tmp_path)]) == 2
    assert "--sequence-length must be >= 1, got 0" in capsys.readouterr().err
    assert main(["--data-root", str(SHARED / "data"), "--traversals", "day_left"]) == 2
    assert "--traversals: at least two different traversals" in capsys.readouterr().err


def test_a_bad_config_is_named_before_any_frame_is_read(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[proposals]\nn_landmark = 50\n")
    assert main(["--config", str(bad), "--data-root", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and f"error: --config: {bad}" in err and "n_landmark" in err
    assert main(["--config", str(tmp_path / "missing.toml"), "--data-root", str(tmp_path)]) == 2
    assert "missing.toml" in capsys.readouterr().err


@pytest.mark.parametrize("thresholds", ["0.2,nan", "inf", "0.2,,0.3", "high"])
def test_thresholds_must_be_finite_numbers(thresholds, tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:   # refused as the flags are read, before any frame is described
        main(["--thresholds", thresholds, "--data-root", str(tmp_path / "nowhere")])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "error: argument --thresholds:" in err
