"""The validation protocol for CALC decisions: holistic descriptors on real condition change.

Every weights file, recipe and training checkpoint is judged on the same real sets, beside the
same baselines, by recall@1, PR-AUC and recall at 100 % precision (:mod:`eval.metrics`):

* ``gp_viewpoint``  Gardens Point day_left -> day_right (database -> queries): viewpoint change;
* ``gp_day_night``  Gardens Point day_right -> night_right: day/night (the published pair);
* ``gp_both``       Gardens Point day_left -> night_right: both;
* ``nordland_sw20`` Nordland summer -> winter dusk: season (20 queries among 54);
* ``gp_mini``       gardens_point_mini night -> day: 10 pairs, a smoke test.

They are evaluation data only: nothing here is ever trained on. A set that is not on disk is
skipped with one line saying which option points elsewhere, except gardens_point_mini: small
enough to fetch, it is then taken from the data cache, and downloaded there once (checksummed)
when asked (``python -m calc_core evaluate`` asks unless ``--no-download``). The synthetic check of
:mod:`calc_core.synthetic` stays as a sanity check beside them.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from calc_core import l2_normalize
from calc_core.hog import hog_of_prepared
from calc_core.preprocess import prepare, to_gray
from calc_core.progress import progress
from landmarks.download import DownloadError

from .datasets import ENV_DATA_ROOT, GP_EXTRACT_DIR, GP_MINI_NAME, NORDLAND_SW20_NAME, gardens_point, gardens_point_mini, nordland_sw20
from .metrics import evaluate_scores

ENV_DEV_DATA = "LANDMARKS_DEV_DATA"
DEFAULT_DEV_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@dataclass
class HolisticSet:
    """Gray database and query images of one real set, with its ground truth."""

    key: str
    title: str
    database: list[np.ndarray]
    queries: list[np.ndarray]
    ground_truth: np.ndarray
    paths: tuple[list, list] = ([], [])   # (database, queries) files, where the set came from files
    _prepared: dict = field(default_factory=dict, repr=False)

    @property
    def n_queries(self) -> int:
        return len(self.queries)

    def prepared(self, equalize: bool) -> tuple[np.ndarray, np.ndarray]:
        """(database, queries) as 120x160 uint8 with CALC's preprocessing, computed once."""
        if equalize not in self._prepared:
            self._prepared[equalize] = tuple(np.stack([prepare(im, equalize) for im in images])
                                             for images in (self.database, self.queries))
        return self._prepared[equalize]


# how to build each dataset from the data folder, and whether it may be downloaded
def _gp(pair: str):
    def load(root: Path, download: bool):
        return gardens_point(root, pair=pair, tolerance=2, download=False)   # 600 photos: never fetched here
    return load


def _mini(root: Path, download: bool):
    """Under ``root``, else where ``landmarks eval gardens_point_mini`` finds it (the data cache;
    with ``download``, fetched there on first use, each file checked against its SHA-256); the
    caller reports where it came from."""
    here = root / GP_MINI_NAME
    return gardens_point_mini(here if here.exists() else None, download=download)


def _nordland(root: Path, download: bool):
    return nordland_sw20(root / NORDLAND_SW20_NAME)


# key, title, its folder under the data root, how to load it
REAL_SETS: tuple[tuple[str, str, str, Callable], ...] = (
    ("gp_viewpoint", "Gardens Point day_left -> day_right (viewpoint, +-2)", GP_EXTRACT_DIR,
     _gp("day_left:day_right")),
    ("gp_day_night", "Gardens Point day_right -> night_right (day/night, +-2)", GP_EXTRACT_DIR,
     _gp("day_right:night_right")),
    ("gp_both", "Gardens Point day_left -> night_right (both, +-2)", GP_EXTRACT_DIR, _gp("day_left:night_right")),
    ("nordland_sw20", "nordland_sw20 summer -> winter dusk (season)", NORDLAND_SW20_NAME, _nordland),
    ("gp_mini", "gardens_point_mini night -> day (10 pairs)", GP_MINI_NAME, _mini),
)
REAL_SET_KEYS = tuple(k for k, *_ in REAL_SETS)


def dev_data_root(explicit: str | os.PathLike | None = None) -> Path:
    """Where the real development sets are: ``explicit``, else $LANDMARKS_DEV_DATA, else
    $LANDMARKS_DATA_ROOT (where every other command looks for datasets, so one ``export`` serves
    both), else ../shared/data beside the repository."""
    if explicit is not None:
        return Path(explicit).expanduser()
    for name in (ENV_DEV_DATA, ENV_DATA_ROOT):
        from_env = os.environ.get(name, "").strip()
        if from_env:
            return Path(from_env).expanduser()
    return DEFAULT_DEV_DATA


def left_out_line(key: str, folder: str, root: Path, exc: Exception, points_elsewhere: str) -> str:
    """The one line that says a set was left out: a missing or unfetchable set names the option
    that points elsewhere; a broken one gives its error's first line."""
    if isinstance(exc, FileNotFoundError) and not (root / folder).exists():
        return f"real set {key} left out: no {folder}/ under {root} ({points_elsewhere})"
    first_line = str(exc).splitlines()[0]
    if isinstance(exc, DownloadError):   # what failed and why; where to put it by hand is the option's to say
        return f"real set {key} left out: {exc.failure} ({points_elsewhere})"
    return f"real set {key} left out: {first_line}"


def load_real_sets(root: str | os.PathLike | None = None, keys: tuple[str, ...] = REAL_SET_KEYS,
                   report: Callable[[str], None] = print, download: bool = False,
                   points_elsewhere: str = "pass --data-root DIR, the folder that holds it") -> list[HolisticSet]:
    """The real sets found under ``root`` (see :func:`dev_data_root`), gray images in memory.

    Gardens Point traversals are read once and shared between the pairs. A set that is missing
    or incomplete is reported in one line (``points_elsewhere``: how to name another folder)
    and left out. gardens_point_mini, when not under ``root``, comes from the data cache, with
    ``download`` fetched there once if needed (vetoed by $LANDMARKS_NO_DOWNLOAD).
    """
    from landmarks.images import load_image

    root = dev_data_root(root)
    unknown = sorted(set(keys) - set(REAL_SET_KEYS))
    if unknown:
        raise ValueError(f"unknown real set(s) {', '.join(unknown)}; accepted: {', '.join(REAL_SET_KEYS)}")
    read: dict[Path, np.ndarray] = {}

    def gray(path: Path) -> np.ndarray:
        if path not in read:
            read[path] = to_gray(load_image(path), str(path))
        return read[path]

    out = []
    for key, title, folder, load in REAL_SETS:
        if key not in keys:
            continue
        try:
            ds = load(root, download)
        except (FileNotFoundError, NotADirectoryError, ValueError, DownloadError) as exc:
            report(left_out_line(key, folder, root, exc, points_elsewhere))
            continue
        if not Path(ds.database[0]).is_relative_to(root):
            report(f"real set {key}: not under {root}, using {Path(ds.database[0]).parents[1]}")
        images = [gray(p) for p in progress(list(ds.database) + list(ds.queries), f"reading {key}")]
        out.append(HolisticSet(key, title, images[:len(ds.database)], images[len(ds.database):],
                               ds.ground_truth, (list(ds.database), list(ds.queries))))
    return out


# ---------------------------------------------------------------------------------------------
# descriptors: describe(set, which) -> (N, dim) rows; cosine of L2-normalised rows unless the
# descriptor brings its own score


@dataclass
class Descriptor:
    name: str
    describe: Callable[[HolisticSet], tuple[np.ndarray, np.ndarray]]  # -> (database, queries)
    score: Callable[[np.ndarray, np.ndarray], np.ndarray] = lambda q, d: q @ d.T


def calc_descriptor(name: str, encoder) -> Descriptor:
    """A CALC encoder on the whole image, with the preprocessing (and any whitening) stored in
    its weights."""
    def describe(s: HolisticSet):
        return tuple(encoder.holistic(encoder.encode_prepared(x)) for x in s.prepared(encoder.equalize))
    return Descriptor(name, describe)


def hog_descriptor_rows(equalize: bool) -> Descriptor:
    """CALC's 3,648-D HOG of the same 160x120 image, cosine (eval.baselines.HogMethod's)."""
    def describe(s: HolisticSet):
        return tuple(l2_normalize(np.stack([hog_of_prepared(im) for im in progress(x, f"HOG of {s.key}")]))
                     for x in s.prepared(equalize))
    return Descriptor(f"HOG 3648-D (equalize={equalize})", describe)


def pixels_descriptor() -> Descriptor:
    """SeqSLAM's patch-normalised 32x24 thumbnails and SAD score (eval.baselines.PixelsMethod)."""
    from .baselines import PixelsMethod

    method = PixelsMethod()
    return Descriptor("raw pixels 32x24, patch-normalised (SAD)",
                      lambda s: (method.describe(s.database), method.describe(s.queries)), method.score)


def descriptor_scores(descriptor: Descriptor, s: HolisticSet) -> np.ndarray:
    """The (queries, database) similarities of ``descriptor`` on set ``s``."""
    db, q = descriptor.describe(s)
    return np.asarray(descriptor.score(q, db), np.float64)


def score_metrics(scores: np.ndarray, s: HolisticSet) -> dict:
    """R@1, PR-AUC and R@100P of a score matrix on set ``s``."""
    m = evaluate_scores(scores, s.ground_truth)
    return {"recall_at_1": m.recall_at_1, "auc": m.auc, "recall_at_100p": m.recall_at_100p}


def evaluate_descriptor(descriptor: Descriptor, s: HolisticSet) -> dict:
    return score_metrics(descriptor_scores(descriptor, s), s)


def check_encoder(encoder, sets: list[HolisticSet]) -> dict[str, dict]:
    """{set key: metrics} of one encoder: what training logs at every evaluation."""
    d = calc_descriptor("encoder", encoder)
    return {s.key: evaluate_descriptor(d, s) for s in sets}


def real_set_check(root: str | os.PathLike | None = None, report: Callable[[str], None] = print):
    """What training logs on real data: a function encoder -> {set: metrics} over the real sets
    under ``root`` (the training config's real_data_root), or None when none is found (training
    then logs the synthetic check only)."""
    sets = load_real_sets(root, report=report, points_elsewhere="set real_data_root in the training config")
    return (lambda encoder: check_encoder(encoder, sets)) if sets else None
