"""The 3,648-D HOG descriptor: CALC's training target and a baseline place descriptor."""
from __future__ import annotations

import cv2
import numpy as np

from .model import HOG_DIM
from .preprocess import prepare

# window 16x32... on the 160x120 image: 9 x 4 blocks of 16x16 (8x8 stride on 16x32 windows)
# give exactly 3,648 floats, the size of CALC's decoder output.
_HOG_ARGS = ((16, 32), (16, 16), (16, 16), (8, 8), 2)


def _hog():
    return cv2.HOGDescriptor(*_HOG_ARGS)


_HOG = _hog()


def hog_of_prepared(gray_120x160: np.ndarray) -> np.ndarray:
    """HOG of an already prepared 120x160 uint8 image, float32 (3648,)."""
    out = _HOG.compute(gray_120x160).reshape(-1)
    assert out.size == HOG_DIM, out.size
    return out


def hog_descriptor(image: np.ndarray, equalize: bool = False, normalize: bool = True) -> np.ndarray:
    """HOG baseline of any image, with the same preprocessing as CALC; L2-normalised by default."""
    d = hog_of_prepared(prepare(image, equalize)).astype(np.float32)
    if normalize:
        n = float(np.linalg.norm(d))
        d = d / n if n > 0 else d
    return d
