"""Every argument a newcomer types has a help text: ``--help`` of each command says what it is."""
from __future__ import annotations

import pytest

from shared_data import REPO


def _help(main, argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as done:
        main([*argv, "--help"])
    assert done.value.code == 0
    return " ".join(capsys.readouterr().out.split())   # argparse wraps lines at the terminal width


def _landmarks(argv):
    from landmarks.cli import main
    return main(argv)


def _ablate(argv):
    from eval.ablate import main
    return main(argv)


def _vocabulary(argv):
    from eval.vocabulary import main
    return main(argv)


def _calc_core(argv):
    from calc_core.__main__ import main
    return main(argv)


@pytest.mark.parametrize("main, argv, says", [
    (_landmarks, ["eval"], "{gardens_point,gardens_point_mini,folders} gardens_point (the benchmark, downloaded once)"),
    (_landmarks, ["db", "query"], "--method {landmarks,holistic,fusion} how images are scored: landmarks"),
    (_landmarks, ["relocalise"], "--method {landmarks,holistic,fusion} how images are scored: landmarks"),
    (_landmarks, ["db", "build"], "--engine {local,ray} local: this process; ray: Ray workers"),
    (_landmarks, ["db", "add"], "--sharded make a new map a sharded folder"),
    (_landmarks, ["db", "info"], "--verify sharded maps: check every shard file's SHA-256"),
    (_ablate, [], "--dataset {gardens_point,gardens_point_mini,folders} gardens_point (the benchmark"),
    (_calc_core, ["train"], "--config CONFIG training TOML: photos (data_dir)"),
    (_vocabulary, [], "--branching BRANCHING children per node of the tree"),
    (_vocabulary, [], "--depth DEPTH levels of the tree"),
    (_vocabulary, [], "--nfeatures NFEATURES ORB features detected per image"),
    (_vocabulary, [], "--max-descriptors MAX_DESCRIPTORS cap on the descriptors clustered"),
    (_vocabulary, [], "--max-iter MAX_ITER k-majority iterations per node"),
    (_vocabulary, [], "--seed SEED random seed"),
])
def test_help_explains_every_argument(main, argv, says, capsys):
    assert says in _help(main, argv, capsys)


def test_loops_help_states_the_candidate_minimum_it_applies(capsys):
    from landmarks.loops import LoopConfig
    n = LoopConfig.min_candidates
    assert (f"before it has {n} candidates (LoopConfig.min_candidates), so the first closure comes at frame N + {n}"
            in _help(_landmarks, ["loops"], capsys))


def test_loops_help_states_the_default_thresholds_it_applies(capsys):
    # the help repeats the measured defaults as text (the parser does not import the detector), so a
    # change of a default must change the help with it
    from landmarks.loops import (BASELINE_SEQUENCE_THRESHOLDS, BASELINE_THRESHOLDS, DEFAULT_SEQUENCE_THRESHOLDS,
                                 DEFAULT_THRESHOLDS, UNWHITENED_LANDMARK_THRESHOLD, LoopConfig, loop_preset)
    n, preset = LoopConfig.sequence_length, loop_preset().proposals.n_landmarks
    assert loop_preset().matching.match_baseline == "none"

    def thresholds(k, table=DEFAULT_SEQUENCE_THRESHOLDS):
        fusion, landmarks = table[("fusion", n, k)], table[("landmarks", n, k)]
        assert table[("auto", n, k)] == fusion   # the help gives one value for the two
        return fusion, landmarks

    (pf, pl), (f200, l200), (f400, l400) = thresholds(preset), thresholds(200), thresholds(400)
    mf, ml = thresholds(400, BASELINE_SEQUENCE_THRESHOLDS)
    says = (f"with {n}-frame sequences: with the loop preset's {preset} landmarks per image {pf:g} for auto and "
            f"fusion, {pl:g} for landmarks; with the library defaults' 400 (--config) {mf:g} for auto and fusion, "
            f"{ml:g} for landmarks; with 200 or 400 and match_baseline \"none\" {f200:g} or {f400:g} for auto and "
            f"fusion, {l200:g} or {l400:g} for landmarks; "
            f"with --sequence-length 1: {DEFAULT_THRESHOLDS['landmarks']:g} for landmarks "
            f"({UNWHITENED_LANDMARK_THRESHOLD:g} unwhitened), {DEFAULT_THRESHOLDS['fusion']:g} for fusion z-scores and "
            f"auto's fusion frames, with match_baseline \"mean\" {BASELINE_THRESHOLDS['landmarks']:g} and "
            f"{BASELINE_THRESHOLDS['fusion']:g}")
    assert says in _help(_landmarks, ["loops"], capsys)
