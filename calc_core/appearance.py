"""Appearance changes for training that look like real condition change, not a global tone curve.

Each change is a small function ``(gray uint8 HxW, rng) -> gray uint8 HxW``; training applies each
named change to the encoder's input view with a probability (``TrainConfig.appearance`` and
``appearance_p``). What each one imitates:

* ``tone_curve``   a random smooth tone curve that need not be monotonic: surfaces swap
  brightness order between conditions (a bright sky goes black at night, lit windows glow).
* ``illumination`` a smooth random gain field and a soft cast shadow: light that varies in space.
* ``night``        low light: strong darkening, sensor noise, and glare around a few bright lamps.
* ``haze``         contrast falling towards a veiling light, stronger towards the top (distance).
* ``blur``         defocus or motion blur.
* ``jpeg``         compression artefacts at low quality.
* ``occlusion``    a few rectangles of flat or noisy clutter covering parts of the view.

``color_gray`` (random colour-to-gray projections: foliage and snow change luminance between
seasons differently in each channel) works on colour views, so it lives in :func:`to_gray_random`.
"""
from __future__ import annotations

from typing import Callable

import cv2
import numpy as np

Change = Callable[[np.ndarray, np.random.Generator], np.ndarray]


def _to01(gray: np.ndarray) -> np.ndarray:
    return gray.astype(np.float32) * np.float32(1.0 / 255.0)


def _to_uint8(x: np.ndarray) -> np.ndarray:
    return np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _smooth_field(shape: tuple[int, int], rng: np.random.Generator, cells: tuple[int, int] = (3, 4)) -> np.ndarray:
    """A smooth random field in roughly [-1, 1]: a few random values upsampled bicubically."""
    coarse = rng.uniform(-1.0, 1.0, cells).astype(np.float32)
    return cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def tone_curve(gray: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random piecewise-linear curve through 5 knots; half the time monotonic, else free."""
    knots = rng.uniform(0.0, 1.0, 5)
    if rng.random() < 0.5:
        knots.sort()
    lut = np.interp(np.arange(256) / 255.0, np.linspace(0, 1, 5), knots)
    return _to_uint8(lut.astype(np.float32))[gray]


def illumination(gray: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = gray.shape
    gain = np.exp(0.7 * _smooth_field((h, w), rng))
    # a soft-edged shadow on one side of a random line
    angle = rng.uniform(0, np.pi)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    side = (xx - rng.uniform(0, w)) * np.cos(angle) + (yy - rng.uniform(0, h)) * np.sin(angle)
    edge = max(w, h) * rng.uniform(0.01, 0.1)
    shadow = 1.0 - rng.uniform(0.3, 0.7) / (1.0 + np.exp(-side / edge))
    return _to_uint8(_to01(gray) * gain * shadow)


def night(gray: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = gray.shape
    x = np.power(_to01(gray), rng.uniform(1.5, 3.5)) * rng.uniform(0.15, 0.6)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    for _ in range(rng.integers(0, 7)):  # lamps: a bright core with a wide glare
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(1.5, 8.0)
        d2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (r * r)
        x += rng.uniform(0.5, 1.0) * np.exp(-d2) + rng.uniform(0.05, 0.3) * np.exp(-d2 / 16.0)
    x += rng.normal(0.0, rng.uniform(0.01, 0.06), x.shape).astype(np.float32)
    return _to_uint8(x)


def haze(gray: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = gray.shape
    depth = np.linspace(1.0, 0.0, h, dtype=np.float32)[:, None] * np.ones((1, w), np.float32)
    t = np.exp(-rng.uniform(0.3, 1.5) * (0.3 + depth))       # transmission, lowest at the top
    veil = rng.uniform(0.5, 1.0)
    return _to_uint8(_to01(gray) * t + veil * (1.0 - t))


def blur(gray: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    if rng.random() < 0.5:
        return cv2.GaussianBlur(gray, (0, 0), rng.uniform(0.5, 2.0))
    length = int(rng.integers(3, 10))
    kernel = np.zeros((length, length), np.float32)
    kernel[length // 2, :] = 1.0 / length
    rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), rng.uniform(0, 180), 1.0)
    kernel = cv2.warpAffine(kernel, rot, (length, length))
    return cv2.filter2D(gray, -1, kernel / max(kernel.sum(), 1e-6))


def jpeg(gray: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", gray, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(8, 50))])
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if ok else gray


def occlusion(gray: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    out = gray.copy()
    h, w = gray.shape
    for _ in range(rng.integers(1, 4)):
        bh, bw = int(h * rng.uniform(0.15, 0.45)), int(w * rng.uniform(0.15, 0.45))
        y, x = int(rng.integers(0, h - bh + 1)), int(rng.integers(0, w - bw + 1))
        if rng.random() < 0.5:
            out[y:y + bh, x:x + bw] = rng.integers(0, 256)
        else:
            out[y:y + bh, x:x + bw] = rng.integers(0, 256, (bh, bw))
    return out


CHANGES: dict[str, Change] = {"tone_curve": tone_curve, "illumination": illumination, "night": night,
                              "haze": haze, "blur": blur, "jpeg": jpeg, "occlusion": occlusion}
NAMES = tuple(CHANGES) + ("color_gray",)


def apply_changes(gray: np.ndarray, rng: np.random.Generator, names: tuple[str, ...], p: float) -> np.ndarray:
    """Each named change (in :data:`CHANGES` order) applied with probability ``p``."""
    for name, change in CHANGES.items():
        if name in names and rng.random() < p:
            gray = change(gray, rng)
    return gray


def to_gray_random(bgr: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Gray as a random convex mix of the B, G, R channels (Dirichlet(1, 1, 1) weights)."""
    weights = rng.dirichlet(np.ones(3)).astype(np.float32)
    return _to_uint8(_to01(bgr) @ weights)
