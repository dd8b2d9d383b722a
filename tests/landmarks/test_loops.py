"""Online loop closure: hand-made streams with known revisits, then a real Gardens Point revisit."""
import csv
import re
import shutil

import cv2
import numpy as np
import pytest

from calc_core import CalcEncoder
from landmarks.cli import main
from landmarks.config import ConfigError, MatchConfig, RecognizerConfig
from landmarks.loops import LoopConfig, LoopDetector
from landmarks.recognizer import ImageDescription, PlaceRecognizer
from shared_data import REPO, SHARED, needs_bing
from synthetic import random_place as _place


@pytest.fixture
def recognizer():
    # match terms as they are, so that a revisited frame scores 1 by hand (the default baseline
    # takes each landmark's term in the other frames off); the detector applies the thresholds
    # measured for this setting
    return PlaceRecognizer(RecognizerConfig(matching=MatchConfig(match_baseline="none")),
                           encoder=CalcEncoder.untrained(0, precision="fp32"))


def _stream(places, order):
    return [places[i] for i in order]


def single(**options) -> LoopConfig:
    """Each frame scored alone (sequence_length 1): the rules of a closure apart from sequences,
    which are tested on their own below."""
    return LoopConfig(sequence_length=1, **options)


CFG = single(exclude_recent=3, consecutive=3, min_candidates=2)


def test_a_revisit_closes_after_three_consecutive_matches(recognizer):
    rng = np.random.default_rng(0)
    places = [_place(rng) for _ in range(10)]
    det = LoopDetector(recognizer, CFG)
    # frames 0-9 see places 0-9, frames 10-13 revisit places 2-5
    found = [det.process(d, f"f{k}") for k, d in enumerate(_stream(places, list(range(10)) + [2, 3, 4, 5]))]
    assert found[:12] == [None] * 12                      # two matches in a row are not enough
    assert [(c.query_key, c.match_key) for c in found[12:]] == [("f12", "f4"), ("f13", "f5")]
    assert found[12].score == pytest.approx(1.0, abs=1e-4) and found[12].inliers == 12   # float16 storage
    assert [c.query_key for c in det.closures()] == ["f12", "f13"]


def test_auto_scores_by_landmarks_until_a_frame_has_enough_candidates_then_by_fusion(recognizer):
    rng = np.random.default_rng(3)
    places = [_place(rng) for _ in range(12)]
    det = LoopDetector(recognizer, single(exclude_recent=3, consecutive=3, min_candidates=2, fusion_min_candidates=6))
    frames = _stream(places, list(range(12)) + [1, 2, 3, 4])
    for k, d in enumerate(frames):
        det.process(d, f"f{k}")
    # frame k has k - 3 candidates: landmarks up to frame 8 (5 candidates), fusion from frame 9 on
    assert [r.scale for r in det.history[4:]] == ["landmarks"] * 5 + ["fusion"] * 7
    revisit = det.history[12:]
    assert [r.best_index for r in revisit] == [1, 2, 3, 4]
    # fusion frames are judged on the z-scale (3.5: 8-12 candidates allow at most sqrt(n - 1) = 2.6-3.3)
    assert all(r.score < 3.5 and not r.matched for r in revisit)
    low = LoopDetector(recognizer, single(threshold=2.0, exclude_recent=3, consecutive=3, min_candidates=2,
                                              fusion_min_candidates=6))
    found = [low.process(d, f"f{k}") for k, d in enumerate(frames)]
    assert [(c.query_key, c.match_key) for c in found if c] == [("f14", "f3"), ("f15", "f4")]


def test_the_picture_of_an_auto_stream_keeps_frames_without_candidates_blank(recognizer, tmp_path):
    """Rows on two scales are drawn each in its own z-scores, and the cells of no candidate keep
    the colour they have in a one-scale picture."""
    from landmarks.cli import _write_loops

    rng = np.random.default_rng(3)
    places = [_place(rng) for _ in range(12)]
    pictures = []
    for name, cfg in (("one", single(method="landmarks", exclude_recent=3)),
                      ("two", single(exclude_recent=3, fusion_min_candidates=6))):
        det = LoopDetector(recognizer, cfg)
        for k, d in enumerate(_stream(places, list(range(12)) + [1, 2, 3, 4])):
            det.process(d, f"f{k}")
        _write_loops(tmp_path / name, det)
        pictures.append(cv2.imread(str(tmp_path / name / "score_matrix.png")))
    assert {r.scale for r in det.history if r.best_index is not None} == {"landmarks", "fusion"}
    one, two = pictures
    assert one.shape == two.shape
    h, w = one.shape[:2]
    corner = (h // 4, w - 10)                       # row ~3, column ~15: no candidate
    assert (two[corner] == one[corner]).all()


def test_recent_frames_are_never_candidates(recognizer):
    rng = np.random.default_rng(1)
    places = [_place(rng) for _ in range(6)]
    det = LoopDetector(recognizer, CFG)
    # place 5 seen four times in a row: every repeat is within the last 3 frames, so no candidate
    for k, d in enumerate(_stream(places, [0, 1, 2, 3, 4, 5, 5, 5, 5])):
        assert det.process(d, str(k)) is None
    assert len(det.history[8].candidate_scores) == 5      # frames 0-4 only


def test_matches_that_jump_around_break_the_run(recognizer):
    rng = np.random.default_rng(2)
    places = [_place(rng) for _ in range(20)]
    det = LoopDetector(recognizer, CFG)   # max_jump 3
    found = [det.process(d, str(k)) for k, d in enumerate(_stream(places, list(range(20)) + [2, 12, 3, 13, 4, 14]))]
    assert all(f is None for f in found)
    assert all(r.matched for r in det.history[20:])      # each frame matched, but never three in a row


def test_an_unverified_placement_is_not_a_match(recognizer):
    rng = np.random.default_rng(3)
    places = [_place(rng) for _ in range(8)]
    moved = []
    for i in (2, 3, 4):       # same landmarks, boxes shuffled: descriptors agree, placement does not
        d = places[i]
        moved.append(ImageDescription(boxes=rng.permutation(d.boxes), landmarks=d.landmarks.copy(),
                                      holistic=d.holistic.copy(), image_size=d.image_size))
    det = LoopDetector(recognizer, single(method="landmarks", exclude_recent=3, consecutive=3, min_candidates=2,
                                          threshold=0.5))
    for k, d in enumerate(places + moved):
        assert det.process(d, str(k)) is None


def test_without_verification_a_match_needs_min_inliers_zero(recognizer):
    """Verification off (as configs/realtime.toml sets it): a revisit cannot show consistent
    matches, so it closes only when the config asks for none, and a config that asks for some is
    refused up front (before, it silently found nothing)."""
    rng = np.random.default_rng(7)
    places = [_place(rng) for _ in range(10)]
    recognizer.config.verification.enabled = False
    try:
        frames = _stream(places, list(range(10)) + [2, 3, 4, 5])
        with pytest.raises(ValueError, match="spatial verification is off.*'min_inliers' \\(4\\) lets no frame"):
            LoopDetector(recognizer, CFG)   # said now, not found out by a stream without closures
        loose = LoopDetector(recognizer, single(exclude_recent=3, consecutive=3, min_candidates=2, min_inliers=0))
        found = [c for c in (loose.process(d, str(k)) for k, d in enumerate(frames)) if c]
        # the revisit closes; unverified random frames (cosines ~0.75) close on each other too
        assert {("12", "4"), ("13", "5")} <= {(c.query_key, c.match_key) for c in found}
    finally:
        recognizer.config.verification.enabled = True


def test_the_landmark_default_follows_whether_the_recogniser_whitens():
    from landmarks.config import CropConfig

    as_measured = MatchConfig(match_baseline="none")     # what these thresholds were measured with
    whitened = PlaceRecognizer(RecognizerConfig(precision="fp32", matching=as_measured))   # the bundled crop file has one
    plain = PlaceRecognizer(RecognizerConfig(precision="fp32", crops=CropConfig(whiten=False), matching=as_measured),
                            encoder=whitened.encoder)
    assert whitened.whitens_landmarks and not plain.whitens_landmarks
    landmarks = single(method="landmarks")
    assert LoopDetector(whitened, landmarks).config.threshold == 0.15
    assert LoopDetector(plain, landmarks).config.threshold == 0.25    # measured on unwhitened scores at da9d073
    assert LoopDetector(plain, single(method="fusion")).config.threshold == 3.75
    # auto: fusion's threshold, and the landmark one that fits the recogniser for its landmark frames
    detectors = (LoopDetector(whitened, single()), LoopDetector(plain, single()))
    assert [(d.config.threshold, d.config.threshold_for("landmarks")) for d in detectors] \
        == [(3.75, 0.15), (3.75, 0.25)]
    # sequences: every frame's scores are z-scores, whitened or not, fused with holistic ones; landmark
    # paths alone were measured with whitened crops only
    assert LoopDetector(plain).config.threshold == LoopDetector(whitened).config.threshold == 13.0
    assert LoopDetector(whitened, LoopConfig(method="landmarks")).config.threshold == 13.0
    with pytest.raises(ValueError, match="no measured default threshold for unwhitened landmark descriptors"):
        LoopDetector(plain, LoopConfig(method="landmarks"))
    assert LoopDetector(plain, LoopConfig(method="landmarks", threshold=15.0)).config.threshold == 15.0
    mine = single(method="landmarks", threshold=0.3)
    assert LoopDetector(plain, mine).config.threshold == 0.3 and mine.threshold == 0.3
    # with the default match baseline unwhitened landmark scores were not measured
    unwhitened_mean = PlaceRecognizer(RecognizerConfig(precision="fp32", crops=CropConfig(whiten=False)),
                                      encoder=whitened.encoder)
    with pytest.raises(ValueError, match="method 'landmarks' has no measured default threshold for 400 landmarks "
                                         r"per image, \[matching\] match_baseline 'mean' and unwhitened"):
        LoopDetector(unwhitened_mean, landmarks)
    # auto's landmark frames do not borrow the whitened default either
    with pytest.raises(ValueError, match="method 'auto' has no measured default threshold for its landmark frames "
                                         r"with this recogniser \(400 landmarks per image, \[matching\] "
                                         "match_baseline 'mean', unwhitened"):
        LoopDetector(unwhitened_mean, single())
    assert LoopDetector(unwhitened_mean, single(landmark_threshold=0.2)).config.landmark_threshold == 0.2


def test_the_detector_scores_candidates_with_its_own_shortlist_whatever_the_recognisers():
    """Fusion's z-scores keep one scale only over a fixed number of landmark-scored candidates,
    and the thresholds were measured with 100, so the recogniser's shortlist (500 by default)
    does not reach the detector; the recogniser itself is left as it was."""
    rng = np.random.default_rng(9)
    places = [_place(rng) for _ in range(12)]
    plain = PlaceRecognizer(RecognizerConfig(matching=MatchConfig(match_baseline="none", shortlist=7)),
                            encoder=CalcEncoder.untrained(0, precision="fp32"))
    det = LoopDetector(plain, single(exclude_recent=3, consecutive=3, min_candidates=2, shortlist=4))
    for k, d in enumerate(places):
        det.process(d, f"f{k}")
    assert len(det.database) == 9 and plain.config.matching.shortlist == 7
    scored = det.database.score_images(places[0], "fusion")
    assert np.isfinite(scored.landmark).sum() == 4          # the holistic top 4 only
    # and so along the stream: of the last frame's 8 candidates, the 4 outside its shortlist rank
    # below it by the filler's step of at least 1 (a landmark score lies in [0, 1])
    ranked = np.sort(det.history[-1].candidate_scores)[::-1]
    assert len(ranked) == 8 and ranked[3] - ranked[4] >= 1.0 and ranked[0] - ranked[3] < 1.0
    # the same candidates in a map of the recogniser's own: every one landmark-scored
    from landmarks.database import PlaceDatabase

    own = PlaceDatabase(plain)
    for key in det.database.keys:
        own.add(key, det.database.description(key))
    assert np.isfinite(own.score_images(places[0], "fusion").landmark).sum() == 7
    # a recogniser whose shortlist is the detector's: its matching options are copied too, so a
    # later change to the recogniser does not reach the candidates' scoring
    same = PlaceRecognizer(RecognizerConfig(matching=MatchConfig(match_baseline="none", shortlist=4)),
                           encoder=plain.encoder)
    det = LoopDetector(same, single(exclude_recent=3, consecutive=3, min_candidates=2, shortlist=4))
    for k, d in enumerate(places):
        det.process(d, f"f{k}")
    same.config.matching.shortlist = 0
    assert np.isfinite(det.database.score_images(places[0], "fusion").landmark).sum() == 4
    assert LoopConfig().shortlist == 100
    with pytest.raises(ValueError, match="option 'shortlist' must be >= 0"):
        LoopDetector(plain, single(shortlist=-1))


def test_sequence_defaults_follow_the_recognisers_landmark_count():
    """Path thresholds were measured with match terms as they are at 50 landmarks per image
    (configs/loops.toml), 200 and 400, and with the default match baseline at 50 and the default
    400; another setting has none, and the error says which were measured."""
    from landmarks.config import ProposalConfig

    def detector(n, baseline="none", **options):
        cfg = RecognizerConfig(precision="fp32", proposals=ProposalConfig(n_landmarks=n),
                               matching=MatchConfig(match_baseline=baseline))
        return LoopDetector(PlaceRecognizer(cfg), LoopConfig(**options))

    assert detector(50).config.threshold == 9.0 and detector(200).config.threshold == 12.0
    assert detector(400).config.threshold == 13.0
    assert detector(50, method="landmarks").config.threshold == 14.0
    assert detector(400, "mean").config.threshold == 13.0 and detector(400, "mean", method="landmarks").config.threshold == 14.0
    assert LoopDetector(PlaceRecognizer(RecognizerConfig(precision="fp32"))).config.threshold == 13.0   # the defaults
    assert detector(100, threshold=11.0).config.threshold == 11.0
    with pytest.raises(ValueError, match=r"no measured default threshold with 100 landmarks per image and "
                                         r"\[matching\] match_baseline 'none' \(measured: match_baseline 'none': "
                                         r"auto 9 at length 10 with 50 landmarks"):
        detector(100)
    assert detector(50, "mean").config.threshold == 10.0 and detector(50, "mean", method="landmarks").config.threshold == 12.0
    with pytest.raises(ValueError, match=r"with 200 landmarks per image and \[matching\] match_baseline 'mean'"):
        detector(200, "mean")
    assert detector(100, sequence_length=1).config.threshold == 3.75   # single frames: alike at 50, 200 and 400
    assert detector(400, "mean", sequence_length=1).config.threshold == 3.5
    assert detector(400, "mean", sequence_length=1, method="landmarks").config.threshold == 0.1
    with pytest.raises(ValueError, match=r"for 50 landmarks per image, \[matching\] match_baseline 'mean'"):
        detector(50, "mean", sequence_length=1)    # single frames with "mean": measured at 400 only


def test_thresholds_default_per_method():
    # a LoopConfig alone assumes the library's recogniser (match_baseline "mean"); LoopDetector
    # applies those of its own recogniser (tests above)
    assert single(method="landmarks").score_threshold == 0.1 and single(method="fusion").score_threshold == 3.5
    assert single(method="landmarks", threshold=0.2).score_threshold == 0.2
    assert single(method="fusion").measured_threshold(match_baseline="none") == 3.75
    auto = single()      # single frames: fusion frames at 3.5, landmark frames at 0.1, switching at 100
    assert auto.method == "auto" and (auto.threshold_for("fusion"), auto.threshold_for("landmarks")) == (3.5, 0.1)
    assert (auto.scale_for(99), auto.scale_for(100)) == ("landmarks", "fusion")
    assert single(landmark_threshold=0.3).threshold_for("landmarks") == 0.3
    with pytest.raises(ValueError, match="'landmark_threshold' is for method 'auto'"):
        single(method="fusion", landmark_threshold=0.3).validate()
    # a landmark-scale threshold (landmarks was the default before auto) is not taken as a z-score
    with pytest.raises(ValueError, match="'threshold' = 0.25 is on the landmark scale.*'landmark_threshold'"):
        single(threshold=0.25).validate()
    single(threshold=3.0).validate()
    single(method="landmarks", threshold=0.25).validate()
    with pytest.raises(ValueError, match="no measured default"):
        single(method="holistic").validate()
    with pytest.raises(ValueError, match="'method'"):
        single(method="magic").validate()



def test_sequence_thresholds_default_per_method_and_length():
    # the default scores candidates by 10-frame paths, at the thresholds eval.loop_check measured
    assert LoopConfig().sequence_length == 10
    assert [LoopConfig(method=m).score_threshold for m in ("auto", "fusion", "landmarks")] == [13.0, 13.0, 14.0]
    assert [LoopConfig(method=m).measured_threshold(match_baseline="none") for m in ("auto", "fusion", "landmarks")] \
        == [13.0, 13.0, 13.0]
    # one scale for every frame: auto's landmark frames have no threshold of their own
    assert LoopConfig().threshold_for("landmarks") == LoopConfig().threshold_for("fusion") == 13.0
    with pytest.raises(ValueError, match="'landmark_threshold' does not apply with 'sequence_length' > 1"):
        LoopConfig(landmark_threshold=0.2).validate()
    with pytest.raises(ValueError, match="'sequence_length' 5 has no measured default threshold.*set 'threshold'"):
        LoopConfig(sequence_length=5).validate()
    with pytest.raises(ValueError, match="'sequence_length' 5 has no measured default threshold"):
        LoopConfig(sequence_length=5).score_threshold      # not None, which a comparison would trip on
    LoopConfig(sequence_length=5, threshold=6.0).validate()
    # the defaults were measured at velocities 0.8:1.25: wider ranges end more paths off the true one
    with pytest.raises(ValueError, match="velocities 0.5:2.0 has no measured default threshold"):
        LoopConfig(min_velocity=0.5, max_velocity=2.0).validate()
    LoopConfig(min_velocity=0.5, max_velocity=2.0, threshold=9.0).validate()
    # single-frame thresholds (documented before sequences were the default) are refused, not
    # compared with path scores; a negative one (accept every path) is a deliberate choice
    for old in (0.15, 0.5, 3.75):
        with pytest.raises(ValueError, match=f"'threshold' = {old} is on a single-frame scale.*'sequence_length' 1"):
            LoopConfig(method="fusion", threshold=old).validate()
    LoopConfig(threshold=-1.0).validate()
    with pytest.raises(ValueError, match="'min_velocity' and 'max_velocity' must satisfy"):
        LoopConfig(min_velocity=1.5, max_velocity=1.0).validate()
    with pytest.raises(ValueError, match="'min_velocity' and 'max_velocity' must satisfy"):
        single(min_velocity=-3.0, max_velocity=-5.0).validate()      # checked whatever the length
    with pytest.raises(ValueError, match="apply to sequences only"):
        single(min_velocity=0.5).validate()
    with pytest.raises(ValueError, match="'landmark_threshold' is for method 'auto'"):
        LoopConfig(method="fusion", landmark_threshold=0.2).validate()   # the reason, not the length
    with pytest.raises(ValueError, match="'sequence_length' must be >= 1, got 0"):
        LoopConfig(sequence_length=0).validate()


def test_sequence_scores_are_those_of_the_stream_score_matrix(recognizer):
    """Online, frame by frame, the detector scores each frame's candidates as landmarks.sequence
    scores the whole stream's matrix: frames in rows, candidates in columns, NaN where a frame had
    not yet become a candidate."""
    from landmarks.sequence import sequence_scores, velocities

    rng = np.random.default_rng(5)
    places = [_place(rng) for _ in range(15)]
    det = LoopDetector(recognizer, LoopConfig(method="fusion", sequence_length=4, threshold=1e9, exclude_recent=3,
                                              min_velocity=0.5, max_velocity=1.5))   # reverse too, by default
    for k, d in enumerate(_stream(places, list(range(15)) + [3, 4, 5, 6, 7, 9, 11])):
        det.process(d, str(k))
    n = len(det.history)
    matrix = np.full((n, n), np.nan)
    for r in det.history:
        matrix[r.index, :len(r.candidate_scores)] = r.candidate_scores
    forward = velocities(0.5, 1.5)
    expected = sequence_scores(matrix, 4, np.concatenate([forward, -forward]))
    for r in det.history[4:]:
        assert r.best_index == int(np.argmax(expected[r.index, :r.n_candidates]))
        assert r.score == pytest.approx(expected[r.index, r.best_index], rel=1e-5)
    # the revisit's frames agree on a path: its path scores beat any single frame's z-score
    assert [r.best_index for r in det.history[17:22]] == [5, 6, 7, 9, 11]
    assert min(r.score for r in det.history[18:22]) > np.sqrt(det.history[18].n_candidates - 1)


def test_a_revisit_in_order_closes_as_a_sequence_and_the_same_frames_shuffled_do_not(recognizer):
    """Every revisit frame repeats an earlier frame exactly, so each frame's best candidate is
    right; only frames that advance together along the earlier traversal add up over a path."""
    rng = np.random.default_rng(6)
    places = [_place(rng) for _ in range(30)]
    cfg = LoopConfig(method="fusion", sequence_length=5, threshold=6.0, consecutive=1, exclude_recent=3,
                     min_inliers=0, reverse=False)
    closures = {}
    for name, revisit in (("in order", list(range(5, 15))), ("shuffled", [12, 5, 9, 14, 7, 11, 6, 13, 8, 10])):
        det = LoopDetector(recognizer, cfg)
        found = [det.process(d, str(k)) for k, d in enumerate(_stream(places, list(range(30)) + revisit))]
        alone = [int(np.argmax(r.candidate_scores)) for r in det.history[30:]]
        assert alone == revisit   # each frame alone finds its place
        closures[name] = [(int(c.query_key), int(c.match_key)) for c in found if c]
    # z <= sqrt(n - 1) = 5.1 for one frame of 27 candidates: a path of agreeing frames is needed
    assert closures["shuffled"] == []
    assert closures["in order"] == [(30 + i, 5 + i) for i in range(2, 10)]


def test_a_revisit_in_reverse_closes_along_a_backward_path(recognizer):
    """Frames 0-29, then places 20 down to 11: a loop driven the other way runs backwards
    through the earlier frames, which only paths of negative velocity follow."""
    rng = np.random.default_rng(6)
    places = [_place(rng) for _ in range(30)]
    found = {}
    for reverse in (True, False):
        det = LoopDetector(recognizer, LoopConfig(method="fusion", sequence_length=5, threshold=6.0, consecutive=1,
                                                  exclude_recent=3, min_inliers=0, reverse=reverse))
        stream = _stream(places, list(range(30)) + list(range(20, 10, -1)))
        found[reverse] = [(int(c.query_key), int(c.match_key)) for c in
                          (det.process(d, str(k)) for k, d in enumerate(stream)) if c]
    assert found[False] == []
    assert found[True] == [(30 + i, 20 - i) for i in range(2, 10)]


def test_keys_must_be_unique_and_config_is_checked(recognizer):
    det = LoopDetector(recognizer, CFG)
    det.process(_place(np.random.default_rng(4)), "a")
    with pytest.raises(ValueError, match="'a' was already processed"):
        det.process(_place(np.random.default_rng(5)), "a")
    det.process(_place(np.random.default_rng(6)), "2")
    with pytest.raises(ValueError, match=r"'2' \(key=None gives a frame its index as key\) was already"):
        det.process(_place(np.random.default_rng(7)))      # the third frame: index 2
    with pytest.raises(ValueError, match="consecutive"):
        LoopDetector(recognizer, LoopConfig(consecutive=0))


@pytest.mark.parametrize("cfg, mentions", [
    (LoopConfig(threshold=float("nan")), "option 'threshold' = nan"),   # would never match, silently
    (LoopConfig(threshold="0.3"), "option 'threshold' = '0.3'"),      # failed only at the second frame
    (LoopConfig(exclude_recent=2.5), "option 'exclude_recent' = 2.5"),
    (LoopConfig(max_jump=True), "option 'max_jump' = True"),
])
def test_a_loop_config_of_the_wrong_type_is_refused_up_front(recognizer, cfg, mentions):
    with pytest.raises(ConfigError, match=re.escape(mentions)):
        LoopDetector(recognizer, cfg)


def test_score_matrix_holds_each_frames_candidates_only(recognizer):
    rng = np.random.default_rng(6)
    det = LoopDetector(recognizer, CFG)
    for k in range(6):
        det.process(_place(rng), str(k))
    m = det.score_matrix()
    # frame k has candidates 0 .. k - 4 (the last 3 excluded)
    assert np.isnan(m[:4]).all() and np.isfinite(m[4, :1]).all() and np.isnan(m[4, 1:]).all()
    assert np.isfinite(m[5, :2]).all() and np.isnan(m[5, 2:]).all()


@needs_bing
def test_loops_cli_on_a_real_revisit_finds_closures_and_no_false_one(bing_dir, tmp_path, capsys):
    """Gardens Point day_left frames 0-58 (every second), then day_right over the same stretch:
    the second half revisits the first from the other side of the path. A closure is false when
    its match is not the revisited place (more than 2 frames away, Gardens Point's tolerance)."""
    root = SHARED / "data" / "GardensPoint"
    if not (root / "day_right").is_dir():
        pytest.skip(f"Gardens Point not found at {root}")
    stream = tmp_path / "stream"
    stream.mkdir()
    frames = [(side, i) for side in ("day_left", "day_right") for i in range(0, 60, 2)]
    for k, (side, i) in enumerate(frames):
        shutil.copy(root / side / f"Image{i:03d}.jpg", stream / f"{k:03d}_{side}_{i:03d}.jpg")
    (stream / "030_broken.jpg").write_bytes(b"not a jpeg")      # one bad frame is skipped, not fatal
    # no --config: the built-in loop preset (50 landmarks, its own measured threshold); the
    # measured velocities given explicitly keep the measured default threshold
    assert main(["loops", str(stream), "--out", str(tmp_path / "out"), "--bing-dir", str(bing_dir),
                 "--sequence-velocity", "0.8:1.25"]) == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "030_broken.jpg" in captured.err
    assert "recogniser: the loop preset, 50 landmarks per image" in captured.err
    with open(tmp_path / "out" / "loops.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows and printed.count("loop: ") == len(rows)
    assert {row["method"] for row in rows} == {"sequence"}     # path scores, whatever scored the frames
    assert "threshold 9 on 10-frame sequences" in printed
    for row in rows:
        q_side, q_frame = row["query"][4:-4].rsplit("_", 1)
        m_side, m_frame = row["match"][4:-4].rsplit("_", 1)
        assert (q_side, m_side) == ("day_right", "day_left"), row
        assert abs(int(q_frame) - int(m_frame)) <= 2, row
    assert (tmp_path / "out" / "score_matrix.png").stat().st_size > 0
    assert "60 frames" in printed and "frames/s" in printed and "none could close" not in printed


def test_a_loops_config_file_replaces_the_built_in_preset(tmp_path, capsys):
    # the file's 30 landmarks, not the preset's 50: a count without measured sequence thresholds
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "0.png"), np.random.default_rng(0).integers(0, 255, (60, 80), np.uint8))
    config = tmp_path / "grid30.toml"
    config.write_text('[proposals]\nsource = "grid"\nn_landmarks = 30\n')
    assert main(["loops", str(frames), "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert "no measured default threshold with 30 landmarks per image" in err and "set --threshold" in err
    assert "loop preset" not in err
    assert main(["loops", str(frames), "--config", str(config), "--threshold", "9"]) == 0
    assert "loop preset" not in capsys.readouterr().err


def test_loops_cli_says_when_a_stream_is_too_short_to_close_a_loop(tmp_path, capsys, grid_fifty):
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(4):
        cv2.imwrite(str(frames / f"{k}.png"), np.random.default_rng(k).integers(0, 255, (60, 80), np.uint8))
    args = ["loops", str(frames), "--config", str(grid_fifty)]   # no BING needed
    assert main(args + ["--exclude-recent", "2"]) == 0       # 4 frames: at most 1 candidate, 10 needed
    assert "note: with 4 frames none could close a loop" in capsys.readouterr().out
    # 2 excluded + 10 candidates: frame 12 is the first that can match, 3 in a row end at frame 14
    for k in range(4, 15):
        cv2.imwrite(str(frames / f"{k}.png"), np.random.default_rng(k).integers(0, 255, (60, 80), np.uint8))
    assert main(args + ["--exclude-recent", "2"]) == 0
    assert "none could close" not in capsys.readouterr().out          # 15 frames
    (frames / "14.png").unlink()
    assert main(args + ["--exclude-recent", "2"]) == 0
    assert "note: with 14 frames none could close a loop" in capsys.readouterr().out


def test_loops_cli_errors_name_the_source(tmp_path, capsys):
    assert main(["loops", str(tmp_path / "missing")]) == 2
    assert "missing: no such folder or video file" in capsys.readouterr().err
    (tmp_path / "clip.mp4").write_bytes(b"not a video")
    assert main(["loops", str(tmp_path / "clip.mp4")]) == 2
    assert "clip.mp4: OpenCV cannot read it as a video" in capsys.readouterr().err
    empty = cv2.VideoWriter(str(tmp_path / "empty.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (80, 60))
    empty.release()                                          # OpenCV opens it, then reads nothing
    assert main(["loops", str(tmp_path / "empty.avi")]) == 2
    assert "empty.avi: OpenCV read no frame from it" in capsys.readouterr().err
    (tmp_path / "Image000.jpg").write_text("one frame, given for its folder")
    assert main(["loops", str(tmp_path / "Image000.jpg")]) == 2
    assert f"Image000.jpg: an image; loops takes a folder of frames or a video file (its folder: {tmp_path})" \
        in capsys.readouterr().err
    assert main(["loops", str(tmp_path), "--consecutive", "0"]) == 2
    assert "--consecutive must be >= 1" in capsys.readouterr().err           # the flag, not the field
    assert main(["loops", str(tmp_path), "--sequence-length", "5"]) == 2
    # the error names the recogniser's setting (the loop preset's), not the library defaults
    assert "--sequence-length 5 has no measured default threshold with 50 landmarks per image and [matching] " \
           "match_baseline 'none' (measured: match_baseline 'none': auto 9 at length 10 with 50 landmarks, fusion 9 " \
           "at length 10 with 50 landmarks, landmarks 14 at length 10 with 50 landmarks, auto 12 at length 10 with " \
           "200 landmarks" in capsys.readouterr().err
    assert main(["loops", str(tmp_path), "--threshold", "3.75"]) == 2     # the single-frame default before
    assert "--threshold = 3.75 is on a single-frame scale" in capsys.readouterr().err
    assert main(["loops", str(tmp_path), "--sequence-length", "1", "--sequence-velocity", "3:9"]) == 2
    assert "--sequence-velocity apply to sequences only: --sequence-length is 1" in capsys.readouterr().err
    assert main(["loops", str(tmp_path), "--sequence-velocity", "2:1"]) == 2
    assert "--sequence-velocity: expected MIN:MAX with 0 <= MIN <= MAX, got '2:1'" in capsys.readouterr().err
    assert main(["loops", str(tmp_path), "--landmark-threshold", "0.2"]) == 2
    assert "--landmark-threshold does not apply with --sequence-length > 1" in capsys.readouterr().err
    for bad in ("nan", "inf", "-inf"):   # never matches, or matches everything: refused as the flags are read
        with pytest.raises(SystemExit) as stop:
            main(["loops", str(tmp_path), f"--threshold={bad}"])
        assert stop.value.code == 2
        assert f"argument --threshold: must be a finite number, got '{bad}'" in capsys.readouterr().err
    assert main(["loops", str(tmp_path), "--method", "holistic"]) == 2
    err = capsys.readouterr().err
    assert "method 'holistic' with --sequence-length 10 has no measured default threshold" in err
    assert err.rstrip().endswith("set --threshold")
    assert main(["loops", str(tmp_path), "--method", "holistic", "--sequence-length", "1"]) == 2
    assert "method 'holistic' has no measured default threshold: set --threshold" in capsys.readouterr().err
    (tmp_path / "frames").mkdir()
    assert main(["loops", str(tmp_path / "frames")]) == 2
    assert "frames: no frames\n" in capsys.readouterr().err
    (tmp_path / "frames" / "walk").mkdir()
    assert main(["loops", str(tmp_path / "frames")]) == 2
    assert "frames: no frames; its subfolders are not searched" in capsys.readouterr().err
    (tmp_path / "frames" / "walk").rmdir()
    # a bad --out is refused before any frame is described, naming the flag
    (tmp_path / "frames" / "0.png").write_bytes(b"never read")
    (tmp_path / "taken").write_text("a file")
    assert main(["loops", str(tmp_path / "frames"), "--out", str(tmp_path / "taken")]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "taken: is a file, not a folder" in err and "0.png" not in err
    assert main(["loops", str(tmp_path / "frames"), "--out", str(tmp_path / "taken" / "below")]) == 2
    assert "cannot be created" in capsys.readouterr().err
    # a run that fails leaves no --out folder behind
    assert main(["loops", str(tmp_path / "missing"), "--out", str(tmp_path / "new" / "out")]) == 2
    assert not (tmp_path / "new").exists()
    # where os.access says yes to root but nothing can be written; an empty --out; a folder in the way
    assert main(["loops", str(tmp_path / "frames"), "--out", "/proc/loops-out"]) == 2
    assert "--out /proc/loops-out: cannot write there" in capsys.readouterr().err
    assert main(["loops", str(tmp_path / "frames"), "--out", ""]) == 2
    assert "--out : an empty path" in capsys.readouterr().err
    (tmp_path / "out" / "loops.csv").mkdir(parents=True)
    assert main(["loops", str(tmp_path / "frames"), "--out", str(tmp_path / "out")]) == 2
    assert "a folder is in the way of loops.csv" in capsys.readouterr().err
    # the frames' own folder: its picture would be a frame of the next run
    assert main(["loops", str(tmp_path / "frames"), "--out", str(tmp_path / "frames" / ".")]) == 2
    assert "the folder of the frames" in capsys.readouterr().err and not (tmp_path / "frames" / "loops.csv").exists()
    # no match can be verified: min_inliers > 0 would find nothing, so it is refused up front
    (tmp_path / "nover.toml").write_text("[verification]\nenabled = false\n")
    assert main(["loops", str(tmp_path / "frames"), "--config", str(tmp_path / "nover.toml")]) == 2
    assert "spatial verification is off" in capsys.readouterr().err


def test_loops_cli_interrupted_writes_the_closures_found_so_far(tmp_path, capsys, monkeypatch, grid_fifty):
    """Ctrl-C after 12 frames of a stream that revisits itself: the closures printed so far are
    in loops.csv (not the last run's), with the picture beside it, and the exit code is 130."""
    from landmarks import loops

    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(24):   # frames 12-23 revisit 0-11 (grid proposals: no BING needed)
        image = np.random.default_rng(k % 12).integers(0, 255, (120, 160), np.uint8)
        cv2.imwrite(str(frames / f"{k:02d}.png"), image)
    out = tmp_path / "out"
    out.mkdir()
    (out / "loops.csv").write_text("query,match,score,inliers\nOLD,OLD,1,1\n")
    real, seen = loops.LoopDetector.process, []

    def process_then_ctrl_c(self, image, key=None):
        if len(seen) == 20:
            raise KeyboardInterrupt
        seen.append(key)
        return real(self, image, key)

    monkeypatch.setattr(loops.LoopDetector, "process", process_then_ctrl_c)
    args = ["loops", str(frames), "--config", str(grid_fifty), "--exclude-recent", "2",
            "--method", "landmarks", "--sequence-length", "1", "--out", str(out)]
    assert main(args) == 130
    captured = capsys.readouterr()
    assert "interrupted after 20 frames" in captured.err
    with open(out / "loops.csv") as f:
        rows = list(csv.DictReader(f))
    printed = re.findall(r"loop: (\S+) -> (\S+)", captured.out)
    assert printed and [(r["query"], r["match"]) for r in rows] == printed
    assert all(r["method"] == "landmarks" for r in rows) and (out / "score_matrix.png").stat().st_size > 0
    assert sorted(p.name for p in out.iterdir()) == ["loops.csv", "score_matrix.png"]   # no temp file left


@needs_bing
def test_loops_reads_a_video_file_frame_by_frame(bing_dir, tmp_path, capsys):
    import cv2

    root = SHARED / "data" / "gardens_point_mini" / "day"
    if not root.is_dir():
        pytest.skip(f"gardens_point_mini not found at {root}")
    first = cv2.imread(str(root / "0.jpg"))
    h, w = first.shape[:2]
    video = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (w, h))
    for i in range(6):
        writer.write(cv2.imread(str(root / f"{i}.jpg")))
    writer.release()
    assert main(["loops", str(video), "--out", str(tmp_path / "out"), "--bing-dir", str(bing_dir),
                 "--config", str(REPO / "configs" / "loops.toml")]) == 0   # the loop preset: 50 landmarks
    assert "6 frames" in capsys.readouterr().out
    with open(tmp_path / "out" / "loops.csv") as f:
        assert next(csv.reader(f)) == ["query", "match", "score", "inliers", "method"]


def test_a_truncated_video_says_it_ended_early(tmp_path, capsys, grid_fifty):
    video = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (160, 120))
    for k in range(12):
        writer.write(np.random.default_rng(k).integers(0, 255, (120, 160, 3), np.uint8))
    writer.release()
    whole = video.read_bytes()
    video.write_bytes(whole[:len(whole) // 2])     # the header still declares 12 frames
    assert main(["loops", str(video), "--config", str(grid_fifty)]) == 0
    captured = capsys.readouterr()
    read = int(re.search(r"(\d+) frames, ", captured.out).group(1))
    assert 0 < read < 12 and f"OpenCV read {read} of the 12 frames it declares" in captured.err


def test_the_pooled_score_matrix_is_the_score_matrix_max_pooled(recognizer):
    """A long stream's picture is drawn from blocks of frames: each block's best score, and with
    step 1 the score matrix itself (z-scored per row where asked, as auto's two scales are)."""
    from landmarks.sequence import row_zscores

    rng = np.random.default_rng(11)
    places = [_place(rng) for _ in range(9)]
    det = LoopDetector(recognizer, CFG)
    for k, d in enumerate(_stream(places, list(range(9)) + [1, 2, 3, 4])):
        det.process(d, str(k))
    full = det.score_matrix().astype(np.float64)
    same, step = det.pooled_score_matrix()
    assert step == 1
    np.testing.assert_array_equal(np.isnan(same), np.isnan(full))
    np.testing.assert_allclose(same[~np.isnan(same)], full[~np.isnan(full)], rtol=1e-6)
    pooled, step = det.pooled_score_matrix(max_side=5)   # 13 frames -> blocks of 4 (a power of 2)
    assert (step, pooled.shape) == (4, (4, 4))
    np.testing.assert_array_equal(pooled, _max_pooled(full, 4))
    z, _ = det.pooled_score_matrix(zscore_rows=True)
    scored = ~np.isnan(full)
    np.testing.assert_allclose(z[scored], row_zscores(full)[scored], rtol=1e-5, atol=1e-6)
    # kept as the stream goes (what `loops --out` draws, no rows recorded): the same blocks
    live = LoopDetector(recognizer, CFG, record_scores=False, pooled_side=5)
    for k, d in enumerate(_stream(places, list(range(9)) + [1, 2, 3, 4])):
        live.process(d, str(k))
    np.testing.assert_allclose(live.pooled_score_matrix()[0], pooled, rtol=1e-6)
    np.testing.assert_allclose(live.pooled_score_matrix(zscore_rows=True)[0],
                               det.pooled_score_matrix(max_side=5, zscore_rows=True)[0], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="records no candidate scores"):
        live.score_matrix()


def _max_pooled(full: np.ndarray, step: int) -> np.ndarray:
    side = -(-len(full) // step)
    out = np.full((side, side), np.nan, np.float32)
    for bi in range(side):
        for bj in range(side):
            block = full[step * bi:step * (bi + 1), step * bj:step * (bj + 1)]
            if np.isfinite(block).any():
                out[bi, bj] = np.nanmax(block)
    return out


@pytest.mark.parametrize("frames, max_side", [(1, 1), (7, 7), (13, 5), (40, 3), (33, 2), (100, 16)])
def test_a_score_matrix_pooled_row_by_row_equals_the_full_one_pooled(frames, max_side):
    """Blocks double as the stream outgrows max_side; each is its frames' best score all the same."""
    from landmarks.loops import PooledScoreMatrix

    rng = np.random.default_rng(frames)
    full = np.full((frames, frames), np.nan)
    pooled = PooledScoreMatrix(max_side)
    for i in range(frames):
        row = rng.normal(size=int(rng.integers(0, i + 1)))   # candidates: earlier frames only
        full[i, :len(row)] = row
        pooled.add(i, row)
    step = 1
    while -(-frames // step) > max_side:
        step *= 2
    assert pooled.step == step
    np.testing.assert_allclose(pooled.matrix(), _max_pooled(full, step), rtol=1e-6)
