"""Appearance changes for training (calc_core.appearance) and proposal-like training crops."""
import numpy as np
import pytest

from calc_core import appearance
from calc_core.config import ConfigError, from_dict
from calc_core.data import random_box, random_view, sample_batch
from calc_core.train import TrainConfig


def _textured(seed=0, h=120, w=160):
    rng = np.random.default_rng(seed)
    img = np.full((h, w), 128, np.uint8)
    for _ in range(15):
        y, x = rng.integers(0, h - 20), rng.integers(0, w - 20)
        img[y:y + rng.integers(5, 40), x:x + rng.integers(5, 60)] = rng.integers(20, 235)
    return img


@pytest.mark.parametrize("name", sorted(appearance.CHANGES))
def test_each_change_keeps_type_and_shape_is_seeded_and_changes_the_image(name):
    img = _textured()
    change = appearance.CHANGES[name]
    a = change(img, np.random.default_rng(3))
    b = change(img, np.random.default_rng(3))
    assert a.dtype == np.uint8 and a.shape == img.shape
    np.testing.assert_array_equal(a, b)
    changed = [not np.array_equal(change(img, np.random.default_rng(s)), img) for s in range(5)]
    assert any(changed), f"{name} never changed the image"


def test_probability_zero_is_the_identity_and_one_applies_the_named_change():
    img = _textured(1)
    np.testing.assert_array_equal(appearance.apply_changes(img, np.random.default_rng(0), appearance.NAMES, 0.0), img)
    # p = 1 with a single name: exactly that change, after the one draw that decided to apply it
    rng = np.random.default_rng(5)
    rng.random()
    expected = appearance.jpeg(img, rng)
    np.testing.assert_array_equal(appearance.apply_changes(img, np.random.default_rng(5), ("jpeg",), 1.0), expected)


def test_tone_curve_maps_equal_pixels_to_equal_values():
    img = np.repeat(np.arange(0, 256, 16, dtype=np.uint8)[None], 4, axis=0)
    out = appearance.tone_curve(img, np.random.default_rng(0))
    assert (out == out[0]).all()          # a per-level lookup: rows stay identical


def test_night_darkens_a_bright_scene_in_most_draws():
    img = np.full((120, 160), 200, np.uint8)
    darker = [appearance.night(img, np.random.default_rng(s)).mean() < 150 for s in range(20)]
    assert sum(darker) >= 15


def test_occlusion_leaves_most_of_the_image_alone():
    img = _textured(2)
    out = appearance.occlusion(img, np.random.default_rng(0))
    frac = (out != img).mean()
    assert 0 < frac < 0.7


def test_random_gray_mix_lies_between_the_channels():
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (30, 40, 3)).astype(np.uint8)
    g = appearance.to_gray_random(bgr, np.random.default_rng(1)).astype(int)
    lo, hi = bgr.min(2).astype(int), bgr.max(2).astype(int)
    assert (g >= lo - 1).all() and (g <= hi + 1).all()


def test_random_boxes_obey_the_proposal_filter():
    rng = np.random.default_rng(0)
    for _ in range(300):
        x0, y0, bw, bh = random_box(320, 240, rng)
        assert bw >= 24 - 1e-9 and bh >= 24 - 1e-9          # 10 % of the shorter side
        assert bw * bh <= 0.8 * 320 * 240 + 1e-6
        assert 0.25 - 1e-9 <= bw / bh <= 4 + 1e-9
        assert x0 >= 0 and y0 >= 0 and x0 + bw <= 320 + 1e-6 and y0 + bh <= 240 + 1e-6


def test_box_crop_views_are_stretched_to_the_network_input():
    img = _textured(3, 240, 320)
    v = random_view(img, np.random.default_rng(0), 1.0, False, box_crops=1.0)
    assert v.shape == (120, 160) and v.dtype == np.uint8


def test_colour_photos_with_random_gray_make_batches():
    rng = np.random.default_rng(0)
    photos = [rng.integers(0, 256, (240, 320, 3)).astype(np.uint8) for _ in range(3)]
    b = sample_batch(photos, 4, np.random.default_rng(0), equalize=True, min_scale=0.5, flip=True,
                     photometric=0.3, noise_sigma=0.0, box_crops=0.5, appearance=appearance.NAMES,
                     appearance_p=1.0)
    assert b.inputs.shape == (4, 1, 120, 160) and b.targets.shape == (4, 3648)


def test_config_names_a_wrong_appearance_change():
    with pytest.raises(ConfigError, match="snow"):
        from_dict(TrainConfig, {"appearance": ["night", "snow"]})
    with pytest.raises(ConfigError, match="box_crops"):
        from_dict(TrainConfig, {"box_crops": 1.5})
