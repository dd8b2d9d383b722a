import cv2
import numpy as np
import pytest

from landmarks.bing import COLOUR_SPACES
from landmarks.config import ProposalConfig
from landmarks.crops import crop_landmarks, expand_to_aspect, integer_boxes
from landmarks.proposals import (BingModelError, BingProposer, equalized_bgr, filter_boxes, find_bing_dir, grid_boxes, iou_matrix,
                                 non_maximum_suppression, propose, random_boxes, working_image)


def test_iou_by_hand():
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 10, 10]])
    np.testing.assert_allclose(iou_matrix(a, b)[0], [50 / 150, 0, 1])


def test_nms_keeps_rank_order_and_drops_overlaps():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 20, 30, 30], [0, 0, 10, 9]], np.float32)
    assert non_maximum_suppression(boxes, 0.5, 10).tolist() == [0, 2]
    assert non_maximum_suppression(boxes, 0.5, 1).tolist() == [0]
    assert non_maximum_suppression(np.zeros((0, 4)), 0.5, 5).tolist() == []


def test_filter_boxes_by_size_area_and_aspect():
    cfg = ProposalConfig(min_side=0.1, max_area=0.5, max_aspect=3)
    boxes = np.array([[0, 0, 5, 5],        # too small (10 % of 100 = 10 px)
                      [0, 0, 100, 100],    # too large (area 100 %)
                      [0, 0, 80, 20],      # aspect 4 > 3
                      [10, 10, 50, 40]])   # fine
    assert filter_boxes(boxes, 100, 100, cfg).tolist() == [False, False, False, True]


def test_grid_and_random_boxes_stay_inside_and_obey_limits():
    cfg = ProposalConfig(n_landmarks=30)
    g = grid_boxes(640, 480, 30)
    assert len(g) == 30 and (g[:, 2] <= 640).all() and (g[:, 3] <= 480).all()
    r = random_boxes(640, 480, 30, cfg, np.random.default_rng(0))
    assert len(r) == 30 and filter_boxes(r, 640, 480, cfg).all()
    assert (r[:, :2] >= 0).all() and (r[:, 2] <= 640).all() and (r[:, 3] <= 480).all()


def test_expand_to_aspect_gives_4_to_3_inside_the_image():
    out = expand_to_aspect(np.array([[100, 100, 130, 200]]), 640, 480)[0]
    w, h = out[2] - out[0], out[3] - out[1]
    assert w / h == pytest.approx(4 / 3) and h == pytest.approx(100)
    edge = expand_to_aspect(np.array([[0, 0, 10, 90]]), 640, 480)[0]
    assert edge[0] == 0 and edge[2] == pytest.approx(120)


def test_integer_boxes_are_at_least_one_pixel_and_inside():
    b = integer_boxes(np.array([[-5, -5, 0.2, 0.2], [630, 470, 700, 500]]), 640, 480)
    assert b.tolist() == [[0, 0, 1, 1], [630, 470, 640, 480]]


def test_crops_have_calc_input_shape():
    gray = np.tile(np.arange(640, dtype=np.uint16) % 256, (480, 1)).astype(np.uint8)
    crops = crop_landmarks(gray, np.array([[0, 0, 64, 48], [100, 100, 110, 300], [0, 0, 640, 480]]))
    assert crops.shape == (3, 120, 160) and crops.dtype == np.uint8
    # a crop of the left edge of a horizontal ramp is darker than the whole image
    assert crops[0].mean() < crops[2].mean()
    assert crop_landmarks(gray, np.zeros((0, 4))).shape == (0, 120, 160)


def test_bing_on_real_images(bing_dir, mini_dir):
    bing = BingProposer(bing_dir)
    img = cv2.imread(str(mini_dir / "day" / "0.jpg"))
    raw = bing.ranked_boxes(img)
    assert raw.dtype == np.int32 and raw.shape[1] == 4 and len(raw) > 1000  # thousands, rank order
    cfg = ProposalConfig(n_landmarks=50)
    boxes = propose(img, cfg, bing)
    h, w = img.shape[:2]
    assert 10 <= len(boxes) <= 50
    assert (boxes[:, 0] >= 0).all() and (boxes[:, 2] <= w + 1e-3).all() and (boxes[:, 3] <= h + 1e-3).all()
    assert filter_boxes(boxes, w, h, cfg).all()
    assert iou_matrix(boxes, boxes)[~np.eye(len(boxes), dtype=bool)].max() <= cfg.nms_iou + 1e-6
    gray = propose(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cfg, bing)  # gray input is made 3-channel
    assert len(gray) > 0


def test_bing_random_is_bings_best_half_then_the_random_boxes_of_the_image(bing_dir, mini_dir):
    bing = BingProposer(bing_dir)
    img = cv2.imread(str(mini_dir / "day" / "3.jpg"))
    mixed = propose(img, ProposalConfig(source="bing_random", n_landmarks=51, seed=4), bing)
    assert mixed.shape == (51, 4)
    np.testing.assert_array_equal(mixed[:26], propose(img, ProposalConfig(n_landmarks=26), bing))
    np.testing.assert_array_equal(mixed[26:], propose(img, ProposalConfig(source="random", n_landmarks=25, seed=4)))
    assert not np.array_equal(mixed[26:], propose(img, ProposalConfig(source="random", n_landmarks=25, seed=5)))


def test_propose_equals_nms_over_all_colour_spaces(bing_dir, mini_dir):
    """Computing the colour spaces lazily (and skipping too-small sizes) changes nothing."""
    bing = BingProposer(bing_dir)
    cfg = ProposalConfig(n_landmarks=50)
    for n_landmarks in (50, 2000):     # 2000: more than MAXBGR alone gives, so HSV and I are used
        cfg = ProposalConfig(n_landmarks=n_landmarks)
        img = cv2.imread(str(mini_dir / "night" / "0.jpg"))
        small, scale = working_image(img, cfg.working_side)
        sh, sw = small.shape[:2]
        raw = np.concatenate([bing.ranked_boxes(small, c) for c in COLOUR_SPACES]).astype(np.float32)
        raw = raw[filter_boxes(raw, sw, sh, cfg)]
        expected = raw[non_maximum_suppression(raw, cfg.nms_iou, cfg.n_landmarks)] / scale
        np.testing.assert_array_equal(propose(img, cfg, bing), expected.astype(np.float32))


def test_bing_dir_lookup_order(bing_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setenv("LANDMARKS_BING_DIR", str(bing_dir))
    assert find_bing_dir(None, allow_download=False) == bing_dir
    with pytest.raises(BingModelError, match="proposals.bing_dir"):
        find_bing_dir(str(tmp_path), allow_download=False)
    monkeypatch.setenv("LANDMARKS_BING_DIR", str(tmp_path / "nowhere"))
    with pytest.raises(BingModelError, match="LANDMARKS_BING_DIR"):
        find_bing_dir(None, allow_download=False)
    monkeypatch.delenv("LANDMARKS_BING_DIR")
    with pytest.raises(BingModelError, match="LANDMARKS_BING_DIR or"):
        find_bing_dir(None, allow_download=False)


def test_failed_bing_fetch_names_the_flag_and_leaves_no_empty_folder(monkeypatch, tmp_path):
    import landmarks.proposals as proposals
    from landmarks.proposals import BingModelError, find_bing_dir

    monkeypatch.delenv("LANDMARKS_BING_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(proposals, "BING_URL", (tmp_path / "empty-mirror").as_uri() + "/{name}")
    with pytest.raises(BingModelError, match=r"(?s)empty-mirror/ObjNessB2W8HSV\.idx\.yml\.gz.*--bing-dir FOLDER"):
        find_bing_dir()
    assert not (tmp_path / "xdg").exists()      # neither xdg/landmarks/bing nor the folders above it
    (tmp_path / "xdg" / "landmarks").mkdir(parents=True)   # a cache folder the user already has stays
    with pytest.raises(BingModelError):
        find_bing_dir()
    assert list((tmp_path / "xdg").rglob("*")) == [tmp_path / "xdg" / "landmarks"]


def test_the_no_download_variable_stops_the_bing_fetch_in_every_command(monkeypatch, tmp_path):
    import landmarks.download as dl

    def fetch(*args, **kwargs):
        raise AssertionError("LANDMARKS_NO_DOWNLOAD=1 must not reach the network")

    monkeypatch.delenv("LANDMARKS_BING_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(dl, "download", fetch)
    monkeypatch.setenv("LANDMARKS_NO_DOWNLOAD", "1")
    with pytest.raises(BingModelError, match="--bing-dir FOLDER") as err:
        find_bing_dir()          # allow_download left at its default, as describe/match/db use it
    assert "\n" not in str(err.value) and str(tmp_path / "xdg" / "landmarks" / "bing") in str(err.value)
    monkeypatch.setenv("LANDMARKS_NO_DOWNLOAD", "no")
    with pytest.raises(AssertionError, match="must not reach"):
        find_bing_dir()          # not a veto: the (patched) fetch is tried


def test_bing_is_found_beside_the_checkout_before_a_download(bing_dir, tmp_path, monkeypatch):
    import landmarks.proposals as proposals
    monkeypatch.delenv("LANDMARKS_BING_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setattr(proposals, "BESIDE_REPO_BING", bing_dir)      # ../shared/models/bing, say
    assert find_bing_dir(None, allow_download=False) == bing_dir
    monkeypatch.setenv("LANDMARKS_BING_DIR", str(tmp_path / "nowhere"))  # a named place still wins
    with pytest.raises(BingModelError, match="LANDMARKS_BING_DIR"):
        find_bing_dir(None, allow_download=False)


@pytest.mark.parametrize("mode", ["luma", "gray"])
def test_equalised_bing_boxes_ignore_a_monotonic_change_of_light(bing_dir, mini_dir, mode):
    """Histogram equalisation maps v and 2v to the same levels, so BING on an equalised input
    proposes the same boxes for a dim image and a brighter one; on the raw input it does not."""
    bing = BingProposer(bing_dir)
    gray = cv2.cvtColor(cv2.imread(str(mini_dir / "day" / "0.jpg")), cv2.COLOR_BGR2GRAY)
    dim = cv2.resize(gray, (320, 180), interpolation=cv2.INTER_AREA) // 2   # no resize inside propose
    bright = dim * 2                                                          # values 0..254, none merged
    equalised = ProposalConfig(equalize=mode)
    np.testing.assert_array_equal(propose(dim, equalised, bing), propose(bright, equalised, bing))
    assert not np.array_equal(propose(dim, ProposalConfig(), bing), propose(bright, ProposalConfig(), bing))


def test_equalized_bgr_keeps_the_colour_in_luma_mode():
    bgr = np.zeros((8, 8, 3), np.uint8)
    bgr[:4] = (10, 20, 60)      # a dim red-brown half
    bgr[4:] = (30, 30, 30)      # a dim gray half
    assert equalized_bgr(bgr, "off") is bgr
    gray = equalized_bgr(bgr, "gray")
    assert (gray[..., 0] == gray[..., 1]).all() and (gray[..., 1] == gray[..., 2]).all()
    assert gray.max() == 255                  # the brighter half takes the top level
    luma = equalized_bgr(bgr, "luma")
    assert luma[0, 0, 2] > luma[0, 0, 1] > luma[0, 0, 0]     # still reddest in red
    assert abs(int(luma[7, 0, 0]) - int(luma[7, 0, 2])) <= 2  # the gray half stays gray
    assert luma.mean() > 3 * bgr.mean()
