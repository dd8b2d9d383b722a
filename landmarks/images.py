"""Reading image files into the arrays the pipeline accepts, with one documented error type."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from calc_core.files import unreadable_reason
from calc_core.preprocess import InvalidImageError, to_uint8

MAX_PIXELS = 200_000_000  # refuse absurd sizes (decompression bombs); calc_core sets OpenCV's own cap
MAX_FILE_BYTES = 512 * 2**20   # no image file of a camera comes near this


def decode_image(data: bytes, name: str = "image") -> np.ndarray:
    """Encoded bytes -> uint8 gray (H, W), BGR (H, W, 3) or BGRA (H, W, 4).

    16-bit images keep their top 8 bits; palette images arrive expanded to BGR(A).
    Raises InvalidImageError naming ``name`` for anything OpenCV cannot decode.
    """
    if not data:
        raise InvalidImageError(f"{name}: empty file")
    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        image = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise InvalidImageError(f"{name}: cannot decode image ({exc.msg.strip() if hasattr(exc, 'msg') else exc})") from None
    if image is None or image.size == 0:
        raise InvalidImageError(f"{name}: not a readable image (unknown format, truncated or corrupt)")
    if image.shape[0] * image.shape[1] > MAX_PIXELS:
        raise InvalidImageError(f"{name}: {image.shape[1]}x{image.shape[0]} pixels exceeds the {MAX_PIXELS:,} limit")
    if image.ndim == 3 and image.shape[2] == 2:  # gray + alpha
        image = image[:, :, 0]
    return to_uint8(image, name)


def load_image(path: str | Path) -> np.ndarray:
    """Read an image file; raises InvalidImageError naming the file when it is missing or bad."""
    path = Path(path)
    try:
        problem = unreadable_reason(path, MAX_FILE_BYTES)
        if problem:
            raise InvalidImageError(f"{path}: {problem}")
        data = path.read_bytes()
    except OSError as exc:
        raise InvalidImageError(f"{path}: cannot read file ({exc.strerror or exc})") from None
    return decode_image(data, str(path))
