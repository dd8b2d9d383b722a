"""Image preprocessing shared by CALC, the HOG baseline and training: one place, one behaviour."""
from __future__ import annotations

from typing import Literal, Union

import cv2
import numpy as np

from .model import INPUT_HEIGHT, INPUT_WIDTH


class InvalidImageError(ValueError):
    """An image that cannot be used: unreadable, empty, or of an unsupported type or shape.

    Re-exported as ``landmarks.InvalidImageError``; the message names the file or the problem.
    """


def _check_array(image: np.ndarray, name: str) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise InvalidImageError(f"{name}: expected a numpy array, got {type(image).__name__}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
        raise InvalidImageError(f"{name}: unsupported shape {image.shape}; expected HxW, HxWx3 or HxWx4")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise InvalidImageError(f"{name}: empty image of shape {image.shape}")
    return image


def to_uint8(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Keep the channels, convert uint16 (top 8 bits) or float in [0, 1] to uint8."""
    image = _check_array(image, name)
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        return (image >> 8).astype(np.uint8)
    if image.dtype in (np.float32, np.float64):
        if not np.isfinite(image).all():
            raise InvalidImageError(f"{name}: float image contains NaN or infinity")
        # one rule, no guessing: float images lie in [0, 1] (a 0..255 float image clipped to
        # white silently; small rounding outside the range is tolerated)
        lo, hi = float(image.min(initial=0.0)), float(image.max(initial=0.0))
        if lo < -1e-3 or hi > 1 + 1e-3:
            raise InvalidImageError(f"{name}: float image values span [{lo:.4g}, {hi:.4g}]; float images must lie "
                                    f"in [0, 1] (divide a 0..255 array by 255 or pass uint8; save a float image file "
                                    f"scaled to [0, 1], or as 8- or 16-bit)")
        return np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
    raise InvalidImageError(f"{name}: unsupported dtype {image.dtype}; expected uint8, uint16 or float")


def to_gray(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Any supported array (gray, 1/3/4-channel BGR(A), uint8/uint16/float in [0,1]) -> uint8 gray."""
    image = to_uint8(image, name)
    if image.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        image = cv2.cvtColor(np.ascontiguousarray(image), code)
    return np.ascontiguousarray(image)


def resize(gray: np.ndarray, width: int = INPUT_WIDTH, height: int = INPUT_HEIGHT) -> np.ndarray:
    """Area interpolation when shrinking (no aliasing), cubic when enlarging."""
    h, w = gray.shape[:2]
    if (w, h) == (width, height):
        return gray
    interp = cv2.INTER_AREA if (w >= width and h >= height) else cv2.INTER_CUBIC
    return cv2.resize(gray, (width, height), interpolation=interp)


# how an encoder equalises its gray input, stored with its weights: False (not at all), True (global
# histogram equalisation) or "clahe" (contrast-limited adaptive equalisation over an 8x8 grid of
# tiles, then the global one: dark and bright parts of one image each get their full contrast)
Equalize = Union[bool, Literal["clahe"]]
CLAHE_CLIP_LIMIT, CLAHE_TILES = 2.0, (8, 8)


def check_equalize(value, where: str = "equalize") -> Equalize:
    """``value`` if it is one of the three equalisations, else a ValueError naming ``where``."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if value == "clahe":
        return "clahe"
    raise ValueError(f"{where} must be true, false or 'clahe', got {value!r}")


def equalize_gray(gray: np.ndarray, equalize: Equalize) -> np.ndarray:
    """A uint8 gray image equalised as ``equalize`` says (see :data:`Equalize`)."""
    if not equalize:
        return gray
    if equalize == "clahe":   # a fresh object per call: one object's buffers are not safe to share between threads
        gray = cv2.createCLAHE(clipLimit=CLAHE_CLIP_LIMIT, tileGridSize=CLAHE_TILES).apply(gray)
    return cv2.equalizeHist(gray)


def prepare(image: np.ndarray, equalize: Equalize, name: str = "image") -> np.ndarray:
    """Gray -> optional equalisation (on the full image) -> 120x160 uint8."""
    return resize(equalize_gray(to_gray(image, name), equalize))


def to_tensor_batch(images_120x160: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """Stack 120x160 uint8 images into an (N, 1, 120, 160) float32 array in [0, 1]."""
    arr = np.asarray(images_120x160, dtype=np.float32).reshape(-1, 1, INPUT_HEIGHT, INPUT_WIDTH)
    return arr * np.float32(1.0 / 255.0)
