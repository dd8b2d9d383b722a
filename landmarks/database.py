"""The place database: add, query, relocalise, save and load.

Storage is padded and contiguous so a query is a handful of array operations over every stored
landmark (see score.landmark_scores): landmark descriptors (B, P, 1064) in float16 (or int8 plus
8-bit codes with per-descriptor scales and code sums (B, P), ``matching.storage``), box sizes (B, P, 2), real counts (B,),
holistic descriptors (B, 1064) float32.

Concurrency: ``add`` writes only into rows past the current length and swaps in grown arrays
under a lock, while ``query`` takes a consistent snapshot under the same lock and computes
without it, so adding from one thread while others query is safe and queries never block on
each other.
"""
from __future__ import annotations

import json
import os
import tempfile
import threading
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from calc_core import DESCRIPTOR_DIM

from .recognizer import ImageDescription, PlaceRecognizer
from .score import Quantized, code_sums, holistic_scores, landmark_scores, quantize_8bit

FORMAT_NAME = "landmarks-place-database"
# version 1: float16 landmark storage; version 2 adds 8-bit storage ("int8": landmarks hold the
# int8 codes, plus "scales"; the code sums are recomputed on load, see score.Quantized).
# float16 databases are still written as version 1, so older readers keep reading them.
FORMAT_VERSION = 1
FORMAT_VERSION_INT8 = 2
STORAGE_DTYPES = {"float16": np.float16, "int8": np.int8}

Method = Literal["landmarks", "holistic", "fusion"]


class DatabaseError(ValueError):
    """A database file is unreadable, truncated, of another version or from other encoder weights."""


@dataclass(frozen=True)
class Match:
    key: str
    score: float
    method: str      # what was actually used: "holistic" when the landmark fallback fired
    n_mutual: int    # matched landmark pairs (0 for holistic)


def calibrate_threshold(scores, correct) -> float | None:
    """The paper's tau: the lowest threshold whose accepted matches (score >= tau) are all correct.

    ``scores``: best-match scores of labelled queries; ``correct``: whether each was right.
    None when even the top-scoring match is wrong (no threshold gives 100 % precision).
    """
    s = np.asarray(scores, np.float64).reshape(-1)
    c = np.asarray(correct, bool).reshape(-1)
    if s.shape != c.shape:
        raise ValueError(f"scores ({s.size}) and correct ({c.size}) differ in length")
    if not np.isfinite(s).all():
        raise ValueError("scores contain NaN or infinity")
    tau = None
    for value in np.unique(s)[::-1]:          # distinct scores, high to low
        if not c[s == value].all():            # a wrong match at this score: tau cannot go lower
            break
        tau = float(value)
    return tau


def zscore(scores: np.ndarray) -> np.ndarray:
    """(s - mean) / std over one query's database scores; a constant row becomes zeros."""
    std = scores.std()
    return (scores - scores.mean()) / std if std > 0 else np.zeros_like(scores)


@dataclass(frozen=True)
class _Snapshot:
    n: int
    keys: list
    holistic: np.ndarray
    landmarks: np.ndarray
    sizes: np.ndarray
    counts: np.ndarray
    scales: np.ndarray | None   # int8 storage only (see score.Quantized)
    code_sums: np.ndarray | None
    boxes: np.ndarray        # these two only for save(): taken with the rest, so all arrays agree
    image_size: np.ndarray


class PlaceDatabase:
    def __init__(self, recognizer: PlaceRecognizer, storage: str | None = None):
        """An empty database; ``storage`` (default: the config's ``matching.storage``) is
        "float16" or "int8"."""
        self.recognizer = recognizer
        self.storage = storage or recognizer.config.matching.storage
        if self.storage not in STORAGE_DTYPES:
            raise ValueError(f"unknown landmark storage {self.storage!r}; accepted: {', '.join(STORAGE_DTYPES)}")
        self._lock = threading.Lock()
        self._keys: list[str] = []
        self._index: dict[str, int] = {}
        self._n = 0
        self._alloc(capacity=16, pad=recognizer.config.proposals.n_landmarks)

    # -- storage ----------------------------------------------------------------------------
    def _alloc(self, capacity: int, pad: int) -> None:
        old_n = self._n
        new = {
            "holistic": np.zeros((capacity, DESCRIPTOR_DIM), np.float32),
            "landmarks": np.zeros((capacity, pad, DESCRIPTOR_DIM), STORAGE_DTYPES[self.storage]),
            "scales": np.zeros((capacity, pad if self.storage == "int8" else 0), np.float32),
            "code_sums": np.zeros((capacity, pad if self.storage == "int8" else 0), np.int32),
            "sizes": np.zeros((capacity, pad, 2), np.float32),
            "boxes": np.zeros((capacity, pad, 4), np.float32),
            "counts": np.zeros(capacity, np.int32),
            "image_size": np.zeros((capacity, 2), np.int32),
        }
        if old_n:
            p = min(pad, self._landmarks.shape[1])
            new["holistic"][:old_n] = self._holistic[:old_n]
            new["landmarks"][:old_n, :p] = self._landmarks[:old_n, :p]
            new["scales"][:old_n, :self._scales.shape[1]] = self._scales[:old_n]
            new["code_sums"][:old_n, :self._code_sums.shape[1]] = self._code_sums[:old_n]
            new["sizes"][:old_n, :p] = self._sizes[:old_n, :p]
            new["boxes"][:old_n, :p] = self._boxes[:old_n, :p]
            new["counts"][:old_n] = self._counts[:old_n]
            new["image_size"][:old_n] = self._image_size[:old_n]
        (self._holistic, self._landmarks, self._scales, self._code_sums, self._sizes, self._boxes, self._counts,
         self._image_size) = (new[k] for k in ("holistic", "landmarks", "scales", "code_sums", "sizes", "boxes",
                                               "counts", "image_size"))

    def __len__(self) -> int:
        return self._n

    def __contains__(self, key: str) -> bool:
        return key in self._index

    @property
    def keys(self) -> list[str]:
        return list(self._keys[: self._n])

    def description(self, key: str) -> ImageDescription:
        """The stored description of ``key`` (landmarks come back as float32)."""
        i = self._index[key]
        n = int(self._counts[i])
        w, h = self._image_size[i]
        if self.storage == "int8":
            landmarks = Quantized(self._landmarks[i, :n], self._scales[i, :n], self._code_sums[i, :n]).dequantize()
        else:
            landmarks = self._landmarks[i, :n].astype(np.float32)
        return ImageDescription(boxes=self._boxes[i, :n].copy(), landmarks=landmarks,
                                holistic=self._holistic[i].copy(), image_size=(int(w), int(h)))

    def add(self, key: str, item) -> ImageDescription:
        """Add an image (array or file path) or a ready ImageDescription under a unique key."""
        if not isinstance(key, str) or not key:
            raise ValueError("database keys must be non-empty strings")
        desc = item if isinstance(item, ImageDescription) else self.recognizer.describe(item)
        n_lm = desc.n_landmarks
        quantized = quantize_8bit(desc.landmarks) if self.storage == "int8" else None  # may refuse: before any write
        with self._lock:
            if key in self._index:
                raise KeyError(f"key {key!r} is already in the database")
            pad = self._landmarks.shape[1]
            if self._n == len(self._holistic) or n_lm > pad:
                self._alloc(max(2 * len(self._holistic), 16) if self._n == len(self._holistic) else len(self._holistic),
                            max(pad, n_lm))
            i = self._n
            self._holistic[i] = desc.holistic
            if quantized is not None:
                self._landmarks[i, :n_lm] = quantized.codes
                self._scales[i, :n_lm], self._scales[i, n_lm:] = quantized.scale, 0
                self._code_sums[i, :n_lm], self._code_sums[i, n_lm:] = quantized.code_sum, 0
            else:
                self._landmarks[i, :n_lm] = desc.landmarks
            self._landmarks[i, n_lm:] = 0
            self._sizes[i, :n_lm] = desc.box_sizes
            self._boxes[i, :n_lm] = desc.boxes
            self._counts[i] = n_lm
            self._image_size[i] = desc.image_size
            self._keys.append(key)
            self._index[key] = i
            self._n = i + 1  # published last: a concurrent snapshot never sees a half-written row
        return desc

    def _snapshot(self) -> _Snapshot:
        with self._lock:
            n = self._n
            return _Snapshot(n, self._keys[:n], self._holistic[:n], self._landmarks[:n], self._sizes[:n],
                             self._counts[:n], self._scales[:n] if self.storage == "int8" else None,
                             self._code_sums[:n] if self.storage == "int8" else None,
                             self._boxes[:n], self._image_size[:n])

    # -- querying ---------------------------------------------------------------------------
    def scores(self, query: ImageDescription, method: Method | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """Score one description against every stored image.

        Returns (scores (B,), method used per image (B,) str array, matched pairs (B,), keys).
        Landmark scoring falls back to holistic cosine when the query, or a stored image, has
        fewer than ``matching.min_landmarks`` landmarks.
        """
        cfg = self.recognizer.config.matching
        method = method or cfg.method
        if method not in ("landmarks", "holistic", "fusion"):
            raise ValueError(f"unknown method {method!r}; accepted: 'landmarks', 'holistic', 'fusion'")
        snap = self._snapshot()
        hol = holistic_scores(query.holistic, snap.holistic)
        used = np.full(snap.n, "holistic", dtype=object)
        n_mutual = np.zeros(snap.n, np.int64)
        if method == "holistic" or query.n_landmarks < max(cfg.min_landmarks, 1) or snap.n == 0:
            return (zscore(hol) if cfg.query_norm == "zscore" else hol), used.astype(str), n_mutual, snap.keys
        ok = snap.counts >= max(cfg.min_landmarks, 1)
        # two-stage for large maps: holistic shortlist, then landmark re-ranking of it only
        if 0 < cfg.shortlist < snap.n:
            pick = np.argpartition(-hol, cfg.shortlist - 1)[: cfg.shortlist]
        else:
            pick = slice(None)  # exhaustive: a view, not a fancy-indexed copy of the whole store
        in_list = np.zeros(snap.n, bool)
        in_list[pick] = True
        lm = np.zeros(snap.n)
        stored = snap.landmarks if snap.scales is None else Quantized(snap.landmarks, snap.scales, snap.code_sums)
        lm[pick], n_mutual[pick] = landmark_scores(query.landmarks, query.box_sizes, stored[pick],
                                                   snap.sizes[pick], snap.counts[pick], cfg)
        combined = lm if method == "landmarks" else cfg.fusion_weight * lm + (1 - cfg.fusion_weight) * hol
        # images outside the shortlist rank below every shortlisted one, in holistic order
        # (a landmark score is >= 1 - e > -2 and a cosine >= -1, so cosine - 4 is below both)
        scores = np.where(in_list, np.where(ok, combined, hol), hol - 4.0)
        if cfg.query_norm == "zscore":
            scores = zscore(scores)
        used[in_list & ok] = method
        return scores, used.astype(str), np.where(in_list & ok, n_mutual, 0), snap.keys

    def query(self, image, k: int = 5, method: Method | None = None) -> list[Match]:
        """The k best matches, best first. An empty database gives an empty list."""
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        desc = image if isinstance(image, ImageDescription) else self.recognizer.describe(image)
        scores, used, n_mutual, keys = self.scores(desc, method)
        if len(scores) == 0:
            return []
        top = np.argsort(-scores, kind="stable")[:k]
        return [Match(keys[i], float(scores[i]), str(used[i]), int(n_mutual[i])) for i in top]

    def relocalise(self, image, threshold: float, method: Method | None = None) -> Match | None:
        """High-precision mode: the best match only when its score reaches ``threshold``."""
        best = self.query(image, k=1, method=method)
        return best[0] if best and best[0].score >= threshold else None

    # -- persistence ------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Write atomically: temp file in the same folder, fsync, rename. A crash mid-save
        leaves any previous file at ``path`` intact."""
        path = Path(path)
        snap = self._snapshot()
        n = snap.n
        header = {"format": FORMAT_NAME, "version": FORMAT_VERSION_INT8 if self.storage == "int8" else FORMAT_VERSION,
                  "storage": self.storage, "weights_hash": self.recognizer.encoder.weights_hash, "n_images": n,
                  "config": self.recognizer.config.to_dict()}
        arrays = {
            "header": np.array(json.dumps(header)),
            "keys": np.array(snap.keys, dtype=np.str_) if n else np.zeros(0, dtype="<U1"),
            "holistic": snap.holistic, "landmarks": snap.landmarks, "sizes": snap.sizes,
            "boxes": snap.boxes, "counts": snap.counts, "image_size": snap.image_size,
        }
        if snap.scales is not None:
            arrays["scales"] = snap.scales
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        try:  # make the rename itself durable
            dfd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:
            pass

    @classmethod
    def load(cls, path: str | Path, recognizer: PlaceRecognizer) -> "PlaceDatabase":
        """Read a saved database; refuses corrupt files, other versions and other encoder weights."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise DatabaseError(f"{path}: no such database file") from None
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
            raise DatabaseError(f"{path}: not a readable database file (truncated or corrupt: {exc})") from None
        required = {"header", "keys", "holistic", "landmarks", "sizes", "boxes", "counts", "image_size"}
        if missing := required - set(data):
            raise DatabaseError(f"{path}: not a landmarks database (missing {', '.join(sorted(missing))})")
        try:
            header = json.loads(str(data["header"]))
        except json.JSONDecodeError:
            raise DatabaseError(f"{path}: corrupt header") from None
        if not isinstance(header, dict):
            raise DatabaseError(f"{path}: corrupt header (not a JSON object)")
        if header.get("format") != FORMAT_NAME:
            raise DatabaseError(f"{path}: not a landmarks database (format {header.get('format')!r})")
        version = header.get("version")
        if version not in (FORMAT_VERSION, FORMAT_VERSION_INT8) or isinstance(version, bool):
            raise DatabaseError(f"{path}: database format version {version!r}; "
                                f"this version of landmarks reads versions {FORMAT_VERSION} and {FORMAT_VERSION_INT8}")
        storage = header.get("storage", "float16")
        if storage != ("int8" if version == FORMAT_VERSION_INT8 else "float16"):
            raise DatabaseError(f"{path}: corrupt header (storage {storage!r} in a version {version} file)")
        if storage == "int8" and "scales" not in data:
            raise DatabaseError(f"{path}: not a landmarks database (missing scales)")
        if header.get("weights_hash") != recognizer.encoder.weights_hash:
            raise DatabaseError(f"{path}: descriptors were made with CALC weights {header.get('weights_hash')}, "
                                f"but the recogniser uses {recognizer.encoder.weights_hash}; re-add the images")
        n = header.get("n_images")
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise DatabaseError(f"{path}: corrupt header (n_images = {n!r})")
        kinds = {"keys": "U", "holistic": "f", "landmarks": "i" if storage == "int8" else "f", "sizes": "f",
                 "boxes": "f", "counts": "iu", "image_size": "iu"}
        if storage == "int8":
            kinds["scales"] = "f"
        if wrong := [k for k, kind in kinds.items() if data[k].dtype.kind not in kind]:
            raise DatabaseError(f"{path}: unexpected data type of {', '.join(wrong)} (corrupt file)")
        lm = data["landmarks"]
        shapes_ok = (len(data["keys"]) == n and data["holistic"].shape == (n, DESCRIPTOR_DIM)
                     and lm.ndim == 3 and lm.shape[0] == n and lm.shape[2] == DESCRIPTOR_DIM
                     and data["sizes"].shape == lm.shape[:2] + (2,) and data["boxes"].shape == lm.shape[:2] + (4,)
                     and data["counts"].shape == (n,) and data["image_size"].shape == (n, 2))
        if storage == "int8":
            shapes_ok = shapes_ok and data["scales"].shape == lm.shape[:2] and lm.dtype == np.int8
        if not shapes_ok or (n and (data["counts"].min() < 0 or data["counts"].max() > lm.shape[1])):
            raise DatabaseError(f"{path}: inconsistent array shapes (corrupt file)")
        for name in ("holistic", "landmarks", "sizes") + (("scales",) if storage == "int8" else ()):
            if not np.isfinite(data[name]).all():
                raise DatabaseError(f"{path}: {name} contain NaN or infinity (corrupt file)")
        keys = [str(k) for k in data["keys"]]
        if len(set(keys)) != n:
            raise DatabaseError(f"{path}: duplicate keys (corrupt file)")
        db = cls(recognizer, storage=storage)   # the file's storage, whatever the config says
        db._alloc(capacity=max(n, 16), pad=max(lm.shape[1], recognizer.config.proposals.n_landmarks))
        p = lm.shape[1]
        db._holistic[:n] = data["holistic"]
        db._landmarks[:n, :p] = lm
        if storage == "int8":
            db._scales[:n, :p] = data["scales"]
            db._code_sums[:n, :p] = code_sums(lm)
        db._sizes[:n, :p] = data["sizes"]
        db._boxes[:n, :p] = data["boxes"]
        db._counts[:n] = data["counts"]
        db._image_size[:n] = data["image_size"]
        db._keys = keys
        db._index = {k: i for i, k in enumerate(keys)}
        db._n = n
        return db
