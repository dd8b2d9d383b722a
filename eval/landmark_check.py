"""Do proposals or descriptors limit landmark matching under condition change?

``python -m eval.landmark_check [--data-root DIR] [--sets k1,k2] [--weights W] [--config FILE]`` takes the same
BING boxes of every image of the real development sets (:mod:`eval.encoder_check`) and describes
the crops four ways: with the recogniser's CALC encoder, with the untrained encoder, with
CALC's 3,648-D HOG (each centred per image when the recogniser centres its landmarks), and as
the recogniser describes them (``recogniser``: CALC, centred, then the crop weights' landmark
whitening when the recogniser applies it). Each is scored by the library's Sünderhauf matcher (exhaustive, default
options). Per set and crop descriptor it prints recall@1 / PR-AUC and how many mutual landmark
matches a true image pair keeps against the mean over all pairs: if true pairs keep no more
matches than false ones whatever describes the crops, the boxes themselves do not recur across
the condition change.
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np

from calc_core import CalcEncoder, l2_normalize
from calc_core.hog import hog_of_prepared
from calc_core.preprocess import to_gray, to_uint8
from landmarks.crops import crop_landmarks
from landmarks.images import load_image
from landmarks.proposals import box_sizes, propose
from landmarks.recognizer import PlaceRecognizer, centre_landmarks, whiten_landmarks
from landmarks.score import landmark_scores, pad_landmarks

from .encoder_check import REAL_SET_KEYS, HolisticSet, load_real_sets
from .metrics import evaluate_scores

CROP_DESCRIPTORS = ("calc", "untrained", "hog", "recogniser")


@dataclass
class Landmarks:
    sizes: np.ndarray   # (n, 2) box widths and heights
    crops: np.ndarray   # (n, 120, 160) uint8


def image_landmarks(recognizer: PlaceRecognizer, path) -> Landmarks:
    """The recogniser's boxes and crops of one image file (the same steps as ``describe``:
    BING sees the colour image, the crops come from the equalised gray one)."""
    image = load_image(path)
    equalised = recognizer.equalised(to_gray(image, str(path)))
    boxes = propose(to_uint8(image), recognizer.config.proposals, recognizer.bing())
    return Landmarks(box_sizes(boxes), crop_landmarks(equalised, boxes, recognizer.config.crops.aspect))


def describe_crops(kind: str, crops: np.ndarray, encoder: CalcEncoder, centre: bool = False) -> np.ndarray:
    """One image's crop descriptors, centred on their mean like the recogniser's when ``centre``."""
    if kind == "hog":
        d = l2_normalize(np.stack([hog_of_prepared(c) for c in crops]) if len(crops)
                         else np.zeros((0, 3648), np.float32))
    else:
        d = encoder.encode_prepared(crops)
    return centre_landmarks(d) if centre and len(d) else d


def crop_descriptors(lms: list[Landmarks], encoders: dict[str, CalcEncoder], centre: bool,
                     whitening=None) -> Iterator[tuple[str, list[np.ndarray]]]:
    """Each crop descriptor of :data:`CROP_DESCRIPTORS`, in order, with every image's rows. The
    ``recogniser`` rows are the ``calc`` ones with ``whitening`` (the recogniser's landmark
    whitening, or None when it applies none), not a second CALC pass."""
    calc = None
    for kind in CROP_DESCRIPTORS:
        if kind == "recogniser":
            yield kind, calc if whitening is None else [whiten_landmarks(d, whitening) for d in calc]
            continue
        described = [describe_crops(kind, lm.crops, encoders.get(kind, encoders["calc"]), centre) for lm in lms]
        if kind == "calc":
            calc = described
        yield kind, described


def score_matrices(q_desc, q_sizes, db_desc, db_sizes, cfg) -> tuple[np.ndarray, np.ndarray]:
    """(Q, D) landmark scores and mutual-match counts, every query against every database image."""
    stored, wh, counts = pad_landmarks(db_desc, db_sizes)
    rows = [landmark_scores(d, s, stored, wh, counts, cfg) for d, s in zip(q_desc, q_sizes)]
    return np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])


def check_set(s: HolisticSet, recognizer: PlaceRecognizer, encoders: dict[str, CalcEncoder]) -> dict:
    cfg = replace(recognizer.config.matching, shortlist=0)
    db_lm = [image_landmarks(recognizer, p) for p in s.paths[0]]
    q_lm = [image_landmarks(recognizer, p) for p in s.paths[1]]
    out = {}
    centre = recognizer.config.crops.centre
    whitening = recognizer.encoder.landmark_whitening if recognizer.whitens_landmarks else None
    for (kind, q_desc), (_, db_desc) in zip(crop_descriptors(q_lm, encoders, centre, whitening),
                                            crop_descriptors(db_lm, encoders, centre, whitening)):
        scores, mutual = score_matrices(q_desc, [l.sizes for l in q_lm], db_desc, [l.sizes for l in db_lm], cfg)
        m = evaluate_scores(scores, s.ground_truth)
        out[kind] = {"recall_at_1": m.recall_at_1, "auc": m.auc,
                     "mutual_true_pairs": float(mutual[s.ground_truth].mean()),
                     "mutual_all_pairs": float(mutual.mean())}
    out["boxes_per_image"] = float(np.mean([len(l.sizes) for l in db_lm + q_lm]))
    return out


def main(argv: list[str] | None = None) -> int:
    from landmarks.config import ConfigError, RecognizerConfig

    p = argparse.ArgumentParser(prog="python -m eval.landmark_check", description=__doc__.split("\n\n")[0])
    p.add_argument("--data-root", help="folder holding the real sets (default: $LANDMARKS_DEV_DATA, else "
                   "$LANDMARKS_DATA_ROOT, else ../shared/data)")
    p.add_argument("--sets", default=",".join(REAL_SET_KEYS), help="comma list of real sets")
    p.add_argument("--weights", help="CALC weights for the 'calc' crop descriptor (default: bundled)")
    p.add_argument("--bing-dir", help="folder holding the BING model files")
    p.add_argument("--config", metavar="FILE", help="recogniser TOML whose proposals, crops and matching options "
                   "are checked (default: the defaults), e.g. configs/realtime.toml")
    args = p.parse_args(argv)
    from calc_core.runtime import retain_freed_memory

    retain_freed_memory()
    try:
        cfg = RecognizerConfig.from_flag(args.config)
    except (ConfigError, OSError) as exc:
        print(f"error: --config: {exc}", file=sys.stderr)
        return 2
    if args.weights:
        cfg.weights = args.weights
    if args.bing_dir:
        cfg.proposals.bing_dir = args.bing_dir
    try:
        recognizer = PlaceRecognizer(cfg)
        sets = load_real_sets(args.data_root, keys=tuple(k.strip() for k in args.sets.split(",") if k.strip()))
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    encoders = {"calc": recognizer.encoder,
                "untrained": CalcEncoder.untrained(0, equalize=recognizer.encoder.equalize, precision="fp32")}
    print("set | crop descriptor | R@1 | PR-AUC | mutual matches: true pairs | all pairs")
    for s in sets:
        r = check_set(s, recognizer, encoders)
        for kind in CROP_DESCRIPTORS:
            v = r[kind]
            print(f"{s.key} ({s.n_queries} q, {r['boxes_per_image']:.0f} boxes/image) | {kind} | "
                  f"{v['recall_at_1']:.3f} | {v['auc']:.3f} | {v['mutual_true_pairs']:.1f} | "
                  f"{v['mutual_all_pairs']:.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
