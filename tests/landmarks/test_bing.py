"""landmarks.bing: hand-made inputs with known answers, and bit-for-bit parity with OpenCV's binding."""
import dataclasses
import shutil

import cv2
import numpy as np
import pytest

from landmarks.bing import (COLOUR_SPACES, BingModelFileError, binary_approximation, bing_boxes, bing_windows,
                            gradient_magnitude, load_model, non_maximum_suppression, window_scores)
from landmarks.proposals import working_image


def greedy_nms_reference(scores, radius=2, max_keep=250):
    """OpenCV's nonMaxSup written plainly: best first (ties: later raster index first)."""
    h, w = scores.shape
    order = sorted(range(h * w), key=lambda k: (scores.flat[k], k), reverse=True)
    free = np.ones((h, w), bool)
    kept = []
    for k in order:
        r, c = divmod(k, w)
        if free[r, c]:
            kept.append((r, c))
            free[max(r - radius, 0):r + radius + 1, max(c - radius, 0):c + radius + 1] = False
            if len(kept) >= max_keep:
                break
    return kept


def test_nms_by_hand():
    s = np.zeros((1, 7), np.float32)
    s[0] = [1, 5, 2, 0, 3, 9, 4]
    rows, cols = non_maximum_suppression(s)
    # 9 at col 5 drops cols 3..6; 5 at col 1 drops 0..3; nothing else survives
    assert cols.tolist() == [5, 1] and rows.tolist() == [0, 0]
    rows, cols = non_maximum_suppression(s, max_keep=1)
    assert cols.tolist() == [5]
    # a plateau: the later raster index wins, as OpenCV's descending sort of (score, index) does
    rows, cols = non_maximum_suppression(np.ones((1, 3), np.float32))
    assert cols.tolist() == [2]


def test_nms_equals_the_plain_greedy_pass():
    rng = np.random.default_rng(0)
    for shape, levels, keep in [((15, 40), 5, 250), ((30, 30), 1000, 20), ((1, 1), 3, 5), ((9, 200), 2, 250)]:
        s = rng.integers(0, levels, shape).astype(np.float32)   # few levels: many ties
        rows, cols = non_maximum_suppression(s, max_keep=keep)
        assert list(zip(rows.tolist(), cols.tolist())) == greedy_nms_reference(s, max_keep=keep)


def test_binary_approximation_is_exact_for_a_two_level_filter():
    signs = np.where(np.arange(64) % 3 == 0, 1.0, -1.0).astype(np.float32)
    filt = (0.25 * signs).reshape(8, 8)
    s, c = binary_approximation(filt)
    np.testing.assert_array_equal(s[0].reshape(-1), signs)
    assert c[0] == np.float32(0.25) and c[1] == 0
    # for a general filter the two terms reduce the error
    f = np.random.default_rng(1).standard_normal((8, 8)).astype(np.float32)
    s, c = binary_approximation(f)
    one = c[0] * s[0]
    assert np.abs(f - one - c[1] * s[1]).sum() < np.abs(f - one).sum() < np.abs(f).sum()


def test_gradient_magnitude_by_hand():
    bgr = np.zeros((3, 4, 3), np.uint8)
    bgr[:, 2:, 2] = 100                       # a vertical red edge between columns 1 and 2
    mag = gradient_magnitude(bgr, "MAXBGR")
    # inner columns: |I(x+1) - I(x-1)|; border columns: twice the one-sided difference
    np.testing.assert_array_equal(mag, [[0, 100, 100, 0]] * 3)
    gray = gradient_magnitude(bgr, "I")
    g = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)[0, 2]
    np.testing.assert_array_equal(gray, [[0, g, g, 0]] * 3)
    big = np.zeros((3, 3, 3), np.uint8)
    big[:, 1:] = 255
    big[1:, :] = 255
    assert gradient_magnitude(big, "MAXBGR").max() == 255    # |gx| + |gy| saturates
    with pytest.raises(ValueError, match="colour space"):
        gradient_magnitude(bgr, "LAB")


def test_window_scores_match_brute_force(bing_dir):
    model = load_model(bing_dir, "MAXBGR")
    mag = np.random.default_rng(2).integers(0, 256, (12, 20)).astype(np.uint8)
    scores = window_scores(mag, model)
    assert scores.shape == (5, 13) and scores.dtype == np.float32
    q = (mag >> 4).astype(np.int64)
    for y, x in [(0, 0), (4, 12), (2, 7)]:
        a = [int((sign.astype(np.int64) * q[y:y + 8, x:x + 8]).sum()) for sign in model.signs]
        assert scores[y, x] == np.float32(model.coeffs[0] * np.float32(a[0])) + np.float32(model.coeffs[1] * np.float32(a[1]))


def test_model_loading_and_its_errors(bing_dir, tmp_path):
    model = load_model(bing_dir, "MAXBGR")
    assert model.sizes.shape[1] == 2 and model.calibration.shape == (len(model.sizes), 2)
    assert set(np.unique(model.sizes)) <= {16, 32, 64, 128, 256, 512}
    with pytest.raises(ValueError, match="colour space"):
        load_model(bing_dir, "RGB")
    with pytest.raises(BingModelFileError, match="ObjNessB2W8HSV.wS1.yml.gz not found"):
        load_model(tmp_path, "HSV")
    for name in ("wS1", "idx", "wS2"):
        shutil.copy(bing_dir / f"ObjNessB2W8I.{name}.yml.gz", tmp_path)
    (tmp_path / "ObjNessB2W8I.wS2.yml.gz").write_bytes(b"not a model")
    with pytest.raises(BingModelFileError, match="wS2"):
        load_model(tmp_path, "I")


def test_boxes_are_in_the_image_and_ranked(bing_dir, mini_dir):
    img = cv2.imread(str(mini_dir / "day" / "0.jpg"))
    small, _ = working_image(img, 320)
    model = load_model(bing_dir, "MAXBGR")
    boxes, objectness = bing_windows(small, model)
    h, w = small.shape[:2]
    assert boxes.dtype == np.int32 and len(boxes) == len(objectness) > 1000
    assert (boxes[:, :2] >= 0).all() and (boxes[:, 2] <= w).all() and (boxes[:, 3] <= h).all()
    assert (boxes[:, 2:] > boxes[:, :2]).all()
    ranked = bing_boxes(small, model)
    assert sorted(map(tuple, ranked)) == sorted(map(tuple, boxes))
    # skipping small window sizes = a model trained without them: the same boxes, same order
    skipped = bing_boxes(small, model, min_side=40)
    keep = np.minimum(model.sizes, [w, h]).min(axis=1) >= 40
    assert 0 < keep.sum() < len(keep)
    without = dataclasses.replace(model, sizes=model.sizes[keep], calibration=model.calibration[keep])
    np.testing.assert_array_equal(skipped, bing_boxes(small, without))
    assert len(skipped) < len(ranked)


@pytest.mark.parametrize("which", ["day/0.jpg", "night/3.jpg"])
def test_same_boxes_in_the_same_order_as_opencv(bing_dir, mini_dir, tmp_path, capfd, which):
    """Our windows, ranked per colour space and concatenated, are the binding's output exactly."""
    small, _ = working_image(cv2.imread(str(mini_dir / which)), 320)
    small = np.ascontiguousarray(small)
    ref = cv2.saliency.ObjectnessBING_create()
    ref.setTrainingPath(str(bing_dir))
    ref.setBBResDir(str(tmp_path))
    ok, expected = ref.computeSaliency(small)
    capfd.readouterr()                                   # the binding printf()s timings
    expected = np.asarray(expected, np.int32).reshape(-1, 4).copy()
    expected[:, :2] -= 1                                 # its min corner is 1-based
    ours = np.concatenate([bing_boxes(small, load_model(bing_dir, c)) for c in COLOUR_SPACES])
    assert ok and ours.shape == expected.shape
    np.testing.assert_array_equal(ours, expected)
