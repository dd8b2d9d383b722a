"""Reading image files into the arrays the pipeline accepts, with one documented error type."""
from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from calc_core.data import IMAGE_SUFFIXES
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


def natural_key(name: str | os.PathLike) -> tuple:
    """Sort key that orders digit runs by value, so "img2" < "img10" (case-insensitive).

    Splitting on digit runs always yields text at even and numbers at odd positions, so keys of
    different names compare element by element without mixing str and int.
    """
    text = str(name)
    parts = re.split(r"(\d+)", text)
    return tuple(int(p) if i % 2 else p.casefold() for i, p in enumerate(parts)), text


def list_images(directory: str | os.PathLike) -> list[Path]:
    """Image files directly in ``directory``, in natural order ("2.jpg" before "10.jpg"): the
    order of a camera's frames, used by ``db add``, ``loops`` and every evaluation set.

    Hidden files are skipped: archives made on macOS carry "._name.jpg" metadata files that
    would otherwise shift every index by one.
    """
    directory = Path(directory)
    if not directory.is_dir():
        if directory.exists():
            raise NotADirectoryError(f"expected a folder of images, but {directory} is a file")
        raise FileNotFoundError(f"image folder {directory} does not exist")
    images = [p for p in directory.iterdir()
              if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")]
    return sorted(images, key=lambda p: natural_key(p.name))
