"""Training photos: loading, the held-back split, and homography-pair sampling (Algorithm 1)."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .hog import hog_of_prepared
from .model import INPUT_HEIGHT, INPUT_WIDTH
from .warp import photometric_change, random_warp

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp"}


def list_images(root: str | Path) -> list[Path]:
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"training image folder not found: {root}")
    return sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def is_held_out(path: Path, root: Path, fraction: float) -> bool:
    """Stable split by a hash of the relative path, so it never depends on listing order."""
    key = str(path.relative_to(root)).replace("\\", "/").encode()
    return int.from_bytes(hashlib.sha1(key).digest()[:4], "big") / 2**32 < fraction


def split_images(root: str | Path, held_out_fraction: float) -> tuple[list[Path], list[Path]]:
    root = Path(root)
    paths = list_images(root)
    held = [p for p in paths if is_held_out(p, root, held_out_fraction)]
    train = [p for p in paths if not is_held_out(p, root, held_out_fraction)]
    return train, held


def load_gray(paths: list[Path], max_side: int) -> list[np.ndarray]:
    """Grayscale photos, shrunk so the longer side is at most ``max_side`` (keeps memory small)."""
    out = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            continue
        s = max_side / max(img.shape)
        if s < 1:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        out.append(img)
    return out


def random_view(gray: np.ndarray, rng: np.random.Generator, min_scale: float, flip: bool) -> np.ndarray:
    """A random 4:3 crop (area fraction in [min_scale, 1]), optional mirror, resized to 160x120."""
    h, w = gray.shape
    aspect = INPUT_WIDTH / INPUT_HEIGHT
    scale = np.sqrt(rng.uniform(min_scale, 1.0))
    cw = min(w, h * aspect) * scale
    ch = cw / aspect
    x0 = rng.uniform(0, w - cw)
    y0 = rng.uniform(0, h - ch)
    crop = gray[int(y0):int(y0 + ch), int(x0):int(x0 + cw)]
    if flip and rng.random() < 0.5:
        crop = crop[:, ::-1]
    interp = cv2.INTER_AREA if crop.shape[1] >= INPUT_WIDTH else cv2.INTER_CUBIC
    return cv2.resize(np.ascontiguousarray(crop), (INPUT_WIDTH, INPUT_HEIGHT), interpolation=interp)


@dataclass
class PairBatch:
    inputs: np.ndarray   # (N, 1, 120, 160) float32 in [0,1]: the view the encoder sees
    others: np.ndarray   # (N, 1, 120, 160) float32: the other view (for the contrastive term)
    targets: np.ndarray  # (N, 3648) float32: HOG of the other view


def sample_pair(gray: np.ndarray, rng: np.random.Generator, *, equalize: bool, min_scale: float,
                flip: bool, photometric: float, noise_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """(input view, other view), both 120x160 uint8. The HOG target is taken on the other view."""
    base = random_view(gray, rng, min_scale, flip) if min_scale < 1.0 or flip else \
        cv2.resize(gray, (INPUT_WIDTH, INPUT_HEIGHT), interpolation=cv2.INTER_AREA)
    warped = random_warp(base, rng)
    a, b = (base, warped) if rng.random() < 0.5 else (warped, base)
    if photometric > 0 or noise_sigma > 0:
        a = photometric_change(a, rng, photometric, noise_sigma)
    if equalize:
        a, b = cv2.equalizeHist(a), cv2.equalizeHist(b)
    return a, b


def sample_batch(images: list[np.ndarray], batch_size: int, rng: np.random.Generator, *,
                 equalize: bool, min_scale: float, flip: bool, photometric: float,
                 noise_sigma: float, other_photometric: float = 0.0) -> PairBatch:
    idx = rng.integers(0, len(images), batch_size)
    ins, others, targets = [], [], []
    for i in idx:
        a, b = sample_pair(images[i], rng, equalize=equalize, min_scale=min_scale, flip=flip,
                           photometric=photometric, noise_sigma=noise_sigma)
        targets.append(hog_of_prepared(b))  # HOG target from the clean other view
        if other_photometric > 0:
            b = photometric_change(b, rng, other_photometric, noise_sigma)
            if equalize:
                b = cv2.equalizeHist(b)
        ins.append(a)
        others.append(b)
    to01 = np.float32(1.0 / 255.0)
    return PairBatch(
        inputs=np.stack(ins)[:, None].astype(np.float32) * to01,
        others=np.stack(others)[:, None].astype(np.float32) * to01,
        targets=np.stack(targets).astype(np.float32),
    )
