"""4. Recall@1 lost by the two-stage query (holistic shortlist, then landmark re-ranking) on
sets whose true matches hide among distinct real photos, and what int8 storage changes there."""
from __future__ import annotations

import itertools
from pathlib import Path
from typing import Callable, Iterable, Sequence

import cv2
import numpy as np

from calc_core.data import load_gray, split_images
from calc_core.synthetic import make_synthetic_set
from calc_core.train import TrainConfig
from eval.metrics import recall_at_k
from landmarks import ImageDescription, PlaceDatabase, PlaceRecognizer
from landmarks.images import InvalidImageError, load_image

from .databases import shortlist_of
from .inputs import TRAIN_DIR_HINT, describe_all
from .params import BenchParams


def database_scores(db: PlaceDatabase, queries: Sequence[ImageDescription], shortlist: int,
                    method: str | None = None) -> np.ndarray:
    """(Q, B) scores of every query against ``db`` with matching.shortlist = ``shortlist``."""
    with shortlist_of(db, shortlist):
        return np.stack([db.scores(q, method)[0] for q in queries])


def top1_hits(scores: np.ndarray) -> np.ndarray:
    """Per query: is its true match (the database's i-th image for query i) ranked first?"""
    gt = np.eye(*scores.shape, dtype=bool)
    return np.array([recall_at_k(s[None], g[None], 1) == 1.0 for s, g in zip(scores, gt)])


def bench_two_stage_recall(recognizer: PlaceRecognizer, database: Sequence[ImageDescription],
                           queries: Sequence[ImageDescription], distractors: Iterable[ImageDescription],
                           shortlist: int, sweep: Sequence[int] = ()) -> dict:
    """Query i's true match is database[i], hidden among ``distractors``; two-stage (holistic
    shortlist of ``shortlist``, and of each size in ``sweep``) against exhaustive recall@1, for
    float16 storage, plus what int8 storage changes against float16 on the same images."""
    db = PlaceDatabase(recognizer, storage="float16")
    db8 = PlaceDatabase(recognizer, storage="int8")
    keyed = itertools.chain(((f"true{i}", d) for i, d in enumerate(database)),
                            ((f"d{i}", d) for i, d in enumerate(distractors)))
    for key, d in keyed:
        db.add(key, d)
        db8.add(key, d)
    s16, s8 = database_scores(db, queries, 0), database_scores(db8, queries, 0)     # exhaustive
    exh, two = top1_hits(s16), top1_hits(database_scores(db, queries, shortlist))
    r_exh, r_two, r_exh8 = exh.mean(), two.mean(), top1_hits(s8).mean()
    # how often the true match survives the holistic shortlist at all (the two-stage ceiling)
    hol = database_scores(db, queries, 0, method="holistic")
    gt = np.eye(*hol.shape, dtype=bool)
    by_shortlist = {k: {"recall_at_1": top1_hits(database_scores(db, queries, k)).mean(),
                        "shortlist_hit_rate": recall_at_k(hol, gt, k)}
                    for k in sweep if k < len(db)}
    return {"recall_at_1_exhaustive": r_exh, "recall_at_1_two_stage": r_two, "shortlist": shortlist,
            "shortlist_hit_rate": recall_at_k(hol, gt, shortlist), "two_stage_by_shortlist": by_shortlist,
            "two_stage_recall_drop": (r_exh - r_two) * 100, "recall_db_size": len(db),
            # paired: queries exhaustive gets right and two-stage wrong, and the other way round
            "two_stage_lost": int((exh & ~two).sum()), "two_stage_gained": int((two & ~exh).sum()),
            "two_stage_lost_points": float((exh & ~two).mean() * 100),
            # what two-stage can lose is only what exhaustive gets right, and a shortlist as long as
            # the database is exhaustive: a set measures the loss only with hits and a real shortlist
            "exhaustive_hits": int(exh.sum()), "two_stage_measured": bool(0 < shortlist < len(db) and exh.any()),
            "recall_n_queries": len(queries), "recall_at_1_holistic": recall_at_k(hol, gt, 1),
            # int8 storage: its exhaustive recall, and how far its scores move from float16 storage
            "recall_at_1_exhaustive_int8": r_exh8, "int8_recall_at_1_drop": (r_exh - r_exh8) * 100,
            "int8_max_abs_score_diff": float(np.abs(s16 - s8).max()),
            "int8_median_abs_score_diff": float(np.median(np.abs(s16 - s8))),
            "int8_scores_changed_fraction": float((np.abs(s16 - s8) > 1e-3).mean()),
            "int8_top1_agreement": float((s16.argmax(1) == s8.argmax(1)).mean())}


def heldout_paths(root: Path, n_places: int, n_distractors: int) -> tuple[list[Path], list[Path]]:
    """The model card's synthetic check photos and distinct distractor photos.

    Places: the first ``n_places`` photos of calc_core's held-back split (never trained on).
    Distractors: ``n_distractors`` photos spread evenly over the training split (other scenes;
    none of them is a place).
    """
    train, held = split_images(root, TrainConfig().held_out_fraction)
    if n_distractors > len(train):
        raise ValueError(f"{root}: {n_distractors} distractors asked for, {len(train)} training photos there")
    return held[:n_places], [train[(i * len(train)) // n_distractors] for i in range(n_distractors)]


def load_resized(paths: Sequence[Path], longer_side: int) -> list[np.ndarray]:
    """Colour images scaled so their longer side is ``longer_side`` (unreadable files left out)."""
    out = []
    for path in paths:
        try:
            image = load_image(path)
        except InvalidImageError:
            continue
        h, w = image.shape[:2]
        f = longer_side / max(h, w)
        size = (max(1, round(w * f)), max(1, round(h * f)))
        out.append(cv2.resize(image, size, interpolation=cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR))
    return out


def recall_sets(recognizer: PlaceRecognizer, night: Sequence[ImageDescription], day: Sequence[ImageDescription],
                p: BenchParams, train_root: Path, log: Callable[[str], None] = lambda s: None) -> dict:
    """Two-stage vs exhaustive recall@1 on every set, by name; each set's true matches hide among
    the same ``p.recall_distractors`` distinct real photos of the training split, described as
    the set's own database images are (the shape term compares box sizes in pixels, so a map's
    images must share a resolution).

    ``gardens_point_mini``: the day queries against their night images (real day->night change,
    but 10 queries: one query is 10 points); its distractors in colour, scaled to the night
    images' longer side.
    ``p.synthetic_sets``: the model card's check, a held-back photo per place queried by its
    homography-warped, tone-changed, noisy copy (calc_core.synthetic, fixed seed), at each set's
    strength: 200 queries (0.5-point steps), but synthetic changes only; everything gray and at
    most 320 px, as calc_core loads it.
    Without the training photos the mini set is scored against its night images alone and the
    synthetic sets are skipped, each with a log line.
    """
    names = ["gardens_point_mini"] + [name for name, _, _ in p.synthetic_sets]
    if len(set(names)) != len(names):
        raise ValueError(f"recall set names must be unique (and not 'gardens_point_mini'): {names}")
    try:
        place_paths, other_paths = heldout_paths(train_root, p.heldout_places, p.recall_distractors)
        missing = None
    except (FileNotFoundError, ValueError) as exc:
        place_paths, other_paths, missing = [], [], str(exc)
    mini_side = max((max(d.image_size) for d in night), default=0)
    mini_pool = load_resized(other_paths, mini_side) if mini_side else []
    if p.recall_distractors and not mini_pool:
        log(f"gardens_point_mini recall set without distractors: {missing or f'no readable photos in {train_root}'} "
            f"({TRAIN_DIR_HINT})")
    log(f"describing {len(mini_pool)} distractor photos at {mini_side} px for gardens_point_mini ...")
    out = {"gardens_point_mini": bench_two_stage_recall(recognizer, night, day,
                                                        describe_all(recognizer, mini_pool, "distractors (mini)"),
                                                        p.shortlist, p.recall_shortlist_sweep)}
    if not p.synthetic_sets:
        return out
    places = load_gray(place_paths, TrainConfig().max_side)
    if not places:
        why = missing or ("heldout_places = 0" if not p.heldout_places else f"no readable held-back photos in {train_root}")
        hint = "" if why == "heldout_places = 0" else f" ({TRAIN_DIR_HINT})"
        log(f"synthetic recall sets ({', '.join(names[1:])}) skipped: {why}{hint}")
        return out
    log(f"describing {len(other_paths)} distractor and {len(places)} held-back photos for the synthetic sets ...")
    others = describe_all(recognizer, load_gray(other_paths, TrainConfig().max_side), "distractors")
    originals = describe_all(recognizer, places, "held-back photos")
    for name, strength, noise in p.synthetic_sets:
        log(f"[{name}] describing {len(places)} queries ...")
        check = make_synthetic_set(places, photometric=strength, noise_sigma=noise)
        out[name] = bench_two_stage_recall(recognizer, originals, describe_all(recognizer, check.queries, f"{name} queries"),
                                           others, p.shortlist, p.recall_shortlist_sweep)
        out[name].update(tone_strength=strength, noise_sigma=noise)
    return out


def recall_headline(sets: dict) -> dict:
    """The two-stage recall headline over the sets that can show a loss (a real shortlist, and
    queries exhaustive matching gets right): the worst set's net drop (none of the sets is the
    real traversal the target is about) and the most any of them lost before its gains (a net
    drop can hide losses behind gains). None, and ``two_stage_recall_measured`` False, when no
    set can show a loss: a 0.0 there would read as a pass."""
    drops = {k: v["two_stage_recall_drop"] for k, v in sets.items()}
    measured = [k for k, v in sets.items() if v["two_stage_measured"]]
    worst = max(measured, key=drops.get) if measured else None
    return {"two_stage_recall_drop_by_set": drops, "two_stage_recall_measured": bool(measured),
            "recall_headline_set": worst, "two_stage_recall_drop": drops[worst] if measured else None,
            "two_stage_recall_lost_points": max(sets[k]["two_stage_lost_points"] for k in measured) if measured else None}
