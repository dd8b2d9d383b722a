"""Landmark whitening: a fixed linear map of crop descriptors, learned once on training photos.

    python -m landmarks whiten-crops WEIGHTS --out OUT [--photos 1000] [--dims 128] [--eps 1.0]

CALC's crop descriptors, even centred per image, spend most of their length on a few directions
that all crops share, and the small directions carry noise that moves with light and season.
Whitening (subtract the mean, rescale the principal directions to unit variance; Jégou & Chum,
ECCV 2012) and keeping only the leading ``dims`` of them is the standard remedy for descriptors
matched by cosine. It is fitted on the centred descriptors of BING crops of the training split of
the training photos (held-back photos and evaluation images are never used) and stored in the crop
weights file as ``landmark_whitening``; the recogniser applies it after centring
(``[crops] whiten``). Its effect on the real sets is in calc_core/MODEL_CARD.md.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from calc_core import InvalidImageError
from calc_core.data import split_images
from calc_core.encoder import CalcEncoder, check_weights_out, pack_weights, save_weights
from calc_core.progress import progress
from calc_core.whitening import Whitening, fit_whitening

from .config import RecognizerConfig
from .recognizer import PlaceRecognizer

DEFAULT_PHOTOS, DEFAULT_DIMS, DEFAULT_EPS = 1000, 128, 1.0


def crop_descriptors(recognizer: PlaceRecognizer, photos: list[Path]) -> np.ndarray:
    """The (N, 1064) landmark descriptors of the photos, as the recogniser makes them; photos
    that cannot be read are skipped."""
    rows = []
    for path in progress(photos, "describing whitening photos", unit="photo"):
        try:
            rows.append(recognizer.describe(path).landmarks)
        except InvalidImageError:
            continue
    return np.concatenate(rows) if rows else np.zeros((0, 1064), np.float32)


def whiten_crop_weights(weights: str | Path, out: str | Path, data_dir: str | Path, config: RecognizerConfig | None = None,
                        n_photos: int = DEFAULT_PHOTOS, dims: int = DEFAULT_DIMS, eps: float = DEFAULT_EPS,
                        held_out_fraction: float = 0.05, seed: int = 0) -> Whitening:
    """Fit the landmark whitening of the crop weights ``weights`` on the crops of ``n_photos``
    training photos of ``data_dir`` and write the weights with it to ``out`` (network, holistic
    power and holistic whitening kept). ``config`` gives the proposal and crop options (default:
    the recogniser's defaults); any landmark whitening already in ``weights`` is not applied
    while fitting, and is replaced."""
    check_weights_out(out)
    if n_photos < 2:
        raise ValueError(f"--photos must be >= 2, got {n_photos}")
    enc = CalcEncoder.from_file(weights, precision="fp32")
    config = config or RecognizerConfig()
    config = replace(config, crops=replace(config.crops, whiten=False))
    recognizer = PlaceRecognizer(config, encoder=enc, holistic_encoder=enc)
    train, _ = split_images(data_dir, held_out_fraction)
    if len(train) < 2:
        raise FileNotFoundError(f"landmark whitening needs training photos; found {len(train)} under {data_dir}")
    pick = np.random.default_rng(seed).choice(len(train), min(n_photos, len(train)), replace=False)
    descriptors = crop_descriptors(recognizer, [train[i] for i in sorted(pick)])
    if len(descriptors) < 2:
        raise ValueError(f"the photos of {data_dir} gave {len(descriptors)} landmark crops; need at least 2")
    whitening = fit_whitening(descriptors, eps, dims)
    meta = {**enc.meta, "landmark_whitening": {
        "photos": len(pick), "crops": len(descriptors), "dims": dims, "eps": eps, "seed": seed,
        "data_dir": str(data_dir), "held_out_fraction": held_out_fraction, "centre": config.crops.centre,
        "from_weights": enc.weights_hash}}
    save_weights(pack_weights(enc.net, enc.equalize, meta, enc.whitening, enc.holistic_power, whitening), out)
    return whitening
