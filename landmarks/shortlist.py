"""The holistic shortlist: the stored images whose landmarks a two-stage query re-ranks.

Step 1 of ``PlaceDatabase.query``: the ``k`` stored images whose holistic descriptors have the
largest cosine with the query's (the descriptors are L2-normalised, so inner product = cosine).
``matching.shortlist_index`` says how they are found:

- ``"numpy"``: exact; the cosine of every stored image (one matrix-vector product), then a
  partial sort. Its cost grows with the map: about 4 KiB of descriptor read per stored image.
- ``"faiss_flat"``: exact too, the same product inside FAISS (``IndexFlatIP``); the same
  shortlist up to ties.
- ``"faiss_hnsw"``: approximate; a graph index (``IndexHNSWFlat``, inner product) that visits a
  few thousand images instead of all of them, so its time barely grows with the map. Some true
  top-k images are missed; ``hnsw_ef_search`` trades time for that recall, and eval.bench's
  shortlist section measures both.

FAISS is optional: ``pip install faiss-cpu``, or the project's ``scale`` extra.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calc_core.config import ConfigError

from .score import holistic_scores

FAISS_INSTALL = "pip install faiss-cpu (or the project's extra: pip install 'landmarks[scale]')"


def load_faiss():
    """The ``faiss`` module; a ConfigError that says how to install it when it is missing."""
    try:
        import faiss
    except ImportError:
        raise ConfigError(f"[matching] shortlist_index 'faiss_flat' and 'faiss_hnsw' need FAISS, which is not "
                          f"installed: {FAISS_INSTALL}; or set shortlist_index = 'numpy'") from None
    return faiss


def top_k(scores: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` largest scores, best first (all of them when k >= len(scores))."""
    k = min(k, len(scores))
    if k <= 0:
        return np.zeros(0, np.int64)
    pick = np.argpartition(-scores, k - 1)[:k]
    return pick[np.argsort(-scores[pick], kind="stable")]


def shortlist(query_holistic: np.ndarray, db_holistic: np.ndarray, k: int) -> np.ndarray:
    """Exact brute force: the rows of the ``k`` stored holistic descriptors most similar to the
    query's, best first."""
    return top_k(holistic_scores(query_holistic, db_holistic), k)


@dataclass(frozen=True)
class CosineMoments:
    """The mean and deviation of any query's cosine over ``n`` stored holistic descriptors
    without scoring them (fusion's holistic z-scores over a whole map, when a FAISS shortlist
    scores only a few of its images): the mean cosine is linear in the query (the descriptors'
    sum, ``total``), its mean square quadratic (the sum of their outer products, ``outer``)."""

    n: int
    total: np.ndarray    # (d,) float64
    outer: np.ndarray    # (d, d) float64

    @classmethod
    def empty(cls, dim: int) -> "CosineMoments":
        return cls(0, np.zeros(dim), np.zeros((dim, dim)))

    def extended(self, rows: np.ndarray, chunk: int = 8192) -> "CosineMoments":
        """These moments with ``rows`` added, summed in float64 a chunk at a time (a float64
        copy of a large map would not fit in memory)."""
        total, outer = self.total.copy(), self.outer.copy()
        for start in range(0, len(rows), chunk):
            part = np.asarray(rows[start:start + chunk], np.float64)
            total += part.sum(axis=0)
            outer += part.T @ part
        return CosineMoments(self.n + len(rows), total, outer)

    def mean_std(self, query_holistic: np.ndarray) -> tuple[float, float]:
        """(mean, population deviation) of the query's cosine over the n descriptors."""
        if self.n == 0:
            return 0.0, 0.0
        q = np.asarray(query_holistic, np.float64)
        mean = float(self.total @ q) / self.n
        square = float(q @ self.outer @ q) / self.n
        return mean, float(np.sqrt(max(square - mean * mean, 0.0)))


@dataclass(frozen=True)
class IndexSettings:
    """What a FAISS index is built with (``matching.shortlist_index``, ``hnsw_m``, ``hnsw_ef_search``)."""

    kind: str                   # "faiss_flat" or "faiss_hnsw"
    hnsw_m: int = 32            # graph neighbours per image
    hnsw_ef_search: int = 512   # candidates kept while searching (FAISS keeps at least k)


class HolisticIndex:
    """A FAISS index over a map's first ``n`` holistic descriptors (it holds its own copy of them).

    Never changed once built, so any number of threads may search it at once; a map that grows
    gets a new index instead (``PlaceDatabase`` rebuilds it on the first query after additions).
    """

    def __init__(self, db_holistic: np.ndarray, settings: IndexSettings):
        faiss = load_faiss()
        vectors = np.ascontiguousarray(db_holistic, np.float32)
        dim = vectors.shape[1]
        if settings.kind == "faiss_flat":
            index = faiss.IndexFlatIP(dim)
        elif settings.kind == "faiss_hnsw":
            index = faiss.IndexHNSWFlat(dim, settings.hnsw_m, faiss.METRIC_INNER_PRODUCT)
            index.hnsw.efSearch = settings.hnsw_ef_search   # set once here: searches only read it
        else:
            raise ValueError(f"unknown FAISS index {settings.kind!r}; accepted: 'faiss_flat', 'faiss_hnsw'")
        index.add(vectors)
        self.settings = settings
        self.n = len(vectors)
        self._index = index

    def search(self, query_holistic: np.ndarray, k: int, ef_search: int | None = None) -> np.ndarray:
        """The rows of (at most) ``k`` stored descriptors most similar to the query's, best first.
        ``ef_search`` (HNSW only) overrides the index's setting for this search alone."""
        k = min(k, self.n)
        if k <= 0:
            return np.zeros(0, np.int64)
        query = np.ascontiguousarray(query_holistic, np.float32).reshape(1, -1)
        if ef_search is not None and self.settings.kind == "faiss_hnsw":
            params = load_faiss().SearchParametersHNSW(efSearch=int(ef_search))
            _, rows = self._index.search(query, k, params=params)
        else:
            _, rows = self._index.search(query, k)
        found = rows[0].astype(np.int64)
        return found[found >= 0]   # FAISS pads with -1 when a graph search reaches fewer than k
