"""The place database: add, query, relocalise, save and load.

Storage is padded and contiguous so a query is a handful of array operations over every stored
landmark (see score.landmark_scores): landmark descriptors (B, P, D) in float16 (or int8 plus
8-bit codes with per-descriptor scales and code sums (B, P), ``matching.storage``), box sizes (B, P, 2), real counts (B,),
holistic descriptors (B, 1064) float32. D is the recogniser's ``landmark_dim`` (128 for the bundled
whitened crops, 1,064 unwhitened), or 1,064 in a sharded map from before sharded version 2 that
holds whitened ones zero-padded (:meth:`PlaceDatabase.as_stored`).

Concurrency: ``add`` writes only into rows past the current length and swaps in grown arrays
under a lock, while ``query`` takes a consistent snapshot under the same lock and computes
without it, so adding from one thread while others query is safe and queries never block on
each other. A FAISS shortlist index (``matching.shortlist_index``, shortlist.py) is built from a
snapshot on the first query that needs it and never changed after: ``add`` drops it, and the
next such query builds a new one (one build at a time; queries arriving meanwhile wait for it).
"""
from __future__ import annotations

import glob
import json
import numbers
import os
import stat
import tempfile
import threading
import warnings
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import IO, Literal

import numpy as np
from filelock import FileLock, Timeout

from calc_core import DESCRIPTOR_DIM
from calc_core.files import unreadable_reason

from .recognizer import ImageDescription, PlaceRecognizer
from .score import Quantized, code_sums, holistic_scores, landmark_matches, normaliser, quantize_8bit
from .shortlist import CosineMoments, HolisticIndex, IndexSettings, top_k
from .verify import verified_scores

FORMAT_NAME = "landmarks-place-database"
# version 1: float16 landmark storage; version 2 adds 8-bit storage ("int8": landmarks hold the
# int8 codes, plus "scales"; the code sums are recomputed on load, see score.Quantized).
# float16 databases are still written as version 1, so older readers keep reading them. Version 3
# stores landmark descriptors shorter than 1,064 (header "landmark_dim"; whitened crops), which
# versions 1 and 2 held zero-padded to 1,064; it is written only for such maps.
FORMAT_VERSION = 1
FORMAT_VERSION_INT8 = 2
FORMAT_VERSION_DIM = 3
READ_VERSIONS = (FORMAT_VERSION, FORMAT_VERSION_INT8, FORMAT_VERSION_DIM)
STORAGE_DTYPES = {"float16": np.float16, "int8": np.int8}

Method = Literal["landmarks", "holistic", "fusion"]


class DatabaseError(ValueError):
    """A database file is unreadable, truncated, of another version or from other encoder weights."""


class ConfigChangeError(DatabaseError):
    """A map described with other proposal/crop options than the recogniser's: refused unless
    the change is allowed (``allow_config_change``)."""


class MapWriteError(OSError):
    """A map file or folder could not be written; the message names it and says why (callers
    need not wrap it again)."""


class DuplicateKeyError(KeyError):
    """``add`` with a key the database already holds (nothing was written)."""

    def __str__(self) -> str:   # KeyError's own str() would show the message in quotes
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True)
class Match:
    key: str
    score: float
    method: str      # what was actually used: "holistic" when the landmark fallback fired
    n_mutual: int    # matched landmark pairs (0 for holistic)
    inliers: int = 0                      # matched pairs that passed spatial verification
    verified_score: float | None = None   # landmark score, those pairs in full, the others at
    #                                       verification.inconsistent_weight; None: not verified


@dataclass(frozen=True)
class ScoredImages:
    """One query scored against every stored image (arrays over the images, in storage order)."""

    scores: np.ndarray      # (B,) the ranking score of the method
    used: np.ndarray        # (B,) str: the method actually used per image ("holistic" on fallback)
    n_mutual: np.ndarray    # (B,) matched landmark pairs
    inliers: np.ndarray     # (B,) of those, the spatially consistent ones (0 when not verified)
    verified: np.ndarray    # (B,) bool: whether spatial verification scored this image
    landmark: np.ndarray    # (B,) the landmark-scale score (verified when verified), NaN if unscored
    keys: list
    unverified: np.ndarray | None = None   # (B,) the landmark score before verification (all mutual matches)


def calibrate_threshold(scores, correct) -> float | None:
    """The paper's tau: the lowest threshold whose accepted matches (score >= tau) are all correct.

    ``scores``: best-match scores of labelled queries; ``correct``: whether each was right.
    None when even the top-scoring match is wrong (no threshold gives 100 % precision).
    """
    s = np.asarray(scores, np.float64).reshape(-1)
    c = np.asarray(correct)
    # labels read as text ("False") would all be truthy: only booleans or 0/1 say right or wrong
    if c.size and c.dtype != bool and not (np.issubdtype(c.dtype, np.number) and np.isin(c, (0, 1)).all()):
        raise ValueError(f"correct must hold booleans (or 0/1), got {c.dtype} values")
    c = c.astype(bool).reshape(-1)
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


def is_positive_int(value) -> bool:
    """Whether ``value`` is a count >= 1: a Python or numpy integer, not a bool (k, a sequence
    length, a shard size; 2.5 or "3" would fail later with a bare TypeError)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 1


def zscore(scores: np.ndarray, moments: tuple[float, float] | None = None) -> np.ndarray:
    """(s - mean) / std over one query's database scores (or with the given ``moments``, (mean,
    std) taken over more images than these); a constant row becomes zeros."""
    mean, std = moments if moments is not None else (scores.mean(), scores.std())
    return (scores - mean) / std if std > 0 else np.zeros_like(scores)


def zscore_ceiling(n_images: int) -> float:
    """The highest per-query z-score over ``n_images`` scored images: with the population
    deviation no value of n exceeds sqrt(n - 1), nor does a weighted mean or the larger of two
    such z-scores (fusion)."""
    return float(np.sqrt(max(n_images - 1, 0)))


def scores_in_deviations(method: str, cfg) -> bool:
    """Whether ``method``'s scores are per-query z-scores (fusion's rules but "raw", or any
    method with ``query_norm = "zscore"``), so bounded by :func:`zscore_ceiling`."""
    return (method == "fusion" and cfg.fusion_rule != "raw") or cfg.query_norm == "zscore"


def score_ceiling(method: str, cfg, n_images: int, query_landmarks: int) -> float:
    """The highest score ``method`` can give a query over a map of ``n_images`` when its scores
    are in deviations (:func:`scores_in_deviations`): each z-score's :func:`zscore_ceiling` over
    the images it is taken over, the holistic one over the whole map with ``fusion_moments = "map"``."""
    scored = n_images_scored(method, cfg, n_images, query_landmarks)
    if cfg.query_norm == "zscore" or method != "fusion":
        return zscore_ceiling(scored)
    landmark = zscore_ceiling(scored)
    holistic = zscore_ceiling(n_images if cfg.fusion_moments == "map" else scored)
    if cfg.fusion_rule in ("zmax", "confidence"):   # the larger, or a convex mix, of the two
        return max(landmark, holistic)
    return cfg.fusion_weight * landmark + (1 - cfg.fusion_weight) * holistic


def n_images_scored(method: str, cfg, n_images: int, query_landmarks: int) -> int:
    """Over how many of a map's ``n_images`` a query's scores are compared: the holistic
    shortlist when the two-stage query uses one (a landmark method, a query with enough
    landmarks, a map larger than the shortlist), else every image (as :meth:`PlaceDatabase.score_images`)."""
    two_stage = method != "holistic" and 0 < cfg.shortlist < n_images and query_landmarks >= max(cfg.min_landmarks, 1)
    return cfg.shortlist if two_stage else n_images


def combine_scores(landmark: np.ndarray, holistic: np.ndarray, method: str, cfg,
                   holistic_moments: tuple[float, float] | None = None) -> np.ndarray:
    """One query's scores from its landmark-scale and holistic scores over the same images.

    The raw scales differ (landmark scores spread over a few hundredths, holistic cosines over
    tenths), so "fusion" first turns each cue into standard deviations above its mean over these
    images (per-query z-scores). ``fusion_rule = "zscore"`` (the default) mixes the two z-scores
    with ``fusion_weight`` (equal weights by default: neither cue wins everywhere, landmarks
    under viewpoint change, the whole image under season change). ``"confidence"`` mixes them
    with per-query weights (:func:`confidence_weighted`); ``"zmax"`` keeps, per image, the larger
    of the two; ``"raw"`` mixes the raw scores. ``holistic_moments``: the holistic
    cosines' (mean, deviation) over the whole map (``fusion_moments = "map"``), when these images
    are only its shortlist.
    """
    if method == "landmarks":
        return landmark
    if cfg.fusion_rule == "raw":
        return cfg.fusion_weight * landmark + (1 - cfg.fusion_weight) * holistic
    zl, zh = zscore(landmark), zscore(holistic, holistic_moments)
    if cfg.fusion_rule == "zmax":
        return np.maximum(zl, zh)
    if cfg.fusion_rule == "confidence":
        return confidence_weighted(zl, zh)
    return cfg.fusion_weight * zl + (1 - cfg.fusion_weight) * zh


def confidence_weighted(z_landmark: np.ndarray, z_holistic: np.ndarray) -> np.ndarray:
    """One query's two z-score vectors mixed with weights proportional to each one's maximum.

    A cue whose best image stands far above the rest is taken to be sure of this query, one with
    a flat profile not (under viewpoint change the landmark cue's best is the outlier and leads;
    measured in docs/ablations.md, `fusion_confidence`). The weights sum to 1, so the result stays
    in deviations (no higher than the larger z-score). Both cues flat (all z-scores 0) give zeros."""
    w_landmark, w_holistic = (float(z.max(initial=0.0)) for z in (z_landmark, z_holistic))   # never below 0
    total = w_landmark + w_holistic
    if total == 0:
        return np.zeros_like(z_landmark)
    return (w_landmark * z_landmark + w_holistic * z_holistic) / total


def fallback_scores(holistic: np.ndarray, n_query: int, db_counts: np.ndarray, cfg) -> np.ndarray:
    """Landmark-scale scores of image pairs that cannot be landmark-matched.

    The two whole images count as one matched landmark pair whose term is their holistic cosine,
    normalised as a pair in which each side has as many landmarks as the larger of the two (at
    least 1): one match among that many, as low as a single landmark match scores. A raw cosine
    (~0.45 for unrelated CALC images) would outrank every landmark score (true matches ~0.15 with
    50 landmarks, ~0.02 with 400, with or without match_baseline), and so would a pair normalised
    by the small side's own count (an 8x8 image against a query with 400 landmarks: cosine / 20,
    about twice a true match's score).
    """
    counts = np.maximum(np.maximum(np.asarray(db_counts, np.float64), int(n_query)), 1.0)
    return holistic * normaliser(counts, counts, cfg.normalization)


# options that change what a stored description holds (where the BING files lie does not).
# crops.whiten is compared by its effect, the header's landmarks_whitened: int8 maps are never
# whitened whatever it says, so the option alone must not make two int8 configs differ
_NOT_DESCRIBING = {"proposals.bing_dir", "proposals.allow_download", "crops.whiten"}


def check_threshold(threshold) -> None:
    """Refuse (ValueError) a relocalisation threshold that is not a finite number."""
    # any real number (numpy's integers and floats too) but a bool, which is no score
    if not isinstance(threshold, numbers.Real) or isinstance(threshold, (bool, np.bool_)) \
            or not np.isfinite(float(threshold)):
        raise ValueError(f"relocalise needs a finite threshold, got {threshold!r} (calibrate_threshold "
                         f"returns None when no threshold gives 100 % precision on its queries)")


def describing_options(config: dict | None) -> dict:
    """The flat proposal and crop options of a config dict (as saved in a map's header)."""
    out = {}
    if isinstance(config, dict):
        for section in ("proposals", "crops"):
            table = config.get(section)
            if isinstance(table, dict):
                out.update({f"{section}.{k}": v for k, v in table.items() if f"{section}.{k}" not in _NOT_DESCRIBING})
    return out


class MapPrecisionWarning(UserWarning):
    """A map whose descriptors were computed at another encoder precision (bf16 or fp32) than the
    recogniser computes at: close, but not equal (fusion z-scores differ by a few hundredths)."""


def _plain(value):
    """``value`` as a JSON header holds it (tuples as lists), so it compares equal to one read back."""
    return json.loads(json.dumps(value))


def recorded_describing(path, header: dict) -> list[dict]:
    """The describing option sets (flat, :func:`describing_options`) that a map's images were
    described with, first the header config's: the header's ``describing_configs``, or for a map
    from before that field its config's alone. More than one: the map mixes options."""
    sets = header.get("describing_configs")
    if sets is None:
        return [describing_options(header.get("config"))]
    if not (isinstance(sets, list) and sets and all(isinstance(s, dict) for s in sets)):
        raise DatabaseError(f"{path}: corrupt header (describing_configs is not a list of option tables)")
    # maps written before crops.whiten left the describing options record it: not compared
    kept = [{k: v for k, v in s.items() if k not in _NOT_DESCRIBING} for s in sets]
    return [s for i, s in enumerate(kept) if s not in kept[:i]]


def recorded_precisions(path, header: dict) -> list[dict | None]:
    """The resolved encoder precisions ({"crops": ..., "holistic": ...}) that a map's images were
    described at; None stands for images of a map from before the field (not recorded)."""
    precisions = header.get("encoder_precisions")
    if precisions is None:
        return [None]
    def ok(p) -> bool:
        return p is None or (isinstance(p, dict) and set(p) == {"crops", "holistic"}
                             and all(v is None or isinstance(v, str) for v in p.values()))

    if not (isinstance(precisions, list) and precisions and all(map(ok, precisions))):
        raise DatabaseError(f"{path}: corrupt header (encoder_precisions)")
    return precisions


def check_provenance_records(path, header: dict) -> None:
    """Refuse (DatabaseError) a header whose records of how its images were described are corrupt."""
    recorded_describing(path, header)
    recorded_precisions(path, header)


def precision_text(precision: dict | None) -> str:
    """ "bf16", or "bf16 crops, fp32 holistic" when the two encoders differ."""
    if precision is None:
        return "not recorded"
    crops, holistic = precision.get("crops"), precision.get("holistic")
    return str(crops) if crops == holistic else f"{crops} crops, {holistic} holistic"


def _merged(old: list, new: list) -> list:
    """``old`` and then the entries of ``new`` it lacks."""
    out = list(old)
    out.extend(x for x in new if x not in out)
    return out


def _merged_options(old: list[dict], new: list[dict]) -> list[dict]:
    """``old`` describing option sets and then those of ``new`` that differ from each of them in
    an option both have (a set from an older version lacks the options added since: its images
    were described as those options' defaults do, as :func:`check_compatible` assumes)."""
    out = list(old)
    for x in new:
        if not any(all(x[k] == o[k] for k in x.keys() & o.keys()) for o in out):
            out.append(x)
    return out


@dataclass(frozen=True)
class Comparison:
    """How a map's header compares with a recogniser (see :func:`compare_with`); each pair is
    (the map's, the recogniser's), None where they agree."""

    weights: tuple | None
    centre: tuple | None
    whitened: tuple | None
    describing_sets: list            # the map's describing option sets (more than one: mixed)
    options: dict                    # option -> (the map's distinct values, the recogniser's), where they differ
    precision: tuple | None          # (the map's recorded precisions that differ, the recogniser's)

    @property
    def mixed(self) -> bool:
        return len(self.describing_sets) > 1

    def options_text(self, skip: tuple = ()) -> str:
        return "; ".join(f"{k} = {' / '.join(map(repr, old))} in the map, {new!r} now"
                         for k, (old, new) in self.options.items() if k not in skip)

    def differences(self) -> list[str]:
        """One phrase per difference (empty when the recogniser describes as the map's images were)."""
        out = []
        if self.weights:
            out.append(f"CALC weights {self.weights[0]} in the map, {self.weights[1]} now")
        if self.centre:
            out.append(f"[crops] centre = {str(self.centre[0]).lower()} in the map, {str(self.centre[1]).lower()} now")
        if self.whitened:
            out.append(f"landmark whitening {'on' if self.whitened[0] else 'off'} in the map, "
                       f"{'on' if self.whitened[1] else 'off'} now")
        if self.mixed:
            out.append(f"the map mixes {len(self.describing_sets)} sets of describing options")
        if text := self.options_text(skip=("crops.centre",) if self.centre else ()):   # said once
            out.append(text)
        if self.precision:
            out.append(f"encoder precision {' and '.join(map(precision_text, self.precision[0]))} in the map, "
                       f"{precision_text(self.precision[1])} now")
        return out


def option_values(sets: list[dict], name: str) -> list:
    """The distinct values of option ``name`` across describing option sets, in order; a set
    without it (a map from a version before the option) adds none."""
    values = []
    for s in sets:
        if name in s and s[name] not in values:
            values.append(s[name])
    return values


def varying_options(sets: list[dict]) -> dict[str, list]:
    """The options whose values differ between describing option sets, with their values."""
    names = dict.fromkeys(k for s in sets for k in s)
    return {k: values for k in names if len(values := option_values(sets, k)) > 1}


def _header_flag(path, name: str, value) -> bool:
    """A header's true/false field; anything else (the string "false" is truthy) is corruption."""
    if not isinstance(value, bool):
        raise DatabaseError(f"{path}: corrupt header ({name} is {value!r}, not JSON true or false)")
    return value


def compare_with(path, header: dict, recognizer: PlaceRecognizer) -> Comparison:
    """Compare a map's header (a .npz header or a sharded map's manifest) with ``recognizer``,
    refusing nothing (DatabaseError only for a corrupt header)."""
    weights = header.get("weights_hash")
    stored_config = header.get("config")
    stored_crops = stored_config.get("crops") if isinstance(stored_config, dict) else None
    # maps from before the option were uncentred
    centred = _header_flag(path, "crops.centre", stored_crops.get("centre", False)) \
        if isinstance(stored_crops, dict) else False
    # maps from before the option were unwhitened; a map records whether whitening took effect
    whitened = _header_flag(path, "landmarks_whitened", header.get("landmarks_whitened", False))
    sets = recorded_describing(path, header)
    now = describing_options(recognizer.config.to_dict())
    options = {}
    for k, value_now in now.items():   # options a map from an older version lacks are not compared
        values = option_values(sets, k)
        if values and (len(values) > 1 or values[0] != value_now):
            options[k] = (values, value_now)
    precision_now = recognizer.encoder_precision
    # all the map's precisions, said when any differs (a map of bf16 and fp32 images is not "fp32")
    recorded = [p for p in recorded_precisions(path, header) if p is not None]
    differs = any(p != precision_now for p in recorded)

    def pair(stored, current):
        return None if stored == current else (stored, current)

    return Comparison(weights=pair(weights, recognizer.weights_hash),
                      centre=pair(centred, recognizer.config.crops.centre),
                      whitened=pair(whitened, recognizer.whitens_landmarks), describing_sets=sets, options=options,
                      precision=(recorded, precision_now) if differs else None)


def check_compatible(path, header: dict, recognizer: PlaceRecognizer, allow_config_change: bool,
                     n_images: int = 0) -> dict:
    """Refuse a map (DatabaseError naming ``path``) whose descriptors the recogniser cannot
    compare with its own: other CALC weights, other landmark centring, or (unless
    ``allow_config_change``) other proposal or crop options, or a map whose images were
    described with several sets of them. Returns the map's describing options (its header
    config's). Another encoder precision is not refused: a map of ``n_images`` images warns of
    it (:func:`warn_precision`)."""
    c = compare_with(path, header, recognizer)
    if c.weights:
        pair = (" (a hash a+b is the crop file's, then the whole-image file's; --weights alone makes one file "
                "describe both)") if "+" in f"{c.weights[0]}{c.weights[1]}" else ""
        raise DatabaseError(f"{path}: descriptors were made with CALC weights {c.weights[0]}, "
                            f"but the recogniser uses {c.weights[1]}{pair}; re-add the images")
    if c.centre:
        raise DatabaseError(f"{path}: landmarks were stored with [crops] centre = {str(c.centre[0]).lower()}, but the "
                            f"recogniser uses centre = {str(c.centre[1]).lower()}: set it "
                            f"to match or re-add the images (--allow-config-change does not cover this: centred and "
                            f"uncentred descriptors do not compare)")
    if c.whitened:
        stored_whitened = c.whitened[0]
        raise DatabaseError(f"{path}: landmarks were stored {'with' if stored_whitened else 'without'} the crop "
                            f"weights' landmark whitening, but the recogniser "
                            f"{'applies' if recognizer.whitens_landmarks else 'does not apply'} it: set "
                            f"[crops] whiten = {str(stored_whitened).lower()} or re-add the images (--allow-config-change does "
                            f"not cover this)")
    if c.mixed and not allow_config_change:
        listed = f" ({c.options_text()})" if c.options else ""
        raise ConfigChangeError(f"{path}: the map mixes images described with {len(c.describing_sets)} different "
                                f"sets of describing options{listed}, whose scores are not comparable: rebuild it "
                                f"with one config, or allow the mix explicitly (--allow-config-change)")
    if c.options and not allow_config_change:
        raise ConfigChangeError(f"{path}: the map was built with other describing options ({c.options_text()}): use "
                                f"its config, or allow the change explicitly (--allow-config-change)")
    warn_precision(path, c, recognizer, n_images)
    return c.describing_sets[0]


def warn_precision(path, c: Comparison, recognizer: PlaceRecognizer, n_images: int) -> None:
    """Warn (:class:`MapPrecisionWarning`) when a map's images were described at another resolved
    encoder precision than the recogniser's (config "auto" is bf16 on CPUs with fast bf16, fp32
    elsewhere), as the comparison ``c`` of its header says. Not refused: the descriptors are
    close. Maps without the record: no warning."""
    if not n_images or not c.precision:
        return
    stored, now = c.precision
    advice = (f"set precision = \"{stored[0]['crops']}\" in the config to score as the map was built"
              if len(stored) == 1 and len(set(stored[0].values())) == 1 else "re-add the images at one precision")
    warnings.warn(f"{path}: the map's descriptors were computed at encoder precision "
                  f"{' and '.join(map(precision_text, stored))}, the recogniser computes at {precision_text(now)} "
                  f"(precision = {recognizer.config.precision!r}): scores differ slightly (fusion z-scores by "
                  f"a few hundredths); {advice}", MapPrecisionWarning, stacklevel=4)


def resolved_path(path: str | Path) -> Path:
    """``path`` with its symbolic links resolved; a loop of links is an OSError naming it
    (Python 3.11's resolve() raises RuntimeError there)."""
    try:
        return Path(path).resolve()
    except RuntimeError:
        raise OSError(f"{path}: a loop of symbolic links") from None


_map_locks: dict[Path, FileLock] = {}   # one per map: filelock counts re-entries per thread itself
_map_locks_guard = threading.Lock()


@contextmanager
def map_lock(path: str | Path, on_wait: Callable[[Path], None] | None = None) -> Iterator[FileLock]:
    """The advisory lock of the map at ``path`` (filelock's OS lock on a hidden ``.<name>.lock``
    beside it, on POSIX and Windows alike), held for a ``with`` block: writers of one map take
    turns, across processes and threads. One lock object per map, which filelock makes reentrant
    within a thread, so ``db add`` can hold it from load to save while ``save`` takes it too.
    A lock file that cannot be made (an unwritable folder) is an OSError naming the map.
    ``on_wait(lock_path)`` is called once if another writer holds the lock (say so, then wait)."""
    resolved = resolved_path(path)
    lock_path = resolved.parent / f".{resolved.name}.lock"
    try:
        with _map_locks_guard:
            lock = _map_locks.get(resolved)
            if lock is None:
                resolved.parent.mkdir(parents=True, exist_ok=True)
                # made here first: filelock retries some failures to create it (on /proc, say) for ever
                os.close(os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o666))
                try:   # keep the file: deleting it on release lets two writers lock two different inodes
                    lock = FileLock(lock_path, preserve_lock_file=True)
                except TypeError:   # filelock 3, which never deletes it
                    lock = FileLock(lock_path)
                _map_locks[resolved] = lock
        try:
            lock.acquire(timeout=0 if on_wait else -1)
        except Timeout:   # only with on_wait: another writer has it
            on_wait(lock_path)
            lock.acquire()
    except OSError as exc:
        raise OSError(f"cannot lock map {path}: cannot create its lock file {lock_path}: "
                      f"{exc.strerror or exc}") from None
    try:
        yield lock
    finally:
        lock.release()


def umask_mode(mode: int) -> int:
    """``mode`` as the process's umask lets a new file have it."""
    umask = os.umask(0)
    os.umask(umask)
    return mode & ~umask


def fsync_dir(path: Path) -> None:
    """Make the names in folder ``path`` durable (renames, new files); a no-op where folders cannot be synced."""
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def kept_mode(target: Path) -> int:
    """The permissions a replacement of ``target`` gets: the file's own, or for a new file what
    the umask allows."""
    try:
        return stat.S_IMODE(os.stat(target).st_mode)
    except FileNotFoundError:
        return umask_mode(0o666)


def replace_atomically(target: Path, write: Callable[[IO[bytes]], object], mode: int, what: str) -> None:
    """Replace ``target`` with what ``write(f)`` writes: a temp file beside it (``.<name>.*.tmp``,
    permissions ``mode``), fsynced, renamed over it, the rename made durable. A crash leaves the
    old file; a failure removes the temp file, and an OSError becomes a :class:`MapWriteError`
    naming ``what`` (not the hidden temp file)."""
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException as exc:
        if tmp:
            Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise MapWriteError(f"{what}: {exc.strerror or exc}") from None
        raise
    fsync_dir(target.parent)


def _file_signature(path: Path) -> tuple[int, int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


HOLISTIC_NORM_TOLERANCE = 1e-3   # how far from 1 a holistic descriptor's L2 norm may be (float32 rounding: ~1e-6)


def off_unit_norms(holistic: np.ndarray) -> np.ndarray:
    """The L2 norms of the holistic descriptors (rows) that are neither unit length nor all zero
    (an all-black image's). Holistic scores are cosines clamped to [-1, 1]: an unnormalised
    descriptor would score 1.0 against every image."""
    h = np.atleast_2d(np.asarray(holistic, np.float32))
    norms = np.sqrt(np.einsum("ij,ij->i", h, h))
    return norms[(norms != 0) & (np.abs(norms - 1) > HOLISTIC_NORM_TOLERANCE)]


def check_description(desc: ImageDescription, key: str, storage: str | None, landmark_dim: int,
                      action: str = "add") -> None:
    """Refuse a description that a database of ``landmark_dim`` long landmark descriptors could not
    store faithfully (and ``load`` would refuse), or, as ``action`` "score" with ``storage`` None,
    one a query could not be scored with."""
    def bad(what: str) -> ValueError:
        return ValueError(f"cannot {action} {key!r}: {what}")

    n = len(desc.boxes)
    lm, boxes, hol = (np.asarray(x) for x in (desc.landmarks, desc.boxes, desc.holistic))
    if lm.shape != (n, landmark_dim) or boxes.shape != (n, 4) or hol.shape != (DESCRIPTOR_DIM,):
        raise bad(f"landmarks {lm.shape}, boxes {boxes.shape} and holistic {hol.shape} do not fit "
                  f"({n}, {landmark_dim}), ({n}, 4) and ({DESCRIPTOR_DIM},)"
                  + (" (the map's landmark descriptors are of another length: other crop weights or whitening)"
                     if lm.ndim == 2 and len(lm) == n and lm.shape[1] != landmark_dim else ""))
    for name, x in (("landmark descriptors hold", lm), ("boxes hold", boxes), ("holistic descriptor holds", hol)):
        if not np.issubdtype(x.dtype, np.number) or not np.isfinite(x).all():
            raise bad(f"its {name} NaN, infinity or non-numbers")
    if len(norm := off_unit_norms(hol)):
        raise bad(f"its holistic descriptor has L2 norm {norm[0]:.6g}, not 1 (CALC's descriptors are L2-normalised)")
    if n and (boxes[:, 2:] < boxes[:, :2]).any():   # the shape term of a negative size is NaN or infinite
        raise bad("a box has a negative width or height (boxes are x0, y0, x1, y1 with x1 >= x0, y1 >= y0)")
    if storage is None:
        limit = np.inf
    else:   # float16 holds up to 65504; an 8-bit scale (max / 255) must stay <= 1, as load checks
        limit = float(np.finfo(np.float16).max) if storage == "float16" else 255.0
    if lm.size and np.abs(lm).max() > limit:
        raise bad(f"landmark values up to {np.abs(lm).max():.4g} exceed what {storage} storage holds "
                  f"({limit:g}; CALC's descriptors are L2-normalised)")
    size = tuple(desc.image_size) if isinstance(desc.image_size, (tuple, list, np.ndarray)) else ()
    if len(size) != 2 or not all(isinstance(v, (int, np.integer)) and 0 < v < 2 ** 31 for v in size):
        raise bad(f"image_size must be two positive integers, got {desc.image_size!r}")


MAX_PAD = 10_000                  # the most landmarks per image a config allows (proposals.n_landmarks)
MEMBERS = ("header", "keys", "landmarks", "sizes", "boxes", "scales", "holistic", "counts", "image_size")


def read_npy_header(f, what: str) -> tuple[tuple, bool, np.dtype]:
    """(shape, fortran order, dtype) from the header of the .npy stream ``f``, left at its data;
    a format version numpy's readers do not know is a ValueError naming ``what``."""
    version = np.lib.format.read_magic(f)
    read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                   (2, 0): np.lib.format.read_array_header_2_0}.get(version)
    if read_header is None:
        raise ValueError(f"{what}: .npy format version {version}")
    return read_header(f)


def _read_members(path: Path, wanted=MEMBERS) -> dict[str, np.ndarray]:
    """The known arrays of a database file (those of ``wanted``), each checked before it is read:
    a regular file; a plain .npy member of no object dtype; no more bytes declared than the
    member stores; no member that inflates far beyond its compressed size. Unknown members are
    never read, so a small file cannot make ``load`` allocate much more than its own size."""
    problem = unreadable_reason(path)   # members are size-checked one by one below
    if problem:
        raise ValueError(problem)
    out = {}
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
        for name in wanted:
            member = f"{name}.npy"
            if member not in names:
                continue
            info = zf.getinfo(member)
            if info.file_size > max(100 * info.compress_size, 2**20):
                raise ValueError(f"member {member} inflates {info.compress_size:,} to {info.file_size:,} bytes")
            with zf.open(info) as f:
                shape, fortran, dtype = read_npy_header(f, f"member {member}")
                if dtype.hasobject:
                    raise ValueError(f"member {member} holds Python objects")
                declared = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
                if declared > info.file_size:
                    raise ValueError(f"member {member} declares {declared:,} bytes but stores {info.file_size:,}")
                data = f.read(declared)
                if len(data) != declared:
                    raise ValueError(f"member {member} is truncated")
            array = np.frombuffer(data, dtype=dtype)
            out[name] = (array.reshape(shape[::-1]).T if fortran else array.reshape(shape)).copy()
    return out


def _layout(storage: str, pad: int, landmark_dim: int) -> dict[str, tuple[tuple[int, ...], type]]:
    """Every stored array: its shape after the image axis, and its dtype. The per-landmark arrays
    (second axis = ``pad``) come first; 8-bit storage adds a scale and a code sum per landmark
    (score.Quantized; the code sums are derived from the codes, so never saved)."""
    per_landmark = {"landmarks": ((pad, landmark_dim), STORAGE_DTYPES[storage]),
                    "sizes": ((pad, 2), np.float32), "boxes": ((pad, 4), np.float32)}
    if storage == "int8":
        per_landmark.update(scales=((pad,), np.float32), code_sums=((pad,), np.int32))
    return {**per_landmark, "holistic": ((DESCRIPTOR_DIM,), np.float32), "counts": ((), np.int32),
            "image_size": ((2,), np.int32)}


PER_LANDMARK = ("landmarks", "sizes", "boxes", "scales", "code_sums")


def _dtype_ok(got: np.dtype, want: np.dtype) -> bool:
    """A saved array's dtype is usable: 8-bit codes exactly int8; otherwise the same kind
    (any float for floats, any integer for integers)."""
    if want == np.int8:
        return got == np.int8
    return got.kind == want.kind or (want.kind in "iu" and got.kind in "iu")


def _stored_landmarks(landmarks: np.ndarray, scales: np.ndarray | None, sums: np.ndarray | None
                      ) -> np.ndarray | Quantized:
    """What landmark_scores takes: the float16 array, or the 8-bit codes with their scales."""
    return landmarks if scales is None else Quantized(landmarks, scales, sums)


@dataclass(frozen=True)
class _Snapshot:
    n: int
    keys: list
    holistic: np.ndarray
    landmarks: np.ndarray
    sizes: np.ndarray
    counts: np.ndarray
    boxes: np.ndarray        # these two only for save(): taken with the rest, so all arrays agree
    image_size: np.ndarray
    scales: np.ndarray | None = None      # 8-bit storage only
    code_sums: np.ndarray | None = None

    @property
    def stored_landmarks(self) -> np.ndarray | Quantized:
        return _stored_landmarks(self.landmarks, self.scales, self.code_sums)

    def rows(self, pick: np.ndarray) -> "_Snapshot":
        """The snapshot of the images ``pick`` only, in that order."""
        arrays = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("n", "keys")}
        return _Snapshot(len(pick), [self.keys[i] for i in pick],
                         **{name: None if a is None else a[pick] for name, a in arrays.items()})


class PlaceDatabase:
    """A map of places in memory: described images under unique keys.

    ``add(key, image_or_description)`` describes and stores one image; ``query(image, k)`` gives
    the k best :class:`Match` es; ``relocalise(image, threshold)`` the best one only if its score
    reaches the threshold; ``score_images`` every stored image's scores. ``save(path)`` writes
    one ``.npz`` file atomically and ``load(path, recognizer)`` reads it back, refusing a map
    that other weights or describing options made. Queries may run from several threads while
    one adds; writers of one file take turns through a lock file beside it (``.NAME.lock``).
    Maps larger than memory: :class:`landmarks.ShardedMap`.
    """

    def __init__(self, recognizer: PlaceRecognizer, storage: str | None = None, landmark_dim: int | None = None):
        """An empty database; ``storage`` (default: the config's ``matching.storage``) is
        "float16" or "int8". ``landmark_dim``: the stored landmark descriptors' length, by default
        the recogniser's; 1,064 for shorter ones is the layout of a map from before version 3,
        which held whitened descriptors zero-padded (descriptions are then padded as they were)."""
        self.recognizer = recognizer
        self.landmark_dim = recognizer.landmark_dim if landmark_dim is None else landmark_dim
        if self.landmark_dim not in (recognizer.landmark_dim, DESCRIPTOR_DIM):
            raise ValueError(f"landmark_dim {self.landmark_dim}: the recogniser's descriptors have "
                             f"{recognizer.landmark_dim} values (or a map from before version 3 holds {DESCRIPTOR_DIM})")
        # (resolved path, file signature) of the file this was loaded from or last saved to:
        # save refuses to replace that file when another writer changed it in between
        self._origin: tuple[Path, tuple | None] | None = None
        self.stored_config: dict = {}   # describing options recorded in the loaded file
        # how the stored images were described (what save records): the full config of the first
        # ones, and every distinct set of describing options and of encoder precisions used
        self._first_config: dict | None = None
        self.describing_configs: list[dict] = []
        self.encoder_precisions: list[dict | None] = []
        self.storage = storage or recognizer.config.matching.storage
        if self.storage not in STORAGE_DTYPES:
            raise ValueError(f"unknown landmark storage {self.storage!r}; accepted: {', '.join(STORAGE_DTYPES)}")
        if self.storage == "int8" and recognizer.config.crops.centre:
            raise ValueError("int8 storage needs non-negative landmark descriptors: the recogniser centres "
                             "them ([crops] centre = true); set it to false for int8 storage")
        if self.storage == "int8" and recognizer.whitens_landmarks:
            raise ValueError("int8 storage needs non-negative landmark descriptors: the recogniser whitens "
                             "them (the crop weights' landmark whitening); set [crops] whiten = false for int8 storage")
        self._lock = threading.Lock()
        self._keys: list[str] = []
        self._index: dict[str, int] = {}
        self._n = 0
        self._alloc(capacity=16, pad=recognizer.config.proposals.n_landmarks)
        self._holistic_index: HolisticIndex | None = None   # of the first _holistic_index.n images
        self._index_build = threading.Lock()
        self._cosine_moments: CosineMoments | None = None   # of the first _cosine_moments.n images

    # -- storage ----------------------------------------------------------------------------
    def _alloc(self, capacity: int, pad: int) -> None:
        old_n = self._n
        new = {name: np.zeros((capacity, *tail), dtype)
               for name, (tail, dtype) in _layout(self.storage, pad, self.landmark_dim).items()}
        if old_n:
            p = min(pad, self._arrays["landmarks"].shape[1])
            for name, array in new.items():
                old = self._arrays[name][:old_n]
                if name in PER_LANDMARK:
                    array[:old_n, :p] = old[:, :p]
                else:
                    array[:old_n] = old
        self._arrays = new

    def __len__(self) -> int:
        return self._n

    def __contains__(self, key: str) -> bool:
        return key in self._index

    @property
    def keys(self) -> list[str]:
        return list(self._keys[: self._n])

    def description(self, key: str) -> ImageDescription:
        """The stored description of ``key`` (landmarks come back as float32)."""
        if key not in self._index:
            raise KeyError(f"no image {key!r} in the database")
        i = self._index[key]
        a = self._arrays
        n = int(a["counts"][i])
        w, h = a["image_size"][i]
        stored = _stored_landmarks(a["landmarks"], a.get("scales"), a.get("code_sums"))[i, :n]
        landmarks = stored.dequantize() if isinstance(stored, Quantized) else stored.astype(np.float32)
        return ImageDescription(boxes=a["boxes"][i, :n].copy(), landmarks=self.as_described(landmarks),
                                holistic=a["holistic"][i].copy(), image_size=(int(w), int(h)))

    def add(self, key: str, item) -> ImageDescription:
        """Add an image (array or file path) or a ready ImageDescription under a unique key.

        What ``load`` would refuse is refused here, before anything is written, so that ``save``
        can never write a file that ``load`` refuses (ValueError naming the key)."""
        if not isinstance(key, str) or not key:
            raise ValueError("database keys must be non-empty strings")
        if "\x00" in key:   # numpy's fixed-width strings drop trailing NULs on save
            raise ValueError(f"database key {key!r} contains a NUL character")
        desc = item if isinstance(item, ImageDescription) else self.recognizer.describe(item)
        stored = self.as_stored(desc, key)
        check_description(stored, key, self.storage, self.landmark_dim)
        config = self.recognizer.config.to_dict()   # what described it, recorded with it below
        options, precision = _plain(describing_options(config)), self.recognizer.encoder_precision
        n_lm = desc.n_landmarks
        row = {"landmarks": stored.landmarks, "sizes": desc.box_sizes, "boxes": desc.boxes}
        if self.storage == "int8":      # quantised before any write: it refuses negative descriptors
            q = quantize_8bit(stored.landmarks)
            row.update(landmarks=q.codes, scales=q.scale, code_sums=q.code_sum)
        with self._lock:
            if key in self._index:
                raise DuplicateKeyError(f"key {key!r} is already in the database")
            capacity, pad = self._arrays["landmarks"].shape[:2]
            if self._n == capacity or n_lm > pad:
                self._alloc(max(2 * capacity, 16) if self._n == capacity else capacity, max(pad, n_lm))
            i = self._n
            a = self._arrays
            for name, values in row.items():
                a[name][i, :n_lm] = values
                a[name][i, n_lm:] = 0
            a["holistic"][i] = desc.holistic
            a["counts"][i] = n_lm
            a["image_size"][i] = desc.image_size
            self._keys.append(key)
            self._index[key] = i
            self._n = i + 1  # published last: a concurrent snapshot never sees a half-written row
            if self._first_config is None:
                self._first_config = config
            self.describing_configs = _merged_options(self.describing_configs, [options])
            self.encoder_precisions = _merged(self.encoder_precisions, [precision])
            self._holistic_index = None   # it lacks the new image; the next query that needs one builds it
        return desc

    def as_stored(self, desc: ImageDescription, key: str = "query", action: str = "add") -> ImageDescription:
        """``desc`` as this map compares it: as it is (check_description then checks its length),
        or, in a map from before version 3 whose whitened landmark descriptors were zero-padded to
        1,064, padded the same way: only a description of the recogniser's length, since one of
        1,064 values is unwhitened and would pass as padded (ValueError naming ``key``)."""
        d = self.recognizer.landmark_dim
        if self.landmark_dim == d:
            return desc
        lm = np.asarray(desc.landmarks)
        if lm.ndim != 2 or lm.shape[1] != d:
            raise ValueError(f"cannot {action} {key!r}: landmark descriptors {lm.shape}, but this map (from before "
                             f"format 3, its whitened descriptors zero-padded) takes the recogniser's {d} values")
        return replace(desc, landmarks=np.pad(lm, ((0, 0), (0, self.landmark_dim - d))))

    def as_described(self, landmarks: np.ndarray) -> np.ndarray:
        """Stored landmark descriptors (N, landmark_dim) as the recogniser makes them: without the
        zero padding of a map from before version 3 (:meth:`as_stored`)."""
        return landmarks[:, :self.recognizer.landmark_dim]

    def _snapshot(self) -> _Snapshot:
        with self._lock:
            n = self._n
            return _Snapshot(n, self._keys[:n], **{name: array[:n] for name, array in self._arrays.items()})

    # -- querying ---------------------------------------------------------------------------
    def scores(self, query: ImageDescription, method: Method | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """Score one description against every stored image.

        Returns (scores (B,), method used per image (B,) str array, matched pairs (B,), keys);
        :meth:`score_images` has the rest (inliers, verified landmark scores).
        """
        s = self.score_images(query, method)
        return s.scores, s.used, s.n_mutual, s.keys

    def score_images(self, query: ImageDescription, method: Method | None = None, *,
                     shortlist_only: bool = False) -> ScoredImages:
        """Score one description against every stored image.

        A pair where the query or the stored image has fewer than ``matching.min_landmarks``
        landmarks is scored by :func:`fallback_scores`: holistic cosine on the landmark scale
        (under fusion, a query without landmarks thus fuses two holistic cues, one scaled by
        each stored image's landmark count). With ``verification.enabled`` a landmark-matched
        pair's score counts its spatially consistent matches in full and the others at
        ``verification.inconsistent_weight`` (verify.py). Fusion z-scores
        are taken over the shortlisted images, so with a shortlist shorter than the map they
        depend on the shortlist; with ``fusion_moments = "map"`` the holistic one is taken over
        the whole map.

        Ranking every image takes every holistic cosine, so the shortlist is picked exactly from
        them whatever ``matching.shortlist_index`` says. ``shortlist_only`` (what :meth:`query`
        asks for when its k best all come from the shortlist): with a FAISS index, score only the
        shortlisted images (``keys`` says which), found without the holistic cosine of every
        stored image; their scores are the ones they would get among all.
        """
        cfg = self.recognizer.config.matching
        verify_cfg = self.recognizer.config.verification
        method = method or cfg.method
        if method not in ("landmarks", "holistic", "fusion"):
            raise ValueError(f"unknown method {method!r}; accepted: 'landmarks', 'holistic', 'fusion'")
        if not isinstance(query, ImageDescription):
            raise TypeError(f"query must be an ImageDescription (recognizer.describe(image)), "
                            f"got {type(query).__name__}; query() also takes images")
        query = self.as_stored(query, "query", "score")
        check_description(query, "query", None, self.landmark_dim, action="score")   # shapes, NaN, the holistic norm
        snap = self._snapshot()
        # when the code below shortlists (a landmark method, a query with landmarks, a large map)
        two_stage = n_images_scored(method, cfg, snap.n, query.n_landmarks) < snap.n
        map_moments = method == "fusion" and cfg.fusion_moments == "map"
        moments = None   # the holistic cosines' (mean, deviation) over the whole map, when fusion asks
        if shortlist_only and two_stage and cfg.shortlist_index != "numpy":
            pick = self._shortlist_index(snap).search(query.holistic, cfg.shortlist)
            if len(pick) == cfg.shortlist:   # HNSW may find fewer: then every image is ranked
                if map_moments:   # of every image, from sums over the map: none of the others is scored
                    moments = self._map_moments(snap).mean_std(query.holistic)
                # these rows only, in storage order as below; as many as the shortlist, they are
                # scored exhaustively, which is how they are scored among all
                snap = snap.rows(np.sort(pick))
        hol = holistic_scores(query.holistic, snap.holistic)
        if map_moments and moments is None:
            moments = (float(hol.mean()), float(hol.std())) if snap.n else None
        used = np.full(snap.n, "holistic", dtype=object)
        n_mutual = np.zeros(snap.n, np.int64)
        inliers = np.zeros(snap.n, np.int64)
        verified = np.zeros(snap.n, bool)
        if method == "holistic" or snap.n == 0:
            scores = zscore(hol) if cfg.query_norm == "zscore" else hol
            none = np.full(snap.n, np.nan)
            return ScoredImages(scores, used.astype(str), n_mutual, inliers, verified, none, snap.keys, none)
        # a pair without enough landmarks is scored on the landmark scale all the same
        lm = fallback_scores(hol, query.n_landmarks, snap.counts, cfg)
        unverified = lm.copy()
        in_list = np.ones(snap.n, bool)
        ok = np.zeros(snap.n, bool)
        if query.n_landmarks >= max(cfg.min_landmarks, 1):
            ok = snap.counts >= max(cfg.min_landmarks, 1)
            # two-stage for large maps: holistic shortlist, then landmark re-ranking of it only
            if 0 < cfg.shortlist < snap.n:
                pick = np.sort(top_k(hol, cfg.shortlist))   # storage order, as a FAISS shortlist is scored
                in_list[:] = False
                in_list[pick] = True
            else:
                pick = slice(None)  # exhaustive: a view, not a fancy-indexed copy of the whole store
            counts = snap.counts[pick]
            matches = landmark_matches(query.landmarks, query.box_sizes, snap.stored_landmarks[pick],
                                       snap.sizes[pick], counts, cfg)
            norm = normaliser(query.n_landmarks, counts, cfg.normalization)
            n_mutual[pick] = matches.matched.sum(axis=0)
            every_match = matches.terms.sum(axis=0) * norm
            unverified[pick] = np.where(ok[pick], every_match, unverified[pick])
            if verify_cfg.enabled:
                scored, inliers[pick] = verified_scores(query.boxes, query.image_size, snap.boxes[pick],
                                                        snap.image_size[pick], matches, norm, verify_cfg)
                verified[pick] = ok[pick]
            else:
                scored = every_match
            lm[pick] = np.where(ok[pick], scored, lm[pick])
        scores = np.empty(snap.n)
        scores[in_list] = combine_scores(lm[in_list], hol[in_list], method, cfg, moments)
        if cfg.query_norm == "zscore":   # over the scored images only, not the filler below
            scores[in_list] = zscore(scores[in_list])
        # images outside the shortlist rank below every shortlisted one, in holistic order
        scores[~in_list] = scores[in_list].min() - 2.0 + hol[~in_list]
        used[in_list & ok] = method
        scored_here = in_list & ok
        return ScoredImages(scores, used.astype(str), np.where(scored_here, n_mutual, 0),
                            np.where(scored_here, inliers, 0), verified & scored_here,
                            np.where(in_list, lm, np.nan), snap.keys, np.where(in_list, unverified, np.nan))

    def _shortlist_index(self, snap: _Snapshot) -> HolisticIndex:
        """The FAISS index of the snapshot's holistic descriptors: the map's current one when it
        covers exactly the snapshot's images, else a new one, kept for later queries if no image
        was added while it was built."""
        cfg = self.recognizer.config.matching
        settings = IndexSettings(cfg.shortlist_index, cfg.hnsw_m, cfg.hnsw_ef_search)

        def current(index: HolisticIndex | None) -> bool:   # rows only ever append: same n, same rows
            return index is not None and index.n == snap.n and index.settings == settings

        if current(index := self._holistic_index):
            return index
        with self._index_build:   # one build at a time: a query arriving meanwhile waits, then reuses it
            if current(index := self._holistic_index):
                return index
            index = HolisticIndex(snap.holistic, settings)
            with self._lock:
                if self._n == index.n:
                    self._holistic_index = index
        return index

    def _map_moments(self, snap: _Snapshot) -> CosineMoments:
        """The :class:`CosineMoments` of the snapshot's holistic descriptors, extended by the rows
        added since they were last summed (rows only ever append) and kept for later queries."""
        kept = self._cosine_moments
        if kept is None or kept.n > snap.n:
            kept = CosineMoments.empty(snap.holistic.shape[1])
        if kept.n < snap.n:
            kept = kept.extended(snap.holistic[kept.n:snap.n])
            with self._lock:
                if self._cosine_moments is None or self._cosine_moments.n < kept.n:
                    self._cosine_moments = kept
        return kept

    def query(self, image, k: int = 5, method: Method | None = None) -> list[Match]:
        """The k best matches, best first. An empty database gives an empty list."""
        if not is_positive_int(k):
            raise ValueError(f"k must be a positive integer, got {k!r}")
        desc = image if isinstance(image, ImageDescription) else self.recognizer.describe(image)
        # images outside the shortlist rank below it: k within it needs no ranking of the rest
        s = self.score_images(desc, method, shortlist_only=k <= self.recognizer.config.matching.shortlist)
        if len(s.scores) == 0:
            return []
        top = np.argsort(-s.scores, kind="stable")[:k]
        return [Match(s.keys[i], float(s.scores[i]), str(s.used[i]), int(s.n_mutual[i]), int(s.inliers[i]),
                      float(s.landmark[i]) if s.verified[i] else None) for i in top]

    def relocalise(self, image, threshold: float, method: Method | None = None) -> Match | None:
        """High-precision mode: the best match only when its score reaches ``threshold``."""
        return self.relocalise_with_best(image, threshold, method)[0]

    def relocalise_with_best(self, image, threshold: float, method: Method | None = None
                             ) -> tuple[Match | None, Match | None]:
        """(what :meth:`relocalise` gives, the best match whatever its score or None for an empty
        map), from one scoring: a miss can say how far off the best was without scoring again."""
        check_threshold(threshold)
        best = self.query(image, k=1, method=method)
        best = best[0] if best else None
        return (best if best is not None and best.score >= threshold else None), best

    # -- persistence ------------------------------------------------------------------------
    def provenance(self) -> dict:
        """What a saved map records of how its descriptors were made (checked by check_compatible).

        ``config``: the full config the map's first images were described with (a loaded map's
        own, not the recogniser's); ``describing_configs``: every distinct set of describing
        options its images were described with (more than one only when additions were allowed
        other options: the map then says it mixes them); ``encoder_precisions``: the resolved
        encoder precisions likewise (None for images of a map from before the record). An empty
        map records the recogniser's."""
        now = self.recognizer.config.to_dict()
        with self._lock:
            n, first = self._n, self._first_config
            sets, precisions = list(self.describing_configs), list(self.encoder_precisions)
        if n and first is not None:
            config = _plain(first)     # a copy: the storage is set below
        else:
            config = now
        if not n or not sets:
            sets = [_plain(describing_options(now))]
        if not n or not precisions:
            precisions = [self.recognizer.encoder_precision]
        if not isinstance(config.get("matching"), dict):
            config["matching"] = {}
        config["matching"]["storage"] = self.storage      # what the map holds, whatever the recogniser says
        return {"storage": self.storage, "weights_hash": self.recognizer.weights_hash, "config": config,
                "landmarks_whitened": self.recognizer.whitens_landmarks, "landmark_dim": self.landmark_dim,
                "describing_configs": sets, "encoder_precisions": precisions}

    def _take_provenance(self, path, header: dict, n: int) -> None:
        """Keep what a loaded header says of how the map's ``n`` images were described (an empty
        map holds none: it records what describes its first additions)."""
        config = header.get("config")
        self._first_config = config if n and isinstance(config, dict) else None
        self.describing_configs = recorded_describing(path, header) if n else []
        self.encoder_precisions = recorded_precisions(path, header) if n else []

    def save(self, path: str | Path) -> None:
        """Write atomically: temp file in the same folder, fsync, rename. A crash mid-save
        leaves any previous file at ``path`` intact.

        Writers of one map take turns (:func:`map_lock`); a map that another writer replaced
        since this one loaded or saved it is not overwritten (DatabaseError: load it again). A
        symlinked path is written through to its target, the file keeps its permissions, and
        temp files of earlier saves that were killed are removed."""
        path = Path(path)
        target = resolved_path(path) if path.is_symlink() else path
        snap = self._snapshot()
        n = snap.n
        version = FORMAT_VERSION_INT8 if self.storage == "int8" else FORMAT_VERSION
        header = {"format": FORMAT_NAME, "version": FORMAT_VERSION_DIM if self.landmark_dim != DESCRIPTOR_DIM else version,
                  **self.provenance(), "n_images": n}
        arrays = {"header": np.array(json.dumps(header)),
                  "keys": np.array(snap.keys, dtype=np.str_) if n else np.zeros(0, dtype="<U1"),
                  **{name: getattr(snap, name) for name in _layout(self.storage, 0, self.landmark_dim)
                     if name != "code_sums"}}
        target.parent.mkdir(parents=True, exist_ok=True)
        with map_lock(target):
            if self._origin is not None and self._origin[0] == target.resolve() \
                    and _file_signature(target) not in (None, self._origin[1]):
                raise DatabaseError(f"{path}: another writer replaced this map after it was loaded here; "
                                    f"not overwriting it (load it again and repeat the additions)")
            # under the lock: nobody is writing them (the name escaped: `m[1].npz` must not match m1's)
            for stale in target.parent.glob(f".{glob.escape(target.name)}.*.tmp"):
                stale.unlink(missing_ok=True)
            replace_atomically(target, lambda f: np.savez(f, **arrays), kept_mode(target),
                               f"cannot save the map {path}")
            self._origin = (target.resolve(), _file_signature(target))

    @classmethod
    def load(cls, path: str | Path, recognizer: PlaceRecognizer, allow_config_change: bool = False
             ) -> "PlaceDatabase":
        """Read a saved database; refuses corrupt files, other versions and other encoder weights,
        and (unless ``allow_config_change``) a recogniser whose proposal or crop options differ
        from those the map's descriptors were made with, or a map that mixes such options: its
        queries and additions would not be comparable with what is stored. Another encoder
        precision is warned about (:class:`MapPrecisionWarning`), not refused."""
        path = Path(path)
        signature = _file_signature(path)
        f = _read_map_file(path)
        stored_describing = check_compatible(path, f.header, recognizer, allow_config_change, f.n)
        n, pad, storage = f.n, f.pad, f.storage
        arrays = dict(f.arrays)
        if stored_landmark_dim(path, f.header, recognizer) != recognizer.landmark_dim:
            # a map from before version 3: its whitened descriptors zero-padded, kept without the zeros
            lm = arrays["landmarks"]
            if np.any(lm[..., recognizer.landmark_dim:]):
                raise DatabaseError(f"{path}: whitened landmark descriptors with values past the whitening's "
                                    f"{recognizer.landmark_dim} dimensions (corrupt file)")
            arrays["landmarks"] = lm[..., :recognizer.landmark_dim]
        db = cls(recognizer, storage=storage)   # the file's storage, whatever the config says
        db._alloc(capacity=max(n, 16), pad=max(pad, recognizer.config.proposals.n_landmarks))
        for name, array in arrays.items():
            if name in PER_LANDMARK:
                db._arrays[name][:n, :pad] = array
            else:
                db._arrays[name][:n] = array
        if storage == "int8":
            db._arrays["code_sums"][:n, :pad] = code_sums(arrays["landmarks"])
        db._keys = f.keys
        db._index = {k: i for i, k in enumerate(f.keys)}
        db._n = n
        db._origin = (path.resolve(), signature)
        db.stored_config = stored_describing
        db._take_provenance(path, f.header, n)
        return db


def padded_layout(header: dict) -> bool:
    """Whether a map's header or manifest says it holds the older layout: whitened landmark
    descriptors zero-padded to 1,064 (this version writes it too, adding to such a map)."""
    return header.get("landmark_dim", DESCRIPTOR_DIM) == DESCRIPTOR_DIM and header.get("landmarks_whitened") is True


def stored_landmark_dim(path, header: dict, recognizer: PlaceRecognizer) -> int:
    """The length of a map's stored landmark descriptors (its header's ``landmark_dim``; 1,064 in
    a map from before version 3), checked against the recogniser's after check_compatible: equal,
    or 1,064 in such an older map of whitened descriptors, which it held zero-padded. Anything
    else is a DatabaseError naming ``path``."""
    dim = header.get("landmark_dim", DESCRIPTOR_DIM)
    if dim != recognizer.landmark_dim and not padded_layout(header):
        raise DatabaseError(f"{path}: landmark descriptors of {dim} values, but the recogniser makes "
                            f"{recognizer.landmark_dim} (corrupt map, or another landmark whitening)")
    return dim


def header_landmark_dim(path, header: dict, dim_version: bool) -> int:
    """A header's ``landmark_dim``: in a file of the version that stores shorter descriptors
    (``dim_version``) required and below 1,064, else 1,064 if given at all (DatabaseError naming
    ``path``)."""
    dim = header.get("landmark_dim", DESCRIPTOR_DIM)
    ok = isinstance(dim, int) and not isinstance(dim, bool) and 1 <= dim <= DESCRIPTOR_DIM
    if not ok or (dim_version and (dim == DESCRIPTOR_DIM or "landmark_dim" not in header)) \
            or (not dim_version and dim != DESCRIPTOR_DIM):
        raise DatabaseError(f"{path}: corrupt header (landmark_dim {header.get('landmark_dim')!r} "
                            f"in a version {header.get('version')!r} map)")
    return dim


@dataclass(frozen=True)
class _MapFile:
    header: dict
    n: int
    pad: int
    storage: str
    keys: list
    arrays: dict      # name -> (n, pad, ...) or (n, ...) array of the storage's dtype (no code sums)


def _check_n_images(path, n) -> None:
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise DatabaseError(f"{path}: corrupt header (n_images = {n!r})")


def _read_map_file(path: Path, arrays: bool = True) -> _MapFile:
    """Read and check a map file without a recogniser: what ``load`` refuses as unreadable,
    corrupt or of another version is refused here (DatabaseError naming ``path``). Without
    ``arrays``: the header and the keys only (``arrays`` is then empty)."""
    if path.is_dir():   # the one-file map's reader would say only "ValueError: a folder"
        from .shards import is_sharded_map

        raise DatabaseError(f"{path}: a folder, not a map file" + (
            " (a sharded map: open it with ShardedMap.open)" if is_sharded_map(path) else ""))
    try:
        data = _read_members(path, MEMBERS if arrays else ("header", "keys"))
    except FileNotFoundError:
        raise DatabaseError(f"{path}: no such database file") from None
    except MemoryError:
        raise DatabaseError(f"{path}: its arrays do not fit in memory (corrupt or hostile file)") from None
    except Exception as exc:   # zipfile and numpy's header parser raise many types on damage
        raise DatabaseError(f"{path}: not a readable database file (truncated or corrupt: "
                            f"{type(exc).__name__}: {exc})") from None
    if "header" not in data:
        raise DatabaseError(f"{path}: not a landmarks database (missing header)")
    try:
        header = json.loads(str(data["header"]))
    except (ValueError, RecursionError):   # bad JSON, JSON nested too deep, a 4,300-digit integer
        raise DatabaseError(f"{path}: corrupt header") from None
    if not isinstance(header, dict):
        raise DatabaseError(f"{path}: corrupt header (not a JSON object)")
    if header.get("format") != FORMAT_NAME:
        raise DatabaseError(f"{path}: not a landmarks database (format {header.get('format')!r})")
    version = header.get("version")
    if version not in READ_VERSIONS or isinstance(version, bool):
        raise DatabaseError(f"{path}: database format version {version!r}; "
                            f"this version of landmarks reads versions {', '.join(map(str, READ_VERSIONS))}")
    storage = header.get("storage", "float16")
    if storage != ("int8" if version == FORMAT_VERSION_INT8 else "float16"):   # int8 is never whitened
        raise DatabaseError(f"{path}: corrupt header (storage {storage!r} in a version {version} file)")
    landmark_dim = header_landmark_dim(path, header, version == FORMAT_VERSION_DIM)
    check_provenance_records(path, header)
    n = header.get("n_images")
    if not arrays:
        if "keys" not in data:
            raise DatabaseError(f"{path}: not a landmarks database (missing keys)")
        _check_n_images(path, n)
        if data["keys"].dtype.kind != "U" or data["keys"].shape != (n,):
            raise DatabaseError(f"{path}: keys do not fit the header's {n} images (corrupt file)")
        return _MapFile(header, n, 0, storage, _checked_keys(path, data["keys"], n), {})
    lm = data.get("landmarks")
    pad = lm.shape[1] if lm is not None and lm.ndim == 3 else 0     # a wrong ndim fails the shape check
    if pad > MAX_PAD:
        raise DatabaseError(f"{path}: {pad} landmarks per image declared, more than the {MAX_PAD} a "
                            f"recogniser can make (corrupt file)")
    layout = {name: spec for name, spec in _layout(storage, pad, landmark_dim).items() if name != "code_sums"}
    if missing := ({"keys"} | set(layout)) - set(data):
        raise DatabaseError(f"{path}: not a landmarks database (missing {', '.join(sorted(missing))})")
    _check_n_images(path, n)
    wrong = [name for name, (_, dtype) in layout.items() if not _dtype_ok(data[name].dtype, np.dtype(dtype))]
    if wrong or data["keys"].dtype.kind != "U":
        raise DatabaseError(f"{path}: unexpected data type of {', '.join(wrong or ['keys'])} (corrupt file)")
    shapes_ok = len(data["keys"]) == n and all(data[name].shape == (n, *tail) for name, (tail, _) in layout.items())
    if not shapes_ok or (n and (data["counts"].min() < 0 or data["counts"].max() > pad)):
        raise DatabaseError(f"{path}: inconsistent array shapes (corrupt file)")
    for name in (name for name in layout if data[name].dtype.kind == "f"):
        if not np.isfinite(data[name]).all():
            raise DatabaseError(f"{path}: {name} contain NaN or infinity (corrupt file)")
    # as add() refuses them (check_description): the shape term of a negative size is NaN or infinite
    if n and ((data["sizes"] < 0).any() or (data["boxes"][..., 2:] < data["boxes"][..., :2]).any()):
        raise DatabaseError(f"{path}: a box of negative width or height (corrupt file)")
    # a scale is max/255 of a descriptor: negative or huge ones are corruption, not data
    if storage == "int8" and n and not (0 <= data["scales"].min() and data["scales"].max() <= 1):
        raise DatabaseError(f"{path}: scales outside [0, 1] (corrupt file)")
    keys = _checked_keys(path, data["keys"], n)
    # what add() refuses (check_description): a stored size scales the verification's tolerances
    check_image_sizes(path, data["image_size"], "corrupt file")   # before the int32 cast wraps them
    typed = {}
    for name, (_, dtype) in layout.items():
        array = data[name]
        if array.dtype != np.dtype(dtype):
            with np.errstate(over="ignore"):   # a too-large value becomes inf here and is refused below
                array = array.astype(dtype)
        typed[name] = array
    # float32 values above 65504 are finite in the file but infinite in float16 storage
    if not all(np.isfinite(a).all() for a in typed.values() if a.dtype.kind == "f"):
        raise DatabaseError(f"{path}: values too large for {storage} storage (corrupt file)")
    if len(norm := off_unit_norms(typed["holistic"])):
        raise DatabaseError(f"{path}: a holistic descriptor of L2 norm {norm[0]:.6g}, not 1 (corrupt file)")
    return _MapFile(header, n, pad, storage, keys, typed)


def check_image_sizes(path, sizes: np.ndarray, what: str) -> None:
    """Refuse stored image sizes that add() refuses (check_description): each in 1 .. 2**31 - 1.
    A stored size scales the verification's tolerances."""
    if len(sizes) and not (sizes.min() > 0 and sizes.max() < 2 ** 31):
        bad = int(sizes.min()) if sizes.min() <= 0 else int(sizes.max())
        raise DatabaseError(f"{path}: an image size of {bad} pixels ({what})")


def _checked_keys(path, stored: np.ndarray, n: int) -> list[str]:
    """A map file's keys, refused as add() refuses them: empty, holding NUL, or repeated."""
    keys = [str(k) for k in stored]
    if not all(keys) or any("\x00" in k for k in keys):
        raise DatabaseError(f"{path}: an empty key or one holding a NUL character (corrupt file)")
    if len(set(keys)) != n:
        raise DatabaseError(f"{path}: duplicate keys (corrupt file)")
    return keys


def inspect_map_file(path: str | Path, verify: bool = False) -> dict:
    """What a map file says of itself, with no recogniser (``db info``): its header, image count
    and first keys. Reads the header and the keys only; ``verify``: every array too, checked as
    :meth:`PlaceDatabase.load` checks them (DatabaseError naming ``path``)."""
    f = _read_map_file(Path(path), arrays=verify)
    return {"header": f.header, "n_images": f.n, "keys_head": f.keys[:10]}
