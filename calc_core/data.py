"""Training photos: loading, the held-back split, and homography-pair sampling (Algorithm 1)."""
from __future__ import annotations

import hashlib
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .appearance import apply_changes, to_gray_random
from .hog import hog_of_prepared
from .model import INPUT_HEIGHT, INPUT_WIDTH
from .preprocess import Equalize, equalize_gray
from .progress import progress
from .warp import photometric_change, random_warp

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp"}


def default_train_dir() -> Path:
    """The training photos when no folder is named: $LANDMARKS_TRAIN_DIR, else
    ../shared/data/train_images beside the repository (not the working folder)."""
    env = os.environ.get("LANDMARKS_TRAIN_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data" / "train_images"


def list_images(root: str | Path) -> list[Path]:
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"training image folder not found: {root}")
    return sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def is_held_out(path: Path, root: Path, fraction: float) -> bool:
    """Stable split by a hash of the relative path, so it never depends on listing order."""
    key = str(path.relative_to(root)).replace("\\", "/").encode()
    return int.from_bytes(hashlib.sha1(key).digest()[:4], "big") / 2**32 < fraction


def split_images(root: str | Path, held_out_fraction: float,
                 subsets: tuple[str, ...] = ()) -> tuple[list[Path], list[Path]]:
    """(training, held-out) photos under ``root``; with ``subsets``, only those top-level folders."""
    root = Path(root)
    paths = list_images(root)
    if subsets:
        missing = [s for s in subsets if not (root / s).is_dir()]
        if missing:
            raise FileNotFoundError(f"training image subset(s) {', '.join(missing)} not found under {root}")
        paths = [p for p in paths if p.relative_to(root).parts[0] in subsets]
    held = [p for p in paths if is_held_out(p, root, held_out_fraction)]
    train = [p for p in paths if not is_held_out(p, root, held_out_fraction)]
    return train, held


def load_gray(paths: list[Path], max_side: int, color: bool = False, label: str = "loading photos") -> list[np.ndarray]:
    """Grayscale (or, with ``color``, BGR) photos, shrunk so the longer side is at most
    ``max_side`` (keeps memory small); ``label`` names the progress bar (thousands of photos
    take minutes to read)."""
    out, skipped = [], []
    for p in progress(paths, label, unit="photo"):
        img = _imread(p, cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE)
        if img is None:
            skipped.append(p)
            continue
        s = max_side / max(img.shape)
        if s < 1:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        out.append(img)
    if skipped:   # one line for the lot: a dataset may hold thousands of broken files
        print(f"warning: {label}: skipped {len(skipped)} unreadable photo(s) of {len(paths)} "
              f"(first: {skipped[0]})", file=sys.stderr, flush=True)
    return out


def _imread(path: Path, flags: int) -> np.ndarray | None:
    """The decoded photo, or None where OpenCV cannot read it: not an image, damaged, or more
    pixels than OpenCV accepts (which it refuses from the header with a cv2.error)."""
    try:
        return cv2.imread(str(path), flags)
    except cv2.error:
        return None


def random_box(w: int, h: int, rng: np.random.Generator) -> tuple[float, float, float, float]:
    """(x0, y0, width, height) of a box like a landmark proposal: sides at least 10 % of the
    shorter image side, area at most 80 % of the image, aspect between 1:4 and 4:1
    (the defaults of landmarks' proposal filter); the crop is later stretched to 160x120."""
    short = min(w, h)
    while True:
        bw = rng.uniform(0.1 * short, w)
        bh = bw / np.exp(rng.uniform(-np.log(4), np.log(4)))
        if 0.1 * short <= bh <= h and bw * bh <= 0.8 * w * h:
            return rng.uniform(0, w - bw), rng.uniform(0, h - bh), bw, bh


def random_view(image: np.ndarray, rng: np.random.Generator, min_scale: float, flip: bool,
                box_crops: float = 0.0) -> np.ndarray:
    """A random 4:3 crop (area fraction in [min_scale, 1]) or, with probability ``box_crops``, a
    proposal-like box of any aspect; optional mirror; resized (stretched) to 160x120."""
    h, w = image.shape[:2]
    if box_crops > 0 and rng.random() < box_crops:
        x0, y0, cw, ch = random_box(w, h, rng)
    else:
        aspect = INPUT_WIDTH / INPUT_HEIGHT
        scale = np.sqrt(rng.uniform(min_scale, 1.0))
        cw = min(w, h * aspect) * scale
        ch = cw / aspect
        x0 = rng.uniform(0, w - cw)
        y0 = rng.uniform(0, h - ch)
    crop = image[int(y0):max(int(y0 + ch), int(y0) + 1), int(x0):max(int(x0 + cw), int(x0) + 1)]
    if flip and rng.random() < 0.5:
        crop = crop[:, ::-1]
    interp = cv2.INTER_AREA if crop.shape[1] >= INPUT_WIDTH else cv2.INTER_CUBIC
    return cv2.resize(np.ascontiguousarray(crop), (INPUT_WIDTH, INPUT_HEIGHT), interpolation=interp)


@dataclass
class PairBatch:
    inputs: np.ndarray   # (N, 1, 120, 160) float32 in [0,1]: the view the encoder sees
    others: np.ndarray   # (N, 1, 120, 160) float32: the other view (for the contrastive term)
    targets: np.ndarray  # (N, 3648) float32: HOG of the other view


def _gray(view: np.ndarray) -> np.ndarray:
    return view if view.ndim == 2 else cv2.cvtColor(view, cv2.COLOR_BGR2GRAY)


def sample_pair(image: np.ndarray, rng: np.random.Generator, *, equalize: Equalize, min_scale: float,
                flip: bool, photometric: float, noise_sigma: float, box_crops: float = 0.0,
                appearance: tuple[str, ...] = (), appearance_p: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(input view, other view), both 120x160 uint8. The HOG target is taken on the other view.

    ``image`` is gray, or BGR when ``appearance`` has "color_gray" (the input view is then made
    gray by a random channel mix, the other view by the standard one). The other appearance
    changes (:mod:`calc_core.appearance`) and the global tone change touch the input view only.
    """
    base = random_view(image, rng, min_scale, flip, box_crops) if min_scale < 1.0 or flip or box_crops else \
        cv2.resize(image, (INPUT_WIDTH, INPUT_HEIGHT), interpolation=cv2.INTER_AREA)
    warped = random_warp(base, rng)
    a, b = (base, warped) if rng.random() < 0.5 else (warped, base)
    b = _gray(b)
    if a.ndim == 3 and "color_gray" in appearance and rng.random() < appearance_p:
        a = to_gray_random(a, rng)
    a = _gray(a)
    if appearance:
        a = apply_changes(a, rng, appearance, appearance_p)
    if photometric > 0 or noise_sigma > 0:
        a = photometric_change(a, rng, photometric, noise_sigma)
    return equalize_gray(a, equalize), equalize_gray(b, equalize)


def sample_batch(images: list[np.ndarray], batch_size: int, rng: np.random.Generator, *,
                 equalize: Equalize, min_scale: float, flip: bool, photometric: float,
                 noise_sigma: float, other_photometric: float = 0.0, box_crops: float = 0.0,
                 appearance: tuple[str, ...] = (), appearance_p: float = 0.0) -> PairBatch:
    idx = rng.integers(0, len(images), batch_size)
    ins, others, targets = [], [], []
    for i in idx:
        a, b = sample_pair(images[i], rng, equalize=equalize, min_scale=min_scale, flip=flip,
                           photometric=photometric, noise_sigma=noise_sigma, box_crops=box_crops,
                           appearance=appearance, appearance_p=appearance_p)
        targets.append(hog_of_prepared(b))  # HOG target from the clean other view
        if other_photometric > 0:
            b = photometric_change(b, rng, other_photometric, noise_sigma)
            b = equalize_gray(b, equalize)
        ins.append(a)
        others.append(b)
    to01 = np.float32(1.0 / 255.0)
    return PairBatch(
        inputs=np.stack(ins)[:, None].astype(np.float32) * to01,
        others=np.stack(others)[:, None].astype(np.float32) * to01,
        targets=np.stack(targets).astype(np.float32),
    )
