"""Online loop closure over a live stream of frames, as a SLAM front end uses it.

Every frame is described once. It is compared with the frames seen before it, except the most
recent ``exclude_recent`` ones (neighbours in time look alike without being a revisit), then
becomes a candidate itself once it is that old. A frame's best candidate is a *match* when its
score reaches ``threshold`` and, with spatial verification on, at least ``min_inliers`` of its
landmark matches agree on one placement. A closure is reported only when ``consecutive`` frames
in a row match and their matches advance together (each within ``max_jump`` frames of the one
before), as the CALC paper's online test asked for 3 consecutive matches: one chance match does
not make a loop, and a false loop corrupts a map.

With ``sequence_length`` L > 1 a frame's candidates are scored as sequences (SeqSLAM, as
:mod:`landmarks.sequence` scores an evaluation's matrices): each frame's scores become z-scores,
and a candidate scores by the best constant-velocity path through the last L frames, so that a
revisit a run of frames agrees on stands out from one look-alike frame. Paths run backwards too
(``reverse``): a loop driven the other way meets the earlier frames in reverse order.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from calc_core.config import check as check_config

from .config import MatchConfig, ProposalConfig, RecognizerConfig
from .database import PlaceDatabase, zscore
from .recognizer import ImageDescription, PlaceRecognizer
from .sequence import row_zscores, scored_row, sequence_scores, velocities


# thresholds with no false closure on the Gardens Point revisit of eval.loop_check (docs/runs/loop_check.txt)
DEFAULT_THRESHOLDS = {"landmarks": 0.15, "fusion": 3.75}
# landmark scores of unwhitened crops ([crops] whiten off, or weights without a landmark whitening)
# run higher: the same check at commit da9d073 gave 4 false closures at 0.2, none from 0.25
UNWHITENED_LANDMARK_THRESHOLD = 0.25


# sequence scores (sum of z-scores / sqrt(frames)), by (method, sequence length, landmarks per
# image), measured the same way: the lowest swept threshold with no false closure on the two day
# streams. With 50 landmarks (the default until 2026-12-18, configs/loops.toml) at either encoder
# precision (bf16 allowed 8.5 for auto and fusion, fp32 has a false closure there:
# docs/runs/loop_check_bf16.txt); with 200 and 400 in fp32 (docs/runs/loop_check.txt,
# loop_check_n400.txt): more landmarks make neighbouring frames' paths score alike, and near
# misses need a higher threshold. All with match terms as they are (match_baseline "none")
DEFAULT_SEQUENCE_THRESHOLDS = {("auto", 10, 50): 9.0, ("fusion", 10, 50): 9.0, ("landmarks", 10, 50): 14.0,
                               ("auto", 10, 200): 12.0, ("fusion", 10, 200): 12.0, ("landmarks", 10, 200): 14.0,
                               ("auto", 10, 400): 13.0, ("fusion", 10, 400): 13.0, ("landmarks", 10, 400): 13.0}


# The same two tables for recognisers whose match terms lose each landmark's chance term
# (`[matching] match_baseline = "mean"`, the default since 2026-12-18), measured at the default 400
# landmarks (docs/runs/loop_check_match_baseline.txt) and, sequences only, at 50
# (docs/runs/loop_check_mean50.txt); the thresholds above are for "none".
# Single frames: 0.1 is the lowest landmark threshold swept (none lower was tried)
BASELINE_THRESHOLDS = {"landmarks": 0.1, "fusion": 3.5}
BASELINE_LANDMARK_COUNTS = (400,)   # the counts the single-frame ones were measured at
BASELINE_SEQUENCE_THRESHOLDS = {("auto", 10, 50): 10.0, ("fusion", 10, 50): 10.0, ("landmarks", 10, 50): 12.0,
                                ("auto", 10, 400): 13.0, ("fusion", 10, 400): 13.0, ("landmarks", 10, 400): 14.0}


# The recogniser options for loop closure (configs/loops.toml holds the same; a test keeps the two
# equal), which `python -m landmarks loops` uses when no --config is given: on the Gardens Point
# revisit streams 50 landmarks per image close the most frames with no false closure, at about a
# seventh of the default 400's describing time (docs/high_precision.md); match terms as they are
# ("none"), as those thresholds were measured.
LOOP_PRESET = {"proposals": {"n_landmarks": 50}, "matching": {"match_baseline": "none"}}


def loop_preset() -> RecognizerConfig:
    """The recogniser config for loop closure: the defaults with :data:`LOOP_PRESET` applied."""
    return RecognizerConfig.from_dict({section: dict(options) for section, options in LOOP_PRESET.items()},
                                      "the loop preset")


# below this a path threshold is taken for a single-frame one (landmarks 0.15, fusion 3.75): on a
# stream without a revisit (Gardens Point day_left alone) half the frames' best paths score over 4.2
MIN_SEQUENCE_THRESHOLD = 5.0
# the velocities those sequence thresholds were measured with (other ranges end more paths off
# the true one, so they need a threshold of their own)
MEASURED_VELOCITIES = (0.8, 1.25)


def sequence_thresholds(match_baseline: str) -> dict[tuple[str, int, int], float]:
    """The measured sequence thresholds for recognisers with this ``[matching] match_baseline``."""
    return BASELINE_SEQUENCE_THRESHOLDS if match_baseline == "mean" else DEFAULT_SEQUENCE_THRESHOLDS


def default_threshold(method: str, whitened_landmarks: bool = True, sequence_length: int = 1,
                      n_landmarks: int = ProposalConfig.n_landmarks,
                      match_baseline: str = MatchConfig.match_baseline) -> float | None:
    """The measured default threshold of ``method`` ("auto": of its fusion frames) for a
    recogniser that does (or does not) whiten its landmark descriptors; with sequences, of that
    method and length (at the default velocities) for a recogniser keeping ``n_landmarks`` boxes
    per image with that ``match_baseline``. None where none was measured. Single-frame thresholds
    with terms as they are ("none") were measured alike at 50, 200 and 400 landmarks; with "mean"
    at 400."""
    if sequence_length > 1:   # measured with whitened crops; landmark paths alone differ without
        if method == "landmarks" and not whitened_landmarks:
            return None
        return sequence_thresholds(match_baseline).get((method, sequence_length, n_landmarks))
    if match_baseline == "mean":   # measured at 400 landmarks, with whitened crops, only
        if n_landmarks not in BASELINE_LANDMARK_COUNTS or (method == "landmarks" and not whitened_landmarks):
            return None
        return BASELINE_THRESHOLDS.get("fusion" if method == "auto" else method)
    if method == "landmarks" and not whitened_landmarks:
        return UNWHITENED_LANDMARK_THRESHOLD
    return DEFAULT_THRESHOLDS.get("fusion" if method == "auto" else method)


METHODS = ("auto", "landmarks", "fusion", "holistic")


@dataclass
class LoopConfig:
    # how frames are scored. "auto": fusion once a frame has `fusion_min_candidates` candidates,
    # landmarks before. Landmark scores (spatially verified) keep one scale however many frames
    # are candidates; fusion's z-scores do not (with n candidates none can exceed sqrt(n - 1)),
    # until the two-stage query takes them over a full shortlist (`shortlist`, 100). On the
    # Gardens Point revisits, with 50 landmarks per image (configs/loops.toml), auto closes as many
    # frames as fusion or more, and never fewer than landmarks, at no false closure; with the
    # 200 or 400 of the default, landmarks alone close more (docs/high_precision.md).
    method: str = "auto"
    # the score a match must reach: with sequences a path's score, whatever the method; with
    # sequence_length 1 on the scale of `method` (auto: of its fusion frames). None = the measured
    # default (DEFAULT_SEQUENCE_THRESHOLDS, DEFAULT_THRESHOLDS, or the BASELINE_ ones for a
    # recogniser with match_baseline "mean"; python -m eval.loop_check measures closures and false
    # closures against it)
    threshold: float | None = None
    # sequence_length 1, auto: its landmark frames' threshold; None = the landmark default
    landmark_threshold: float | None = None
    fusion_min_candidates: int = 100          # auto: fusion from this many candidate frames on
    # candidates landmark-scored per frame: the holistic top K (0 = every candidate), the loop
    # detector's own whatever the recogniser's `[matching] shortlist` (500 there since 2026-12-18):
    # past K candidates fusion's z-scores keep one scale as the map grows, and every measured
    # threshold above was measured with 100
    shortlist: int = 100
    exclude_recent: int = 20      # the last N frames are never candidates
    consecutive: int = 3          # frames in a row that must match before a closure is reported
    max_jump: int = 3             # consecutive matches may advance by at most this many frames
    # spatially consistent landmark matches a match needs; a match that was not verified
    # (verification off, holistic method, too few landmarks) passes only when this is 0
    min_inliers: int = 4
    min_candidates: int = 10      # no closure while fewer frames can be candidates
    # frames a candidate's score gathers (1: the frame alone). With L > 1 a candidate scores by
    # its best path through the last L frames' z-scores at min_velocity to max_velocity candidate
    # frames per frame (sum / sqrt(frames)); one threshold then serves every frame's scale
    sequence_length: int = 10
    min_velocity: float = MEASURED_VELOCITIES[0]
    max_velocity: float = MEASURED_VELOCITIES[1]
    reverse: bool = True          # paths backwards through the candidates too: a revisit driven the other way

    @property
    def score_threshold(self) -> float:
        """``threshold``, or the method's measured default when it is None (for whitened landmark
        descriptors; ``LoopDetector`` sets the default that fits its recogniser)."""
        return self.measured_threshold() if self.threshold is None else self.threshold

    def measured_threshold(self, whitened_landmarks: bool = True, n_landmarks: int = ProposalConfig.n_landmarks,
                           match_baseline: str = MatchConfig.match_baseline) -> float:
        """The measured default threshold of this method and sequence setting for a recogniser
        that does (or does not) whiten its landmark descriptors and keeps ``n_landmarks`` boxes
        per image; ValueError where none was measured."""
        sequences = self.sequence_length > 1
        default = default_threshold(self.method, whitened_landmarks, self.sequence_length, n_landmarks,
                                    match_baseline)
        if default is not None and (not sequences or self._velocities() == MEASURED_VELOCITIES):
            return default
        if not sequences:
            why = "" if match_baseline == "none" or self.method == "holistic" else (
                f" for {n_landmarks} landmarks per image, [matching] match_baseline {match_baseline!r} and "
                f"{'whitened' if whitened_landmarks else 'unwhitened'} landmark descriptors (measured with it: "
                f"{', '.join(map(str, BASELINE_LANDMARK_COUNTS))} landmarks, whitened)")
        elif self.method == "landmarks" and not whitened_landmarks:
            why = (" for unwhitened landmark descriptors ([crops] whiten = false, or weights without a landmark "
                   "whitening)")
        else:
            why = (f" with {n_landmarks} landmarks per image and [matching] match_baseline {match_baseline!r} "
                   f"(measured: {_measured()})")
        raise ValueError(f"{self._setting()} has no measured default threshold{why}: set 'threshold'")

    def _velocities(self) -> tuple[float, float]:
        return (self.min_velocity, self.max_velocity)

    def _setting(self) -> str:
        if self.sequence_length == 1:
            return f"method {self.method!r}"
        velocities = "" if self._velocities() == MEASURED_VELOCITIES else \
            f" and velocities {self.min_velocity}:{self.max_velocity}"
        return f"method {self.method!r} with 'sequence_length' {self.sequence_length}{velocities}"

    def threshold_for(self, scale: str) -> float:
        """The threshold of a frame scored on ``scale`` ("landmarks", "fusion", "holistic")."""
        if self.method == "auto" and scale == "landmarks" and self.sequence_length == 1:
            return default_threshold("landmarks") if self.landmark_threshold is None else self.landmark_threshold
        return self.score_threshold

    def scale_for(self, n_candidates: int) -> str:
        """The method a frame with ``n_candidates`` candidates is scored by."""
        if self.method != "auto":
            return self.method
        return "fusion" if n_candidates >= self.fusion_min_candidates else "landmarks"

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"option 'method' must be one of {', '.join(map(repr, METHODS))}, got {self.method!r}")
        for name in ("exclude_recent", "consecutive", "max_jump", "min_inliers", "min_candidates",
                     "fusion_min_candidates", "shortlist", "sequence_length"):
            least = 1 if name in ("consecutive", "sequence_length") else 0
            if getattr(self, name) < least:
                raise ValueError(f"option {name!r} must be >= {least}, got {getattr(self, name)}")
        try:
            velocities(self.min_velocity, self.max_velocity)
        except ValueError:
            raise ValueError(f"options 'min_velocity' and 'max_velocity' must satisfy 0 <= min <= max, got "
                             f"{self.min_velocity} and {self.max_velocity}") from None
        if self.landmark_threshold is not None and self.method != "auto":
            raise ValueError("option 'landmark_threshold' is for method 'auto' (its frames scored by landmarks); "
                             f"with method {self.method!r} set 'threshold'")
        if self.threshold is None:
            self.score_threshold   # raises where no default was measured
        if self.sequence_length == 1:
            if self._velocities() != MEASURED_VELOCITIES:
                raise ValueError("options 'min_velocity' and 'max_velocity' apply to sequences only: "
                                 "'sequence_length' is 1")
            if self.method == "auto" and self.threshold is not None and 0 <= self.threshold <= 1:
                # landmark scores lie in [0, 1]: such a value was meant for them (landmarks was the default)
                raise ValueError(f"option 'threshold' = {self.threshold} is on the landmark scale, but method 'auto' "
                                 f"applies it to fusion's z-scores (default {default_threshold('fusion'):g}): set 'landmark_threshold' for "
                                 f"its landmark frames, or method 'landmarks'")
            return
        if self.landmark_threshold is not None:
            raise ValueError("option 'landmark_threshold' does not apply with 'sequence_length' > 1: every frame's "
                             "scores are z-scores then, and 'threshold' serves them all")
        if self.threshold is not None and 0 <= self.threshold < MIN_SEQUENCE_THRESHOLD:
            # single-frame thresholds (landmarks 0.15, fusion 3.75) set before sequences were the default
            raise ValueError(f"option 'threshold' = {self.threshold} is on a single-frame scale, but with "
                             f"'sequence_length' {self.sequence_length} it applies to path scores, which chance "
                             f"paths reach (measured defaults: {_measured()}): set 'sequence_length' 1 for "
                             f"single frames, or a path threshold of at least {MIN_SEQUENCE_THRESHOLD:g}")


def _setting_text(n_landmarks: int, match_baseline: str, whitened: bool) -> str:
    return (f"{n_landmarks} landmarks per image, [matching] match_baseline {match_baseline!r}, "
            f"{'whitened' if whitened else 'unwhitened'} landmark descriptors")


def _measured() -> str:
    return "; ".join(f"match_baseline {baseline!r}: " + ", ".join(
        f"{m} {t:g} at length {n} with {k} landmarks" for (m, n, k), t in sequence_thresholds(baseline).items())
        for baseline in ("none", "mean"))


@dataclass(frozen=True)
class LoopClosure:
    query_key: str
    match_key: str
    score: float
    inliers: int


@dataclass(frozen=True)
class FrameResult:
    """What one processed frame found: its best candidate (if any) and whether it matched."""

    key: str
    index: int
    best_index: int | None       # frame index of the best candidate; None without candidates
    score: float | None          # its score (with sequence_length > 1, its path's)
    inliers: int
    verified: bool               # whether spatial verification scored the best candidate
    n_candidates: int
    matched: bool
    closure: LoopClosure | None
    candidate_scores: np.ndarray  # (n candidates,) scores of frames 0..n-1 (empty if not recorded)
    scale: str = ""               # the method that scored it ("" = the config's)


def is_match(result: FrameResult, cfg: LoopConfig) -> bool:
    """Whether a frame's best candidate counts as a match under ``cfg``."""
    verified_enough = result.inliers >= cfg.min_inliers if result.verified else cfg.min_inliers == 0
    return (result.best_index is not None and result.n_candidates >= cfg.min_candidates
            and result.score >= cfg.threshold_for(result.scale or cfg.method) and verified_enough)


class ClosureRun:
    """The run of consecutive matching frames; ``update`` says when it is long enough to report."""

    def __init__(self, cfg: LoopConfig):
        self.cfg = cfg
        self.matches: list[int] = []     # best candidate of each frame of the run

    def update(self, best_index: int | None, matched: bool) -> bool:
        if not matched:
            self.matches.clear()
            return False
        if self.matches and abs(best_index - self.matches[-1]) > self.cfg.max_jump:
            self.matches.clear()             # a match elsewhere starts a new run
        self.matches.append(best_index)
        return len(self.matches) >= self.cfg.consecutive


class PooledScoreMatrix:
    """A (frames x frames) score matrix max-pooled over blocks of ``step`` x ``step`` frames, built
    one frame's row at a time in at most ``max_side``² floats. When the stream outgrows
    ``max_side`` blocks, ``step`` doubles and the blocks so far are pooled 2 x 2: a block's best
    score is the best of its four halves', so this equals pooling the full matrix at that step.
    ``zscore_rows``: each row in its own standard deviations first (rows on two scales, auto)."""

    def __init__(self, max_side: int = 2048, zscore_rows: bool = False):
        if max_side < 1:
            raise ValueError(f"max_side must be >= 1, got {max_side}")
        self.max_side = max_side
        self.zscore_rows = zscore_rows
        self.step = 1
        self.frames = 0
        self._blocks = np.full((0, 0), np.nan, np.float32)   # grown as frames arrive, <= max_side

    def add(self, index: int, row: np.ndarray) -> None:
        """Frame ``index``'s scores against frames 0..len(row)-1 (len(row) <= index + 1)."""
        self.frames = max(self.frames, index + 1)
        while index // self.step >= self.max_side:
            self._coarsen()
        side = index // self.step + 1
        if side > len(self._blocks):   # double the room (bounded): no copy per frame
            self._resize(min(max(side, 2 * len(self._blocks)), self.max_side))
        if len(row):
            row = np.asarray(row, np.float64)
            if self.zscore_rows:
                row = zscore(row)
            pooled = np.maximum.reduceat(row, np.arange(0, len(row), self.step))
            target = self._blocks[index // self.step, :len(pooled)]
            target[:] = np.fmax(target, pooled)   # fmax: a NaN (no score yet) gives way to a score

    def matrix(self) -> np.ndarray:
        """The blocks that hold frames so far: ceil(frames / step) on each side."""
        side = -(-self.frames // self.step)
        return self._blocks[:side, :side].copy()

    def _resize(self, side: int) -> None:
        grown = np.full((side, side), np.nan, np.float32)
        n = min(side, len(self._blocks))
        grown[:n, :n] = self._blocks[:n, :n]
        self._blocks = grown

    def _coarsen(self) -> None:
        half = -(-len(self._blocks) // 2)
        self._resize(2 * half)    # an even side, NaN-padded
        q = self._blocks.reshape(half, 2, half, 2)
        pooled = np.fmax(np.fmax(q[:, 0, :, 0], q[:, 0, :, 1]), np.fmax(q[:, 1, :, 0], q[:, 1, :, 1]))
        self._blocks = np.full((self.max_side, self.max_side), np.nan, np.float32)
        self._blocks[:half, :half] = pooled
        self.step *= 2


class LoopDetector:
    """``process(image, key=None)`` per frame, in order; returns a ``LoopClosure`` or None."""

    def __init__(self, recognizer: PlaceRecognizer, config: LoopConfig | None = None,
                 record_scores: bool = True, pooled_side: int | None = None):
        """``record_scores`` keeps every frame's candidate scores for :meth:`score_matrix`
        (memory grows with the square of the stream's length: turn it off for long streams).
        ``pooled_side`` keeps, as the stream goes, the score matrix max-pooled to at most that
        many blocks a side (raw and per-row z-scored, :meth:`pooled_score_matrix`): what a long
        stream's picture needs, in 2 x pooled_side² floats whatever the stream's length."""
        self.recognizer = recognizer
        self.record_scores = record_scores
        # raw and z-scored rows (zscore_rows False / True), filled as frames arrive
        self._pooled = None if pooled_side is None else {z: PooledScoreMatrix(pooled_side, z) for z in (False, True)}
        config = config or LoopConfig()
        # every option checked, the threshold aside: without one, the default is the one measured for
        # this recogniser (its landmark count and match baseline), not for the library defaults
        # that LoopConfig.validate() alone assumes
        checked = config if config.threshold is not None else replace(config, threshold=-1.0)
        check_config(checked, "LoopConfig")
        self.config = checked if config.threshold is not None else replace(checked, threshold=None)
        # the measured defaults for this recogniser's descriptors and scoring
        whitened = recognizer.whitens_landmarks
        n_landmarks, baseline = recognizer.config.proposals.n_landmarks, recognizer.config.matching.match_baseline
        if self.config.threshold is None:
            try:
                default = self.config.measured_threshold(whitened, n_landmarks, baseline)
            except ValueError as exc:   # said as check_config says the others
                raise ValueError(f"LoopConfig: {exc}") from None
            self.config = replace(self.config, threshold=default)
        if self.config.method == "auto" and self.config.landmark_threshold is None and self.config.sequence_length == 1:
            landmark_default = default_threshold("landmarks", whitened, 1, n_landmarks, baseline)
            if landmark_default is None:   # not the whitened default in its place: unwhitened scores run higher
                raise ValueError(f"LoopConfig: method 'auto' has no measured default threshold for its landmark "
                                 f"frames with this recogniser ({_setting_text(n_landmarks, baseline, whitened)}): set "
                                 f"'landmark_threshold'")
            self.config = replace(self.config, landmark_threshold=landmark_default)
        # no match can be verified (verification off, or whole-image scores): with min_inliers > 0
        # no frame could ever close a loop, so say so now rather than find nothing
        if self.config.min_inliers > 0 and (not recognizer.config.verification.enabled
                                            or self.config.method == "holistic"):
            why = "method 'holistic' scores whole images" if self.config.method == "holistic" \
                else "spatial verification is off ([verification] enabled = false)"
            raise ValueError(f"LoopConfig: {why}, so no match has inliers and option 'min_inliers' "
                             f"({self.config.min_inliers}) lets no frame close a loop; set it to 0 to accept "
                             "unverified closures")
        # frames old enough to be candidates, scored with the recogniser's [matching] options as they
        # are now (copied: later changes to recognizer.config.matching do not reach it) but the
        # loop detector's own shortlist
        self.database = PlaceDatabase(recognizer.with_matching(shortlist=self.config.shortlist))
        self._recent: deque[tuple[str, ImageDescription]] = deque()
        self._keys: list[str] = []
        self._seen: set[str] = set()
        self._run = ClosureRun(self.config)
        self.history: list[FrameResult] = []
        # the last sequence_length frames' z-scores of their candidates, oldest first, and the
        # velocities their paths may take
        self._rows: deque[np.ndarray] = deque(maxlen=self.config.sequence_length)
        forward = velocities(self.config.min_velocity, self.config.max_velocity)
        self._paths = np.concatenate([forward, -forward]) if self.config.reverse else forward

    def process(self, image, key: str | None = None) -> LoopClosure | None:
        return self.step(image, key).closure

    def step(self, image, key: str | None = None) -> FrameResult:
        """``process`` with the whole per-frame result (best candidate, score, inliers)."""
        cfg = self.config
        index = len(self._keys)
        generated = key is None
        key = str(index) if generated else str(key)
        if key in self._seen:
            origin = " (key=None gives a frame its index as key)" if generated else ""
            raise ValueError(f"frame key {key!r}{origin} was already processed; keys must be unique")
        desc = image if isinstance(image, ImageDescription) else self.recognizer.describe(image)
        result = self._match(desc, key, index)
        self._keys.append(key)
        self._seen.add(key)
        self._recent.append((key, desc))
        while len(self._recent) > cfg.exclude_recent:
            self.database.add(*self._recent.popleft())
        self.history.append(result)
        return result

    def _match(self, desc: ImageDescription, key: str, index: int) -> FrameResult:
        cfg = self.config
        n = len(self.database)
        if n == 0:
            self._run.update(None, False)
            self._pool(index, np.zeros(0))
            self._rows.append(np.zeros(0))
            return FrameResult(key, index, None, None, 0, False, 0, False, None, np.zeros(0, np.float32))
        scale = cfg.scale_for(n)
        scored = self.database.score_images(desc, scale)
        ranking = self._sequence_scores(scored, scale) if cfg.sequence_length > 1 else scored.scores
        best = int(np.argmax(ranking))     # stored in frame order: position = frame index
        kept = scored.scores.astype(np.float32) if self.record_scores else np.zeros(0, np.float32)
        self._pool(index, scored.scores)
        result = FrameResult(key, index, best, float(ranking[best]), int(scored.inliers[best]),
                             bool(scored.verified[best]), n, False, None, kept, scale)
        matched = is_match(result, cfg)
        closes = self._run.update(best, matched)
        closure = LoopClosure(key, self._keys[best], result.score, result.inliers) if closes else None
        return replace(result, matched=matched, closure=closure)

    def _sequence_scores(self, scored, scale: str) -> np.ndarray:
        """This frame's candidates scored by their best path through the last frames' scores. A
        shortlist's filler (images it left out: no landmark score) is not a score: NaN, which
        sequence matching counts as the row's mean."""
        row = scored_row(scored, scale)
        self._rows.append(row_zscores(row[None])[0])   # a frame's z-scores never change: taken once
        rows = np.zeros((len(self._rows), len(row)))     # earlier frames had fewer candidates: 0, their mean
        for i, r in enumerate(self._rows):
            rows[i, :len(r)] = r
        return sequence_scores(rows, len(rows), self._paths, normalise=False, queries=[len(rows) - 1])[0]

    def _pool(self, index: int, scores: np.ndarray) -> None:
        for pooled in (self._pooled or {}).values():
            pooled.add(index, scores)

    def score_matrix(self) -> np.ndarray:
        """(frames, frames) scores of every processed frame against its candidates; NaN elsewhere.
        Each row on the scale of the method that scored its frame (``FrameResult.scale``)."""
        return self.pooled_score_matrix(max_side=max(len(self.history), 1))[0]   # blocks of one frame

    def pooled_score_matrix(self, max_side: int | None = None,
                            zscore_rows: bool = False) -> tuple[np.ndarray, int]:
        """:meth:`score_matrix` max-pooled over blocks of ``step`` x ``step`` frames (a power of
        two), so that its side is at most ``max_side``, and ``step``. ``zscore_rows``: each frame's
        scores in its own standard deviations first (rows on two scales, method auto). From what
        ``pooled_side`` kept when ``max_side`` is None or that side; otherwise from the recorded
        scores (``record_scores``); ``max_side`` None then means 2048."""
        if self._pooled is not None and max_side in (None, self._pooled[zscore_rows].max_side):
            kept = self._pooled[zscore_rows]
            return kept.matrix(), kept.step
        if not self.record_scores:
            raise ValueError("this LoopDetector records no candidate scores (record_scores=False"
                             + (f", pooled_side={self._pooled[False].max_side}" if self._pooled else "") + ")")
        pooled = PooledScoreMatrix(max_side or 2048, zscore_rows)
        for r in self.history:
            pooled.add(r.index, r.candidate_scores)
        return pooled.matrix(), pooled.step

    def closures(self) -> list[LoopClosure]:
        return [r.closure for r in self.history if r.closure is not None]
