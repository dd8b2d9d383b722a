import cv2
import numpy as np
import pytest

from calc_core import hog_descriptor
from calc_core.hog import hog_of_prepared
from calc_core.warp import image_corners, photometric_change, random_corner_points, random_homography


def test_hog_has_3648_values_on_160x120(mini_dir):
    img = cv2.imread(str(mini_dir / "day" / "0.jpg"))
    d = hog_descriptor(img)
    assert d.shape == (3648,) and d.dtype == np.float32
    assert np.linalg.norm(d) == pytest.approx(1.0, abs=1e-5)
    assert hog_of_prepared(np.zeros((120, 160), np.uint8)).shape == (3648,)


def test_hog_of_any_size_is_the_same_length():
    for shape in [(8, 8), (480, 640, 3), (1000, 50)]:
        assert hog_descriptor(np.random.default_rng(0).integers(0, 255, shape, dtype=np.uint8)).shape == (3648,)


@pytest.mark.parametrize("seed", range(5))
def test_random_points_lie_in_their_corner_boxes(seed):
    w, h = 160, 120
    p = random_corner_points(w, h, np.random.default_rng(seed))
    boxes = [((0, w / 4), (0, h / 4)), ((3 * w / 4, w), (0, h / 4)), ((3 * w / 4, w), (3 * h / 4, h)),
             ((0, w / 4), (3 * h / 4, h))]
    for (x, y), ((x0, x1), (y0, y1)) in zip(p, boxes):
        assert x0 <= x <= x1 and y0 <= y <= y1


@pytest.mark.parametrize("seed", range(5))
def test_homography_maps_the_sampled_points_to_the_corners(seed):
    w, h = 160, 120
    rng = np.random.default_rng(seed)
    pts = random_corner_points(w, h, np.random.default_rng(seed))
    H = random_homography(w, h, rng)  # same rng state as pts: the same four points
    mapped = cv2.perspectiveTransform(pts[None], H)[0]
    np.testing.assert_allclose(mapped, image_corners(w, h), atol=1e-3)


def test_photometric_change_keeps_shape_and_dtype_and_changes_values():
    img = np.tile(np.arange(160, dtype=np.uint8), (120, 1))
    out = photometric_change(img, np.random.default_rng(0), strength=1.0)
    assert out.shape == img.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - img).mean() > 1
