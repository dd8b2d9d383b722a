"""Made-up image descriptions with the shape of real ones, for the bench tests (no BING, no encoder run)."""
from __future__ import annotations

import numpy as np

from landmarks import ImageDescription

D = 1064   # CALC's descriptor length


def sparse_descriptors(rng: np.random.Generator, n: int) -> np.ndarray:
    """Non-negative, mostly zero, unit rows: the shape of CALC's ReLU outputs."""
    x = np.maximum(rng.standard_normal((n, D), dtype=np.float32) - 0.7, 0)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def description(seed: int, n: int = 12, size=(320, 240)) -> ImageDescription:
    rng = np.random.default_rng(seed)
    w, h = size
    x0 = rng.uniform(0, w * 0.6, n)
    y0 = rng.uniform(0, h * 0.6, n)
    boxes = np.stack([x0, y0, x0 + rng.uniform(20, w * 0.4, n), y0 + rng.uniform(20, h * 0.4, n)], 1)
    return ImageDescription(boxes=boxes.astype(np.float32), landmarks=sparse_descriptors(rng, n),
                            holistic=sparse_descriptors(rng, 1)[0], image_size=(w, h))
