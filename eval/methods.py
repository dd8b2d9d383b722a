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

# what `eval` compares by default: the recogniser's default method (fusion) first, its two cues,
# then the baselines
ALL_METHODS = ("fusion", "landmarks", "holistic", "hog", "pixels", "bow")
OPTIONAL_METHODS = ()


class LandmarkMethod:
    """Sünderhauf-style landmark matching (or its fusion with holistic) through the database API."""

    def __init__(self, recognizer: PlaceRecognizer, method: str = "landmarks"):
        self.recognizer = recognizer
        self.name = method
        self.method = method

    def describe(self, images) -> list[ImageDescription]:
        from calc_core.progress import progress

        return [self.recognizer.describe(im) for im in progress(images, f"describing ({self.name})")]

    def database(self, descriptions: list[ImageDescription]) -> PlaceDatabase:
        db = PlaceDatabase(self.recognizer)
        for k, d in enumerate(descriptions):
            db.add(str(k), d)
        return db

    def score(self, queries: list[ImageDescription], database: list[ImageDescription]) -> np.ndarray:
        """(Q, D) scores. With spatial verification on it also records, per query, the best match
        by the unverified landmark score, how many of its mutual matches are spatially consistent, and
        whether verification moved it off the top of the landmark ranking (``verification_check``)."""
        db = self.database(database)
        out = np.zeros((len(queries), len(database)))
        # which pairs were scored rather than ranked below them as shortlist filler
        self.scored = np.ones((len(queries), len(database)), bool)
        self.checked = []   # (query, unverified best, its mutual matches, kept, verified best) per query
        for qi, q in enumerate(queries):
            s = db.score_images(q, self.method)
            out[qi] = s.scores
            self.scored[qi] = ~np.isnan(s.landmark)
            if len(s.scores) and s.verified.any():
                before = int(np.argmax(np.where(s.verified, s.unverified, -np.inf)))
                after = int(np.nanargmax(np.where(s.verified, s.landmark, -np.inf)))
                self.checked.append((qi, before, int(s.n_mutual[before]), int(s.inliers[before]), after))
        return out

    def verification_check(self, ground_truth: np.ndarray) -> dict:
        """For the best matches by unverified landmark score, right and wrong ones apart: how many
        verification moved off the top (rejected), how many right ones it replaced by a wrong
        match (lost), and the mean share of their mutual matches it kept. Verification works when
        it rejects wrong best matches more often than right ones."""
        out = {}
        rows = [(bool(ground_truth[qi, before]), pairs, kept, after != before, not ground_truth[qi, after])
                for qi, before, pairs, kept, after in self.checked]
        for label, want in (("right", True), ("wrong", False)):
            mine = [r for r in rows if r[0] == want]
            out[f"{label}_best"] = len(mine)
            out[f"{label}_rejected"] = sum(r[3] for r in mine)
            shares = [r[2] / r[1] for r in mine if r[1] > 0]
            out[f"{label}_kept_share"] = float(np.mean(shares)) if shares else None
        out["right_lost"] = sum(r[0] and r[4] for r in rows)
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
