"""Step 2: crops — cut each landmark box out of the (equalised) full-resolution grayscale image
and resize it to CALC's 120x160 input, ready for one batched forward."""
from __future__ import annotations

import numpy as np

from calc_core.model import INPUT_HEIGHT, INPUT_WIDTH
from calc_core.preprocess import resize

CALC_ASPECT = INPUT_WIDTH / INPUT_HEIGHT  # 4:3


def expand_to_aspect(boxes: np.ndarray, width: int, height: int, aspect: float = CALC_ASPECT) -> np.ndarray:
    """Grow each box around its centre to the given width/height ratio, shifted to stay inside
    the image where it fits (a box that cannot fit is clipped)."""
    b = np.asarray(boxes, np.float32).reshape(-1, 4).copy()
    w, h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    new_w = np.maximum(w, h * aspect)
    new_h = np.maximum(h, w / aspect)
    cx, cy = (b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2
    x0 = np.clip(cx - new_w / 2, 0, np.maximum(width - new_w, 0))
    y0 = np.clip(cy - new_h / 2, 0, np.maximum(height - new_h, 0))
    return np.stack([x0, y0, np.minimum(x0 + new_w, width), np.minimum(y0 + new_h, height)], 1)


def integer_boxes(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """Round boxes to pixel indices inside the image, each at least 1x1."""
    b = np.round(np.asarray(boxes, np.float64).reshape(-1, 4)).astype(np.int64)
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, width)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, height)
    b[:, 0] = np.minimum(b[:, 0], width - 1)
    b[:, 1] = np.minimum(b[:, 1], height - 1)
    b[:, 2] = np.maximum(b[:, 2], b[:, 0] + 1)
    b[:, 3] = np.maximum(b[:, 3], b[:, 1] + 1)
    return b


def crop_landmarks(gray: np.ndarray, boxes: np.ndarray, aspect: str = "stretch") -> np.ndarray:
    """(N, 120, 160) uint8 CALC inputs, one per box, from a full-resolution uint8 gray image."""
    h, w = gray.shape[:2]
    if aspect == "expand":
        boxes = expand_to_aspect(boxes, w, h)
    ib = integer_boxes(boxes, w, h)
    out = np.empty((len(ib), INPUT_HEIGHT, INPUT_WIDTH), np.uint8)
    for k, (x0, y0, x1, y1) in enumerate(ib):
        out[k] = resize(gray[y0:y1, x0:x1])
    return out
