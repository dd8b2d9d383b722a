"""The match picture (landmarks.viz.draw_matches) on real images."""
import numpy as np
import pytest

from landmarks.config import MatchConfig, RecognizerConfig, VerifyConfig
from landmarks.verify import PairMatches, verify_pair
from landmarks.viz import draw_matches


@pytest.fixture(scope="module")
def pair_of_views(mini_dir, bing_dir):
    from landmarks.images import load_image
    from landmarks.recognizer import PlaceRecognizer

    cfg = RecognizerConfig()
    cfg.proposals.bing_dir = str(bing_dir)
    rec = PlaceRecognizer(cfg)
    a, b = load_image(mini_dir / "day" / "0.jpg"), load_image(mini_dir / "day" / "1.jpg")
    return a, b, rec.describe(a), rec.describe(b)


def test_a_given_pair_draws_the_same_picture_as_verifying_it_here(pair_of_views):
    a, b, da, db = pair_of_views
    cfg, verify = MatchConfig(), VerifyConfig()
    pair = verify_pair(da, db, cfg, verify)
    assert pair.consistent.any()   # else the test would compare two pictures without colour
    here = draw_matches(a, b, da, db, cfg, verify=verify)
    given = draw_matches(a, b, da, db, cfg, verify=verify, pair=pair)
    assert here.shape == (360, given.shape[1], 3) and np.array_equal(here, given)


def test_the_picture_shows_what_the_pair_says(pair_of_views):
    a, b, da, db = pair_of_views
    cfg = MatchConfig()
    pair = verify_pair(da, db, cfg, VerifyConfig())
    none_kept = PairMatches(pair.i, pair.j, pair.terms, np.zeros_like(pair.consistent))
    no_matches = PairMatches(pair.i[:0], pair.j[:0], pair.terms[:0], pair.consistent[:0])
    grey = draw_matches(a, b, da, db, cfg, pair=none_kept)
    coloured = draw_matches(a, b, da, db, cfg, pair=pair)
    # without consistent matches no box is drawn in colour: every drawn pixel is grey (B = G = R)
    drawn = np.any(grey != draw_matches(a, b, da, db, cfg, pair=no_matches), axis=2)
    assert drawn.any()
    assert (np.ptp(grey[drawn].astype(int), axis=1) == 0).all()
    assert not np.array_equal(grey, coloured)


def test_the_score_matrix_picture_marks_closures_inside_a_labelled_margin():
    from landmarks.viz import draw_score_matrix

    scores = np.full((10, 10), np.nan)
    scores[5:, :3] = np.linspace(0, 1, 15).reshape(5, 3)
    pic = draw_score_matrix(scores, [(7, 1)], min_side=100)
    assert pic.dtype == np.uint8 and pic.ndim == 3
    h, w = pic.shape[:2]
    assert h > 100 and w > 100                           # the 10 x 10 matrix at 10 px a frame, plus the margin
    assert (pic[:10, :] == 255).mean() < 1 and (pic[-4:, :] == 255).all()   # a white margin, written in at the top
    # frame 7 closing on frame 1: a red dot at row 7, column 1 of the matrix (10 px cells, 48 / 44 px margin)
    b, g, r = pic[44 + 75, 48 + 15].astype(int)
    assert r > 200 and g < 50 and b < 50
    assert tuple(pic[44 + 15, 48 + 95]) == (96, 96, 96)  # unscored: grey
