"""Databases for the timings: perturbed copies of real descriptions, and a shortlist setting
that is restored after the measurement."""
from __future__ import annotations

import contextlib
from typing import Sequence

import numpy as np

from calc_core import l2_normalize
from landmarks import ImageDescription, PlaceDatabase


@contextlib.contextmanager
def shortlist_of(db: PlaceDatabase, value: int):
    """Query ``db`` with matching.shortlist = value (0 = exhaustive), restored afterwards."""
    cfg = db.recognizer.config.matching
    old = cfg.shortlist
    cfg.shortlist = value
    try:
        yield
    finally:
        cfg.shortlist = old


class PerturbedStream:
    """Endless perturbed copies of real descriptions, taking the bases in turn.

    Descriptors get Gaussian noise, are clipped at 0 where they were non-negative (CALC outputs
    are ReLU outputs; centred and whitened landmark descriptors are not) and renormalised; boxes get their corners jittered and stay inside the image. The noise comes
    from a fixed bank of rows drawn per landmark at random, so every copy differs cheaply.
    """

    def __init__(self, bases: Sequence[ImageDescription], rng: np.random.Generator, noise: float = 0.01,
                 jitter: float = 0.03, bank_rows: int = 8192):
        if not bases:
            raise ValueError("PerturbedStream needs at least one base description")
        self.bases = list(bases)
        self.rng = rng
        self.jitter = jitter
        dim = self.bases[0].holistic.shape[-1]
        self.bank = rng.standard_normal((bank_rows, dim), dtype=np.float32) * np.float32(noise)
        self.count = 0

    def _noisy(self, x: np.ndarray) -> np.ndarray:
        rows = self.rng.integers(0, len(self.bank), size=x.shape[:-1])
        d = x.shape[-1]   # landmark descriptors may be shorter (whitened): the same noise norm relative to them
        noisy = x + self.bank[rows][..., :d] * np.float32(np.sqrt(self.bank.shape[1] / d))
        return l2_normalize(np.maximum(noisy, 0) if x.size and x.min() >= 0 else noisy)

    def next(self) -> ImageDescription:
        base = self.bases[self.count % len(self.bases)]
        self.count += 1
        w, h = base.image_size
        b = base.boxes.astype(np.float32)
        side = np.tile(b[:, 2:] - b[:, :2], 2)
        b = b + self.rng.standard_normal(b.shape, dtype=np.float32) * np.float32(self.jitter) * side
        b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, w)
        b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, h)
        b[:, :2] = np.minimum(b[:, :2], np.float32([w - 1, h - 1]))
        b[:, 2:] = np.maximum(b[:, 2:], b[:, :2] + 1)
        return ImageDescription(boxes=b, landmarks=self._noisy(base.landmarks), holistic=self._noisy(base.holistic),
                                image_size=(w, h))

    def fill(self, db: PlaceDatabase | Sequence[PlaceDatabase], n: int, prefix: str = "d") -> None:
        """Add perturbed copies to ``db`` (or to each of several, the same copies) until it holds ``n`` images."""
        dbs = [db] if isinstance(db, PlaceDatabase) else list(db)
        while len(dbs[0]) < n:
            key, desc = f"{prefix}{self.count}", self.next()
            for d in dbs:
                d.add(key, desc)
