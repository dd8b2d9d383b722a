"""``python -m calc_core evaluate``: the model card's table.

Holistic descriptors only (one per image, cosine similarity). Rows: each weights file given (the
bundled weights by default), the untrained encoder (``CalcEncoder.untrained(seed=0)``, same
preprocessing as the first trained one) and the 3,648-D HOG of the same 160x120 image. Columns:
recall@1 and PR-AUC on the held-back synthetic check (fixed seed) and on gardens_point_mini.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .data import load_gray, split_images
from .encoder import BUNDLED_WEIGHTS, CalcEncoder
from .hog import hog_descriptor
from .synthetic import RetrievalSet, make_synthetic_set, score_matrix
from .train import load_config


def _mini_set(mini_dir: str | None) -> RetrievalSet | None:
    from eval.datasets import gardens_point_mini
    from landmarks.images import load_image

    try:
        ds = gardens_point_mini(mini_dir)
    except FileNotFoundError as exc:
        print(f"gardens_point_mini not found, column left empty: {exc}")
        return None
    return RetrievalSet([load_image(p) for p in ds.database], [load_image(p) for p in ds.queries], ds.ground_truth)


def _metrics(describe, rs: RetrievalSet) -> tuple[float, float]:
    from eval.metrics import evaluate_scores

    m = evaluate_scores(score_matrix(describe, rs), rs.ground_truth)
    return m.recall_at_1, m.auc


def run_evaluate(args) -> list[dict]:
    cfg = load_config(args.config) if Path(args.config).exists() else None
    data_dir = cfg.data_dir if cfg else "../shared/data/train_images"
    fraction = cfg.held_out_fraction if cfg else 0.05
    check_size = cfg.check_size if cfg else 200
    _, held = split_images(data_dir, fraction)
    synthetic = make_synthetic_set(load_gray(held[:check_size], cfg.max_side if cfg else 320))
    mini = _mini_set(args.mini_dir)

    weights = [Path(w) for w in args.weights] or [BUNDLED_WEIGHTS]
    encoders = [(str(w), CalcEncoder.from_file(w, precision="fp32")) for w in weights]
    rows_spec = [(name, enc.encode) for name, enc in encoders]
    # baselines with the same preprocessing as each evaluated encoder (equalisation on or off)
    for eq in sorted({enc.equalize for _, enc in encoders}, reverse=True):
        untrained = CalcEncoder.untrained(0, equalize=eq, precision="fp32")
        rows_spec.append((f"untrained (seed 0, equalize={eq})", untrained.encode))
        rows_spec.append((f"HOG 3648-D (equalize={eq})",
                          lambda ims, eq=eq: np.stack([hog_descriptor(i, equalize=eq) for i in ims])))

    rows = []
    for name, describe in rows_spec:
        row = {"descriptor": name}
        row["synthetic_r1"], row["synthetic_auc"] = _metrics(describe, synthetic)
        if mini is not None:
            row["mini_r1"], row["mini_auc"] = _metrics(describe, mini)
        rows.append(row)

    header = f"synthetic check: {len(synthetic.queries)} held-back photos; gardens_point_mini: " + \
             (f"{len(mini.queries)} day queries vs night database" if mini else "absent")
    print(header)
    if args.markdown:
        print("| descriptor | synthetic R@1 | synthetic PR-AUC | mini R@1 | mini PR-AUC |\n|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['descriptor']} | {r['synthetic_r1']:.3f} | {r['synthetic_auc']:.3f} | "
                  f"{r.get('mini_r1', float('nan')):.2f} | {r.get('mini_auc', float('nan')):.3f} |")
    else:
        for r in rows:
            print(f"{r['descriptor'][:60]:60s}  syn R@1 {r['synthetic_r1']:.3f}  AUC {r['synthetic_auc']:.3f}  "
                  f"mini R@1 {r.get('mini_r1', float('nan')):.2f}  AUC {r.get('mini_auc', float('nan')):.3f}")
    return rows
