"""Random homographies (CALC Algorithm 1) and photometric changes."""
from __future__ import annotations

import cv2
import numpy as np


def random_corner_points(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """One random point inside each W/4 x H/4 corner box, order TL, TR, BR, BL; float32 (4, 2)."""
    bw, bh = width / 4.0, height / 4.0
    u = rng.random((4, 2))
    tl = (u[0, 0] * bw, u[0, 1] * bh)
    tr = (width - u[1, 0] * bw, u[1, 1] * bh)
    br = (width - u[2, 0] * bw, height - u[2, 1] * bh)
    bl = (u[3, 0] * bw, height - u[3, 1] * bh)
    return np.array([tl, tr, br, bl], dtype=np.float32)


def image_corners(width: int, height: int) -> np.ndarray:
    return np.array([(0, 0), (width, 0), (width, height), (0, height)], dtype=np.float32)


def random_homography(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """The homography mapping four random corner-box points onto the image corners."""
    src = random_corner_points(width, height, rng)
    return cv2.getPerspectiveTransform(src, image_corners(width, height))


def random_warp(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = image.shape[:2]
    H = random_homography(w, h, rng)
    return cv2.warpPerspective(image, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def photometric_change(gray: np.ndarray, rng: np.random.Generator, strength: float = 1.0,
                       noise_sigma: float = 0.0) -> np.ndarray:
    """Random gamma, contrast and brightness (and optional Gaussian noise) on a uint8 image.

    ``strength`` 1.0 spans gamma 0.4-2.5, contrast 0.5-1.5 and brightness -60..60 grey levels:
    a day/dusk/night-like change of the global tone curve.
    """
    x = gray.astype(np.float32) / 255.0
    gamma = float(np.exp(rng.uniform(-0.92, 0.92) * strength))
    contrast = float(1.0 + rng.uniform(-0.5, 0.5) * strength)
    brightness = float(rng.uniform(-60, 60) * strength / 255.0)
    x = np.power(x, gamma)
    x = (x - 0.5) * contrast + 0.5 + brightness
    if noise_sigma > 0:
        x = x + rng.normal(0.0, noise_sigma, x.shape).astype(np.float32)
    return np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)
