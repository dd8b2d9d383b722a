"""Synthetic image descriptions for matcher tests that need no images: random unit descriptors and
random boxes on a 640 x 640 image."""
import numpy as np

from landmarks.recognizer import ImageDescription


def unit(v) -> np.ndarray:
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v)


def random_place(rng: np.random.Generator, n: int = 12) -> ImageDescription:
    """A place of ``n`` landmarks: each a random unit 1064-D descriptor in a box of side 30-120."""
    lm = rng.random((n, 1064)).astype(np.float32)
    xy = rng.uniform(0, 500, (n, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(30, 120, (n, 2))], 1).astype(np.float32)
    return ImageDescription(boxes=boxes, landmarks=lm / np.linalg.norm(lm, axis=1, keepdims=True),
                            holistic=unit(rng.random(1064)), image_size=(640, 640))
