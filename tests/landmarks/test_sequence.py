"""Sequence matching over score matrices: hand-computed paths, then its effect on a noisy diagonal;
then relocalising a stream of frames against a map with it."""
import re
import shutil

import numpy as np
import pytest

from calc_core import CalcEncoder
from landmarks.cli import main
from landmarks.config import RecognizerConfig
from landmarks.database import PlaceDatabase
from landmarks.recognizer import ImageDescription, PlaceRecognizer
from landmarks.sequence import SequenceRelocaliser, row_zscores, sequence_scores, velocities
from shared_data import SHARED, needs_bing
from synthetic import random_place, unit


def test_velocities():
    np.testing.assert_allclose(velocities(0.8, 1.2, 3), [0.8, 1.0, 1.2])
    np.testing.assert_allclose(velocities(1.0, 1.0, 5), [1.0])
    with pytest.raises(ValueError, match="min <= max"):
        velocities(2.0, 1.0)
    with pytest.raises(ValueError, match=">= 1"):
        velocities(1.0, 2.0, 0)


def test_velocity_one_averages_the_diagonal_by_hand():
    s = np.arange(12, dtype=float).reshape(4, 3)     # s[q, d] = 3q + d
    got = sequence_scores(s, length=3, path_velocities=[1.0], normalise=False, path_score="mean")
    # (3, 2): mean of s[3,2], s[2,1], s[1,0] = (11 + 7 + 3) / 3; (1, 2): s[1,2], s[0,1] = (5 + 1) / 2
    assert got[3, 2] == pytest.approx(7.0) and got[1, 2] == pytest.approx(3.0)
    # q = 0: one frame, its own score; d = 0: a step before the database's start scores its
    # row's mean (row q's mean is 3q + 1): (3 + 1) / 2, (6 + 4 + 1) / 3, (9 + 7 + 4) / 3
    np.testing.assert_allclose(got[0], s[0])
    np.testing.assert_allclose(got[:, 0], [0.0, 2.0, 11 / 3, 20 / 3])


def test_the_best_velocity_wins_and_velocity_zero_stays_in_one_column():
    s = np.zeros((3, 4))
    s[0, 0], s[1, 1], s[2, 3] = 1.0, 1.0, 1.0          # the place advanced by 1.5 per frame
    two = sequence_scores(s, 3, path_velocities=[1.0, 1.5], normalise=False, path_score="mean")
    # v = 1.5 from (2, 3): steps (2, 3), (1, 3 - 2), (0, 3 - 3) (1.5 rounds half up) all hit 1.0
    assert two[2, 3] == pytest.approx(1.0)
    assert sequence_scores(s, 3, path_velocities=[1.0], normalise=False, path_score="mean")[2, 3] == pytest.approx(1 / 3)
    still = sequence_scores(s, 2, path_velocities=[0.0], normalise=False, path_score="mean")
    assert still[2, 3] == pytest.approx(0.5)              # s[2, 3] and s[1, 3]


def test_stouffer_divides_a_path_sum_by_the_root_of_its_frames_by_hand():
    s = np.arange(12, dtype=float).reshape(4, 3)     # s[q, d] = 3q + d
    got = sequence_scores(s, length=3, path_velocities=[1.0], normalise=False)   # the default
    assert got[3, 2] == pytest.approx((11 + 7 + 3) / np.sqrt(3)) and got[1, 2] == pytest.approx((5 + 1) / np.sqrt(2))
    np.testing.assert_allclose(got[0], s[0])                       # one frame: its own score
    # within a query every path spans the same frames, so the two scores rank candidates alike
    mean = sequence_scores(s, 3, [1.0], normalise=False, path_score="mean")
    np.testing.assert_array_equal(np.argsort(got, axis=1), np.argsort(mean, axis=1))
    with pytest.raises(ValueError, match="path_score"):
        sequence_scores(s, 3, path_score="median")


def test_a_lone_first_frame_is_less_confident_than_a_run_of_agreeing_frames():
    """The first query has only itself as its path: by the mean its chance match (z 3) beats a
    later query whose 4 frames all agree at z 2.5; by Stouffer it does not."""
    s = np.zeros((5, 5))
    s[0, 3] = 3.0                                   # query 0: one strong chance match
    s[1:, 0:4] += 2.5 * np.eye(4)                   # queries 1-4 follow database 0-3
    for score, first_wins in (("mean", True), ("stouffer", False)):
        got = sequence_scores(s, 4, [1.0], normalise=False, path_score=score)
        assert (got[0].max() > got[4].max()) == first_wins


def test_a_path_never_reaches_back_into_the_run_before_it():
    s = np.arange(12, dtype=float).reshape(4, 3)     # s[q, d] = 3q + d, as above
    got = sequence_scores(s, length=3, path_velocities=[1.0], normalise=False, query_runs=[0, 0, 1, 1])
    # query 2 starts a new run: its path is itself alone, not (2, 2), (1, 1), (0, 0)
    assert got[2, 2] == pytest.approx(8.0) and got[3, 2] == pytest.approx((11 + 7) / np.sqrt(2))
    mean = sequence_scores(s, 3, [1.0], normalise=False, query_runs=[0, 0, 1, 1], path_score="mean")
    assert mean[3, 2] == pytest.approx((11 + 7) / 2)            # each run keeps the path score asked for
    np.testing.assert_allclose(got[:2], sequence_scores(s[:2], 3, [1.0], normalise=False))
    # one label throughout is one run
    np.testing.assert_allclose(sequence_scores(s, 3, [1.0], False, query_runs=[5] * 4),
                               sequence_scores(s, 3, [1.0], False))
    with pytest.raises(ValueError, match="one label per query"):
        sequence_scores(s, 3, query_runs=[0, 1])


def test_length_one_is_the_normalised_single_frame_scores():
    s = np.random.default_rng(0).random((5, 6))
    np.testing.assert_allclose(sequence_scores(s, 1), row_zscores(s))
    np.testing.assert_allclose(row_zscores(np.ones((2, 3))), 0.0)   # a constant row: zeros, not NaN


def test_sequences_recover_a_route_that_single_frames_miss():
    rng = np.random.default_rng(1)
    n = 60
    s = rng.normal(size=(n, n)) + 1.5 * np.eye(n)     # true place on the diagonal, weakly
    single = np.mean(np.argmax(s, 1) == np.arange(n))
    # within 2 frames, as Gardens Point counts it: other velocities share most of the true path
    off = np.abs(np.argmax(sequence_scores(s, 10), 1)[10:] - np.arange(10, n))
    assert single < 0.5 and np.mean(off <= 2) > 0.85


def test_a_negative_velocity_walks_the_database_backwards():
    # a loop revisit driven the other way: query frames 0-5 see database images 9, 8, ..., 4
    s = np.zeros((6, 10))
    s[np.arange(6), 9 - np.arange(6)] = 1.0
    back = sequence_scores(s, 4, [-1.0], normalise=False, path_score="mean")
    assert back[5, 4] == pytest.approx(1.0) and sequence_scores(s, 4, [1.0], normalise=False)[5].max() < 0.6
    # exactly the forward path through the database mirrored, halves rounded away from 0 both ways
    rng = np.random.default_rng(1)
    r = rng.random((12, 15))
    for v in (0.8, 1.25, 3.0):
        np.testing.assert_allclose(sequence_scores(r, 5, [-v]), sequence_scores(r[:, ::-1], 5, [v])[:, ::-1])


@pytest.mark.parametrize("kwargs, message", [({"length": 0}, ">= 1"), ({"path_velocities": []}, "non-empty"),
                                             ({"path_velocities": [np.nan]}, "finite")])
def test_bad_arguments_are_refused(kwargs, message):
    args = {"length": 2, **kwargs}
    with pytest.raises(ValueError, match=message):
        sequence_scores(np.zeros((3, 3)), **args)
    with pytest.raises(ValueError, match="infinity"):
        sequence_scores(np.full((2, 2), np.inf), 2)
    with pytest.raises(ValueError, match="NaN"):
        sequence_scores(np.full((2, 2), np.nan), 2, normalise=False)
    with pytest.raises(ValueError, match="finite"):
        sequence_scores(np.zeros((3, 3)), 2, path_velocities=[np.inf])
    with pytest.raises(ValueError, match="min <= max"):
        velocities(0.0, np.inf)
    with pytest.raises(ValueError, match="matrix"):
        sequence_scores(np.zeros(3), 2)


def test_raw_scores_below_zero_pad_with_their_row_mean_not_zero():
    """Unnormalised negative scores (pixels' -distance): padding with 0 would make the path that
    leaves the database early the best one."""
    s = np.full((8, 16), -10.0)
    s[np.arange(8), np.arange(5, 13)] = -3.0          # the true route: query q at database 5 + q
    got = sequence_scores(s, 8, path_velocities=[1.0], normalise=False, path_score="mean")
    assert np.argmax(got[7]) == 12
    # paths longer than the database: steps wholly before it count as the row mean too
    flat = sequence_scores(np.full((6, 3), 0.5), 5, path_velocities=[1.0], normalise=False, path_score="mean")
    np.testing.assert_allclose(flat, 0.5)


def test_unscored_pairs_count_as_the_row_mean():
    """NaN = outside a two-stage shortlist: the z-scores come from the scored pairs only."""
    s = np.array([[1.0, 3.0, np.nan, np.nan]])
    np.testing.assert_allclose(row_zscores(s), [[-1.0, 1.0, 0.0, 0.0]])
    np.testing.assert_allclose(row_zscores(np.full((1, 3), np.nan)), 0.0)
    got = sequence_scores(np.array([[1.0, 3.0, np.nan], [np.nan, 2.0, 4.0]]), 2, path_velocities=[1.0],
                          path_score="mean")
    # (1, 2): mean of z(row 1)[2] = 1 and z(row 0)[1] = 1
    assert got[1, 2] == pytest.approx(1.0)


def test_sequence_arguments_of_the_wrong_type_are_named():
    s = np.zeros((4, 4))
    for length in (2.5, "3", True, 0):
        with pytest.raises(ValueError, match="sequence length must be an integer >= 1"):
            sequence_scores(s, length)
    with pytest.raises(ValueError, match="path velocities must be numbers"):
        sequence_scores(s, 2, path_velocities=["a"])
    np.testing.assert_allclose(sequence_scores(s, np.int64(2)), 0.0)


def test_a_step_of_exactly_half_a_frame_rounds_away_from_zero():
    """v = 1.25 at step 2 is 2.5 frames back: 3 (half away from 0), not 2 (numpy's half to even)."""
    s = np.zeros((3, 5))
    s[2, 4], s[1, 3], s[0, 1] = 1.0, 1.0, 1.0          # steps (2, 4), (1, 4 - 1), (0, 4 - 3)
    got = sequence_scores(s, 3, path_velocities=[1.25], normalise=False, path_score="mean")
    assert got[2, 4] == pytest.approx(1.0)
    mirrored = sequence_scores(s[:, ::-1], 3, [-1.25], normalise=False, path_score="mean")
    assert mirrored[2, 0] == pytest.approx(1.0)            # (2, 0), (1, 1), (0, 3): away from 0 both ways


def test_a_backward_path_past_the_database_end_scores_the_row_mean_there():
    s = np.arange(12, dtype=float).reshape(4, 3)     # s[q, d] = 3q + d; row q's mean is 3q + 1
    got = sequence_scores(s, 4, path_velocities=[-1.0], normalise=False, path_score="mean")
    # from (3, 1) backwards: (3, 1), (2, 2), then (1, 3) and (0, 4) lie past the end: the rows' means
    assert got[3, 1] == pytest.approx((10 + 8 + 4 + 1) / 4)


def test_scoring_some_queries_gives_their_rows_of_the_whole():
    """``queries`` (the loop detector scores the newest frame only) changes no score."""
    s = np.random.default_rng(2).random((7, 9))
    whole = sequence_scores(s, 4)
    np.testing.assert_allclose(sequence_scores(s, 4, queries=[1, 6]), whole[[1, 6]])
    with pytest.raises(ValueError, match="row indices"):
        sequence_scores(s, 4, queries=[7])


# -- SequenceRelocaliser: a stream of frames against a map -------------------------------------
def _seen_again(desc, rng, noise=0.6):
    """The place of ``desc`` seen again: every descriptor moved by noise."""
    lm = desc.landmarks + noise * rng.random(desc.landmarks.shape).astype(np.float32) / 32
    return ImageDescription(boxes=desc.boxes, landmarks=lm / np.linalg.norm(lm, axis=1, keepdims=True),
                            holistic=unit(desc.holistic + noise * rng.random(1064) / 32), image_size=desc.image_size)


@pytest.fixture
def route_map():
    """A map of 16 places in route order, shortlist 6 (so most of each row is filler), and a
    stream that sees places 4-11 again."""
    rng = np.random.default_rng(5)
    cfg = RecognizerConfig()
    cfg.matching.shortlist = 6
    db = PlaceDatabase(PlaceRecognizer(cfg, encoder=CalcEncoder.untrained(0, precision="fp32")))
    places = [random_place(rng) for _ in range(16)]
    for k, d in enumerate(places):
        db.add(f"p{k:02d}", d)
    return db, [_seen_again(places[i], rng) for i in range(4, 12)]


def test_the_relocaliser_scores_each_frame_as_eval_scores_the_whole_stream(route_map):
    db, stream = route_map
    rows = []
    for d in stream:   # the stream's score matrix, filler marked as eval marks it
        s = db.score_images(d)
        rows.append(np.where(np.isnan(s.landmark), np.nan, s.scores))
    expected = sequence_scores(np.array(rows), 4)
    assert np.isnan(np.array(rows)).sum(axis=1).min() == 10     # 6 of 16 scored per frame
    reloc = SequenceRelocaliser(db, threshold=2.0, length=4)
    for q, d in enumerate(stream):
        match, best = reloc.step(d)
        assert best.key == f"p{int(np.argmax(expected[q])):02d}"
        assert best.score == pytest.approx(expected[q].max(), abs=1e-9)
        assert (match is best) == (best.score >= 2.0)
    assert best.key == "p11" and best.inliers > 0 and best.verified_score is not None


def test_a_reset_or_a_grown_map_starts_the_paths_afresh(route_map):
    db, stream = route_map
    reloc = SequenceRelocaliser(db, threshold=0.0, length=4)
    for d in stream[:3]:
        reloc.step(d)
    def one_frame_path(d):
        s = db.score_images(d)
        return sequence_scores(np.where(np.isnan(s.landmark), np.nan, s.scores)[None], 4).max()
    reloc.reset()
    assert reloc.step(stream[3])[1].score == pytest.approx(one_frame_path(stream[3]), abs=1e-9)
    db.add("new", stream[0])    # 17 images: the earlier rows no longer line up with the map
    assert reloc.step(stream[4])[1].score == pytest.approx(one_frame_path(stream[4]), abs=1e-9)


def test_length_one_is_relocalise_frame_by_frame(route_map):
    db, stream = route_map
    reloc = SequenceRelocaliser(db, threshold=3.0, length=1)
    for d in stream[:3]:
        assert reloc.step(d) == db.relocalise_with_best(d, 3.0)


@pytest.mark.parametrize("kwargs, message", [
    ({"threshold": float("nan")}, "finite threshold"),
    ({"threshold": 1.0, "length": 0}, "sequence length must be an integer >= 1"),
    ({"threshold": 1.0, "path_score": "max"}, "path_score must be one of stouffer, mean"),
    ({"threshold": 1.0, "method": "hog"}, "unknown method 'hog'"),
])
def test_the_relocaliser_refuses_bad_arguments(route_map, kwargs, message):
    with pytest.raises(ValueError, match=message):
        SequenceRelocaliser(route_map[0], **kwargs)


@needs_bing
def test_relocalise_cli_follows_a_real_stream_along_the_map(bing_dir, tmp_path, capsys, fifty_landmarks):
    """Gardens Point day_left frames 0-19 as the map, day_right frames 6-13 as the stream (the
    same stretch from the other side of the path), one unreadable frame in it."""
    root = SHARED / "data" / "GardensPoint"
    if not (root / "day_right").is_dir():
        pytest.skip(f"Gardens Point not found at {root}")
    (tmp_path / "map").mkdir()
    (tmp_path / "stream").mkdir()
    for i in range(20):
        shutil.copy(root / "day_left" / f"Image{i:03d}.jpg", tmp_path / "map")
    for i in range(6, 14):
        shutil.copy(root / "day_right" / f"Image{i:03d}.jpg", tmp_path / "stream")
    (tmp_path / "stream" / "Image009b.jpg").write_bytes(b"not a jpeg")
    common = ["--bing-dir", str(bing_dir), "--config", str(fifty_landmarks)]
    assert main(["db", "add", str(tmp_path / "map.npz"), str(tmp_path / "map")] + common) == 0
    capsys.readouterr()
    # 2.75: a threshold is the map's to calibrate; at 2.5 frame 12 was relocalised to frame 16 (4
    # off) once match terms lost their landmarks' chance terms (match_baseline "mean", 2026-12-18)
    rc = main(["relocalise", str(tmp_path / "map.npz"), str(tmp_path / "stream"), "--threshold", "2.75",
               "--sequence-length", "3"] + common)
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert rc == 0 and "Image009b.jpg" in captured.err
    assert lines[-1].startswith("8 frames, ") and lines[-1].endswith("at threshold 2.75 (3-frame sequences)")
    found = [re.fullmatch(r"Image(\d+)\.jpg -> Image(\d+)\.jpg  score ([0-9.]+)  \(fusion, .*\)", line)
             for line in lines[:-1]]
    hits = [m for m in found if m]
    assert hits and all(abs(int(m[1]) - int(m[2])) <= 2 for m in hits)   # Gardens Point's tolerance
    assert all(float(m[3]) >= 2.75 for m in hits)
    misses = [line for line, m in zip(lines[:-1], found) if not m]
    assert all(re.fullmatch(r"Image\d+\.jpg: no match \(best: Image\d+\.jpg, score [0-9.]+\)", line) for line in misses)
    assert f"{len(hits)} relocalised" in lines[-1]
    # one image is no stream
    assert main(["relocalise", str(tmp_path / "map.npz"), str(tmp_path / "stream" / "Image006.jpg"),
                 "--threshold", "2.5", "--sequence-length", "3"] + common) == 2
    assert "needs frames" in capsys.readouterr().err


@pytest.mark.parametrize("flags, message", [
    (["--sequence-length", "0"], "error: --sequence-length must be >= 1, got 0"),
    (["--sequence-length", "3", "--sequence-velocity", "2:1"], "error: --sequence-velocity: expected MIN:MAX"),
])
def test_relocalise_cli_refuses_bad_sequence_flags_before_any_work(tmp_path, capsys, flags, message):
    rc = main(["relocalise", str(tmp_path / "no-such-map.npz"), str(tmp_path), "--threshold", "3"] + flags)
    assert rc == 2 and capsys.readouterr().err.startswith(message)
