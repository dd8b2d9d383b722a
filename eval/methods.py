"""The methods an evaluation compares, behind one small interface:

    method.describe(images: list[np.ndarray]) -> descriptors of each image
    method.score(query_descriptors, database_descriptors) -> (Q, D) similarities, higher = better

``landmarks`` and ``fusion`` score through ``PlaceDatabase`` — the exact code path a user's
queries take — so the evaluation measures the library, not a re-implementation of it.
"""
from __future__ import annotations

import numpy as np

from landmarks.database import PlaceDatabase
from landmarks.recognizer import ImageDescription, PlaceRecognizer

ALL_METHODS = ("landmarks", "holistic", "hog", "pixels", "bow")
OPTIONAL_METHODS = ("fusion",)


class LandmarkMethod:
    """Sünderhauf-style landmark matching (or its fusion with holistic) through the database API."""

    def __init__(self, recognizer: PlaceRecognizer, method: str = "landmarks"):
        self.recognizer = recognizer
        self.name = method
        self.method = method

    def describe(self, images) -> list[ImageDescription]:
        return [self.recognizer.describe(im) for im in images]

    def database(self, descriptions: list[ImageDescription]) -> PlaceDatabase:
        db = PlaceDatabase(self.recognizer)
        for k, d in enumerate(descriptions):
            db.add(str(k), d)
        return db

    def score(self, queries: list[ImageDescription], database: list[ImageDescription]) -> np.ndarray:
        db = self.database(database)
        out = np.zeros((len(queries), len(database)))
        for qi, q in enumerate(queries):
            out[qi] = db.scores(q, self.method)[0]
        return out

    def fallback_rate(self, queries: list[ImageDescription]) -> float:
        m = self.recognizer.config.matching.min_landmarks
        return float(np.mean([q.n_landmarks < max(m, 1) for q in queries])) if queries else 0.0


class HolisticMethod:
    """CALC on the whole image (the recogniser's holistic encoder): one descriptor, cosine."""

    name = "holistic"

    def __init__(self, recognizer: PlaceRecognizer):
        self.encoder = recognizer.holistic_encoder

    def describe(self, images) -> np.ndarray:
        return self.encoder.encode(list(images))

    def score(self, queries: np.ndarray, database: np.ndarray) -> np.ndarray:
        return (queries @ database.T).astype(np.float64)


def make_method(name: str, recognizer: PlaceRecognizer):
    """A method by name; baselines import lazily (the BoW vocabulary loads or trains on first use)."""
    if name in ("landmarks", "fusion"):
        return LandmarkMethod(recognizer, name)
    if name == "holistic":
        return HolisticMethod(recognizer)
    from . import baselines

    if name == "hog":
        return baselines.HogMethod(equalize=recognizer.encoder.equalize)
    if name == "pixels":
        return baselines.PixelsMethod()
    if name == "bow":
        from .vocabulary import default_vocabulary
        return baselines.BowMethod(default_vocabulary())
    raise ValueError(f"unknown method {name!r}; accepted: {', '.join(ALL_METHODS + OPTIONAL_METHODS)}")
