"""Sequence matching in the style of SeqSLAM (Milford & Wyeth, ICRA 2012), over score matrices.

A robot sees its frames in order, and so were the database's images taken. A single frame's best
match may be wrong; a run of frames rarely agrees on a wrong place. So query frame q is scored
against database image d by the best straight path through the last ``length`` query frames
that ends at (q, d): frame q - k is compared with database image d - v * k (rounded), for a
constant velocity v (database images per query frame) from a range. A negative velocity is a
path through the database backwards (a loop's revisit driven the other way). Near the start of the
queries a path is shorter (the frames that exist); a step before the database's first image
scores its row's mean (0 when rows are normalised), so that short paths near the database's
start do not win by their noise alone.

A path's score is the sum of its k single-frame z-scores divided by sqrt(k) (``path_score =
"stouffer"``, Stouffer's combination of z-scores: a path of chance matches scores about as high
whatever its length, and a path of true ones the higher the more frames agree), or their mean
(``"mean"``). The two rank a query's candidates alike, since all its paths have the same k; they
differ across queries: by the mean, a query's first frame, its path only itself, is as confident
as a query with a full path of agreeing frames, and one wrong first frame ends recall at 100 %
precision.

Each query's row is first turned into z-scores over the database (``normalise``, SeqSLAM's
local contrast enhancement in spirit), so that every frame of a path weighs the same whatever
the scale of its scores. NaN marks a pair that was not scored (outside a two-stage shortlist):
the z-scores are taken over the scored pairs, and an unscored one counts as the row's mean (0).
"""
from __future__ import annotations

from collections import deque

import numpy as np

from .database import Match, PlaceDatabase, check_threshold, is_positive_int, zscore
from .recognizer import ImageDescription


def velocities(min_velocity: float = 0.8, max_velocity: float = 1.25, n: int = 5) -> np.ndarray:
    """``n`` velocities evenly from ``min_velocity`` to ``max_velocity`` (one when they are equal)."""
    if not (np.isfinite(min_velocity) and np.isfinite(max_velocity) and 0 <= min_velocity <= max_velocity):
        raise ValueError(f"velocities must satisfy 0 <= min <= max, got {min_velocity} and {max_velocity}")
    if n < 1:
        raise ValueError(f"number of velocities must be >= 1, got {n}")
    return np.unique(np.linspace(min_velocity, max_velocity, n if max_velocity > min_velocity else 1))


def row_zscores(scores: np.ndarray) -> np.ndarray:
    """Each row as standard deviations above the mean of its scored (non-NaN) entries; NaN and
    constant rows become 0."""
    scores = np.asarray(scores, np.float64)
    out = np.zeros_like(scores)
    for q, row in enumerate(scores):   # the database's per-query z-score, over the scored entries
        scored = ~np.isnan(row)
        if scored.any():
            out[q, scored] = zscore(row[scored])
    return out


def parse_velocity_range(text: str) -> np.ndarray:
    """'MIN:MAX' (or one value) -> the path velocities sequence matching tries."""
    try:
        parts = [float(v) for v in text.split(":")]
        if len(parts) not in (1, 2):
            raise ValueError
        return velocities(parts[0], parts[-1])
    except ValueError as exc:
        detail = f" ({exc})" if str(exc) else ""
        raise ValueError(f"--sequence-velocity: expected MIN:MAX with 0 <= MIN <= MAX, got {text!r}{detail}") from None


PATH_SCORES = ("stouffer", "mean")


def sequence_scores(scores: np.ndarray, length: int, path_velocities=None, normalise: bool = True,
                    query_runs=None, path_score: str = "stouffer", queries=None) -> np.ndarray:
    """(Q, D) single-frame scores -> (Q, D) sequence scores, queries and database in frame order.
    ``queries`` (indices): the sequence scores of those query rows only, (len(queries), D), in
    that order (an online stream needs only its newest frame's).

    ``length`` 1 returns the (normalised) scores unchanged. ``path_velocities`` default to
    :func:`velocities`' 0.8-1.25. ``query_runs`` (Q,) labels which run of consecutive frames each
    query belongs to (e.g. matched queries, then a separate stream of unmatched ones): a path never
    reaches back across a change of label, so each run starts afresh. None: one run.
    ``path_score``: "stouffer" (sum / sqrt(frames)) or "mean", see the module.
    """
    if path_score not in PATH_SCORES:
        raise ValueError(f"path_score must be one of {', '.join(PATH_SCORES)}; got {path_score!r}")
    if query_runs is not None:
        runs = np.asarray(query_runs).reshape(-1)
        if runs.shape != (len(scores),):
            raise ValueError(f"query_runs must hold one label per query ({len(scores)}), got shape {runs.shape}")
        starts = np.flatnonzero(np.r_[True, runs[1:] != runs[:-1]])
        if len(starts) > 1 and queries is not None:
            raise ValueError("query_runs and queries cannot be combined")
        if len(starts) > 1:   # each run on its own rows: no path reaches into the run before it
            ends = np.r_[starts[1:], len(runs)]
            return np.concatenate([sequence_scores(np.asarray(scores)[a:b], length, path_velocities, normalise,
                                                   path_score=path_score) for a, b in zip(starts, ends)])
    scores = np.asarray(scores, np.float64)
    if scores.ndim != 2:
        raise ValueError(f"scores must be a (queries, database) matrix, got shape {scores.shape}")
    if not is_positive_int(length):
        raise ValueError(f"sequence length must be an integer >= 1, got {length!r}")
    if np.isinf(scores).any() or (not normalise and np.isnan(scores).any()):
        raise ValueError("scores contain infinity (or NaN, which only normalise=True accepts)")
    try:
        vs = velocities() if path_velocities is None else np.asarray(path_velocities, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"path velocities must be numbers, got {path_velocities!r}") from None
    if vs.size == 0 or not np.isfinite(vs).all():
        raise ValueError("path velocities must be a non-empty list of finite values")
    Q, D = scores.shape
    qs = np.arange(Q) if queries is None else np.asarray(queries, np.int64).reshape(-1)
    if qs.size and (qs.min() < 0 or qs.max() >= Q):
        raise ValueError(f"queries must be row indices in [0, {Q}), got {queries!r}")
    s = row_zscores(scores) if normalise else scores
    row_mean = s.mean(axis=1)
    best = np.full((len(qs), D), -np.inf)
    for v in vs:
        total = np.zeros((len(qs), D))
        for k in range(min(length, Q)):
            # path step k of (q, d) is (q - k, d - shift); D: the whole step lies outside the database
            shift = int(np.sign(v) * min(np.floor(abs(v) * k + 0.5), D))   # halves away from 0: symmetric
            inside, outside = (np.s_[shift:], np.s_[:shift]) if shift >= 0 else (np.s_[:D + shift], np.s_[D + shift:])
            rows = np.flatnonzero(qs >= k)        # queries whose path has a step k
            total[rows, inside] += s[qs[rows] - k, max(-shift, 0):D - max(shift, 0)]
            if not normalise:   # a step outside the database counts as its row's mean
                total[rows, outside] += row_mean[qs[rows] - k, None]
        frames = np.minimum(qs + 1, length)[:, None]   # query frames a path spans
        best = np.maximum(best, total / (np.sqrt(frames) if path_score == "stouffer" else frames))
    return best


def scored_row(scored, method: str) -> np.ndarray:
    """One frame's scores (:class:`ScoredImages`) as sequence matching takes them: float64, with
    the shortlist's filler (images a landmark method did not score) NaN, which paths count as the
    row's mean; a holistic row is scored throughout."""
    row = scored.scores.astype(np.float64)
    if method != "holistic":
        row[np.isnan(scored.landmark)] = np.nan
    return row


class SequenceRelocaliser:
    """Relocalise a stream of frames, in order, against a map whose images were added in route
    order (as ``db add`` adds a folder of frames): ``process(image)`` gives a :class:`Match` or
    None per frame.

    Each frame is scored against the map as :meth:`PlaceDatabase.relocalise` scores an image;
    then every map image scores by its best constant-velocity path through the last ``length``
    frames' scores (:func:`sequence_scores`), exactly as ``eval --sequence-length`` scores a
    query, so a threshold calibrated there (``threshold_at_100p`` in its results.json) applies
    here. ``length`` 1 is ``relocalise`` frame by frame, on its single-frame scale. Call
    :meth:`reset` at a break in the stream (a skipped frame, a jump): no path then joins the
    frames on either side. A map that grows between frames starts the paths afresh too."""

    def __init__(self, database: PlaceDatabase, threshold: float, length: int = 10, path_velocities=None,
                 method: str | None = None, path_score: str = "stouffer"):
        check_threshold(threshold)
        if not is_positive_int(length):
            raise ValueError(f"sequence length must be an integer >= 1, got {length!r}")
        if path_score not in PATH_SCORES:
            raise ValueError(f"path_score must be one of {', '.join(PATH_SCORES)}; got {path_score!r}")
        self.database, self.threshold, self.length = database, float(threshold), length
        self.path_velocities = velocities() if path_velocities is None else np.asarray(path_velocities, np.float64)
        self.method = method or database.recognizer.config.matching.method
        if self.method not in ("landmarks", "holistic", "fusion"):
            raise ValueError(f"unknown method {self.method!r}; accepted: 'landmarks', 'holistic', 'fusion'")
        self.path_score = path_score
        self._rows: deque[np.ndarray] = deque(maxlen=length)   # the last frames' scores, oldest first

    def reset(self) -> None:
        """Forget the frames so far: the next frame starts a new run."""
        self._rows.clear()

    def process(self, image) -> Match | None:
        return self.step(image)[0]

    def step(self, image) -> tuple[Match | None, Match | None]:
        """(what :meth:`process` gives, the best match whatever its score; None for an empty map)."""
        if self.length == 1:
            return self.database.relocalise_with_best(image, self.threshold, self.method)
        desc = image if isinstance(image, ImageDescription) else self.database.recognizer.describe(image)
        s = self.database.score_images(desc, self.method)
        if len(s.scores) == 0:
            self.reset()
            return None, None
        if self._rows and len(self._rows[-1]) != len(s.scores):   # images were added: old rows do not line up
            self.reset()
        self._rows.append(scored_row(s, self.method))
        rows = np.stack(self._rows)
        path = sequence_scores(rows, len(rows), self.path_velocities, path_score=self.path_score,
                               queries=[len(rows) - 1])[0]
        i = int(np.argmax(path))
        best = Match(s.keys[i], float(path[i]), str(s.used[i]), int(s.n_mutual[i]), int(s.inliers[i]),
                     float(s.landmark[i]) if s.verified[i] else None)
        return (best if best.score >= self.threshold else None), best
