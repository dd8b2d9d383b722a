"""Landmark whitening: a fixed linear map of crop descriptors, learned once on training photos.

    python -m landmarks whiten-crops WEIGHTS --out OUT [--method learned|pca] [--photos 1000] [--dims 128]

CALC's crop descriptors, even centred per image, spend most of their length on a few directions
that all crops share, and many directions move with light and season rather than with the place.
Two fits, both on the training split of the training photos (held-back photos and evaluation
images are never used), both kept to the leading ``dims`` directions:

* ``pca``: PCA-whitening of the centred descriptors of the photos' BING crops (subtract the mean,
  rescale the principal directions to unit variance; Jégou & Chum, ECCV 2012).
* ``learned`` (the shipped file's): whitening learned from matching pairs (Radenović et al.,
  TPAMI 2018) without labels: each photo's crops against the same boxes cut from a copy of the
  photo under a random appearance change (``APPEARANCE_PAIRS``: colour-to-gray mix, tone curve,
  uneven light, night, haze). Directions such a change moves a crop along are shrunk.

The map is stored in the crop weights file as ``landmark_whitening``; the recogniser applies it
after centring (``[crops] whiten``). Its effect on the real sets is in calc_core/MODEL_CARD.md.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from calc_core import InvalidImageError
from calc_core.appearance import apply_changes, to_gray_random
from calc_core.data import split_images
from calc_core.encoder import CalcEncoder, check_weights_out, pack_weights, save_weights
from calc_core.model import DESCRIPTOR_DIM
from calc_core.progress import progress
from calc_core.preprocess import to_gray
from calc_core.whitening import Whitening, fit_learned_whitening, fit_whitening

from .config import RecognizerConfig
from .crops import crop_landmarks
from .images import load_image
from .recognizer import PlaceRecognizer

DEFAULT_PHOTOS, DEFAULT_DIMS, DEFAULT_EPS = 1000, 128, 1.0
# the appearance changes (calc_core.appearance) of a pair's second copy, each with probability 0.5,
# after a random colour-to-gray mix half the time: changes of light, not of viewpoint (the boxes
# are the same)
APPEARANCE_PAIRS, APPEARANCE_P = ("tone_curve", "illumination", "night", "haze"), 0.5


def crop_descriptors(recognizer: PlaceRecognizer, photos: list[Path]) -> np.ndarray:
    """The (N, D) landmark descriptors of the photos, as the recogniser makes them; photos
    that cannot be read are skipped, and so are all-zero descriptors (a photo's lone centred
    crop), as :func:`appearance_pairs` skips photos with fewer than 2 boxes."""
    rows = []
    for path in progress(photos, "describing whitening photos", unit="photo"):
        try:
            landmarks = recognizer.describe(path).landmarks
        except InvalidImageError:
            continue
        rows.append(landmarks[np.any(landmarks, axis=1)])
    return np.concatenate(rows) if rows else np.zeros((0, DESCRIPTOR_DIM), np.float32)


def appearance_pairs(recognizer: PlaceRecognizer, photos: list[Path], seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(A, B): the photos' landmark descriptors as the recogniser makes them, and those of the
    same boxes cut from a copy of each photo under a random appearance change; row k of A and
    of B describe the same crop. Unreadable photos and photos with fewer than 2 boxes are skipped."""
    rng = np.random.default_rng(seed)
    rows_a, rows_b = [], []
    for path in progress(photos, "describing whitening pairs", unit="photo"):
        try:
            image = load_image(path)
            d = recognizer.describe(image)
        except InvalidImageError:
            continue
        if d.n_landmarks < 2:
            continue
        bgr = image if image.ndim == 3 and image.shape[2] == 3 else None
        gray = to_gray_random(bgr, rng) if bgr is not None and rng.random() < 0.5 else to_gray(image, str(path))
        gray = recognizer.equalised(apply_changes(gray, rng, APPEARANCE_PAIRS, APPEARANCE_P))
        changed = recognizer.encoder.encode_prepared(crop_landmarks(gray, d.boxes, recognizer.config.crops.aspect))
        rows_a.append(d.landmarks)
        rows_b.append(recognizer.finish_landmarks(changed))
    if not rows_a:
        return np.zeros((0, DESCRIPTOR_DIM), np.float32), np.zeros((0, DESCRIPTOR_DIM), np.float32)
    return np.concatenate(rows_a), np.concatenate(rows_b)


def whiten_crop_weights(weights: str | Path, out: str | Path, data_dir: str | Path, config: RecognizerConfig | None = None,
                        n_photos: int = DEFAULT_PHOTOS, dims: int = DEFAULT_DIMS, eps: float = DEFAULT_EPS,
                        held_out_fraction: float = 0.05, seed: int = 0, method: str = "learned") -> Whitening:
    """Fit the landmark whitening (``method`` "learned" or "pca", see the module) of the crop
    weights ``weights`` on the crops of ``n_photos`` training photos of ``data_dir`` and write
    the weights with it to ``out`` (network, holistic power and holistic whitening kept).
    ``config`` gives the proposal and crop options (default: the recogniser's defaults); any
    landmark whitening already in ``weights`` is not applied while fitting, and is replaced."""
    check_weights_out(out)
    if n_photos < 2:
        raise ValueError(f"--photos must be >= 2, got {n_photos}")
    if method not in ("learned", "pca"):
        raise ValueError(f"--method must be 'learned' or 'pca', got {method!r}")
    if not 1 <= dims <= DESCRIPTOR_DIM:
        raise ValueError(f"--dims must be in [1, {DESCRIPTOR_DIM}], got {dims}")
    if not (np.isfinite(eps) and eps > 0):     # checked before describing a thousand photos
        raise ValueError(f"--eps must be a finite number > 0, got {eps}")
    enc = CalcEncoder.from_file(weights, precision="fp32")
    config = config or RecognizerConfig()
    config = replace(config, crops=replace(config.crops, whiten=False))
    recognizer = PlaceRecognizer(config, encoder=enc, holistic_encoder=enc)
    train, _ = split_images(data_dir, held_out_fraction)
    if len(train) < 2:
        raise FileNotFoundError(f"landmark whitening needs training photos; found {len(train)} under {data_dir}")
    pick = np.random.default_rng(seed).choice(len(train), min(n_photos, len(train)), replace=False)
    photos = [train[i] for i in sorted(pick)]
    if method == "pca":
        descriptors = crop_descriptors(recognizer, photos)
    else:
        a, b = appearance_pairs(recognizer, photos, seed)
        descriptors = np.concatenate([a, b])
    if len(descriptors) < 4:
        raise ValueError(f"the photos of {data_dir} gave {len(descriptors)} landmark crops; need at least 4")
    whitening = fit_whitening(descriptors, eps, dims) if method == "pca" else fit_learned_whitening(
        descriptors, a, b, dims, eps)
    if not (np.isfinite(whitening.matrix).all() and np.isfinite(whitening.mean).all() and whitening.matrix.any()):
        raise ValueError(f"the landmark whitening fitted on {data_dir} is degenerate (NaN, infinite or all zero); "
                         f"nothing written")
    meta = {**enc.meta, "landmark_whitening": {
        "method": method, "photos": len(pick), "crops": len(descriptors), "dims": dims, "eps": eps, "seed": seed,
        "data_dir": str(data_dir), "held_out_fraction": held_out_fraction, "centre": config.crops.centre,
        "from_weights": enc.weights_hash}}
    save_weights(pack_weights(enc.net, enc.equalize, meta, enc.whitening, enc.holistic_power, whitening), out)
    return whitening
