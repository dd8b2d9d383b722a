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


def _one_match(box_a, box_b, size_a, size_b):
    from landmarks.recognizer import ImageDescription

    def desc(box, size):
        return ImageDescription(np.array([box], np.float32), np.zeros((1, 1064), np.float32),
                                np.zeros(1064, np.float32), size)

    return desc(box_a, size_a), desc(box_b, size_b), PairMatches(np.array([0]), np.array([0]), np.array([0.9]),
                                                                np.array([True]))


@pytest.mark.parametrize("shape, panel_width, box, colour_at, black", [
    # 2000 x 3: scale min(360 / 3, 1080 / 2000) = 0.54 -> 1080 x 2, rows 179-180 of a 1080-wide panel
    ((3, 2000), 1080, (0, 0, 1000, 3), (179, 100), (slice(30, 170), slice(50, 260))),
    # 3 x 2000: scale 0.18 -> 1 x 360, centred on a 180-wide panel (column 89)
    ((2000, 3), 180, (0, 0, 3, 1000), (100, 89), (slice(200, 340), slice(20, 85))),
    # an ordinary image is the panel itself, as before: 160 x 120 -> 480 x 360
    ((120, 160), 480, (0, 0, 80, 60), (100, 0), None),
])
def test_very_wide_or_tall_images_are_letterboxed_within_a_sane_width(shape, panel_width, box, colour_at, black):
    """A 2000 x 3 image made the picture 240640 pixels wide: more than JPEG can store."""
    from landmarks.viz import _colour

    a = np.full(shape + (3,), 200, np.uint8)
    b = np.full((120, 160, 3), 200, np.uint8)
    da, db, pair = _one_match(box, (0, 0, 80, 60), (shape[1], shape[0]), (160, 120))
    pic = draw_matches(a, b, da, db, pair=pair, names=("a", "b"), title="")
    assert pic.shape == (360, panel_width + 480, 3)
    y, x = colour_at
    assert tuple(int(c) for c in pic[y, x]) == _colour(0)          # the matched box, where the image lies
    if black:   # the letterbox: black above and below, or either side of, the image
        assert (pic[black] == 0).all()
    else:
        assert (pic[200:340, 300:470] == 200).all()
    assert tuple(int(c) for c in pic[359 - 30, panel_width + 240]) == (200, 200, 200)   # the other image, untouched
