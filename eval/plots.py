"""Figures of an evaluation run: PR curves of all methods, and a few queries with their matches."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only; never needs a display
    import matplotlib.pyplot as plt

    return plt


def plot_pr_curves(results, path: Path, title: str = "") -> None:
    """All methods on one precision-recall plot, each labelled with its PR-AUC and its recall at
    100 % precision; the legend sits beside the axes so that it covers no curve."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8.5, 5), dpi=120)
    for r in results:
        c = r.metrics.curve
        recall = np.r_[0.0, c.recall]
        precision = np.r_[c.precision[0] if c.precision.size else 1.0, c.precision]
        ax.plot(recall, precision, label=f"{r.name}: PR-AUC {r.metrics.auc:.3f}, R@100P {r.metrics.recall_at_100p:.2f}")
    ax.set_xlabel("recall (of queries with a true match)")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, borderaxespad=0,
              title="R@100P: recall at 100 % precision\n(the CALC paper's r)", title_fontsize=7)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_matches(run: dict, recognizer, path: Path, n_queries: int = 4) -> None:
    """A few evenly spaced queries beside their best landmark match, mutual matches drawn."""
    import cv2

    from landmarks.recognizer import ImageDescription
    from landmarks.viz import draw_matches

    results = {r.name: r for r in run["results"]}
    chosen = results.get("landmarks") or results.get("fusion") or next(iter(results.values()))
    qs, db, gt = run["queries"], run["db"], run["ground_truth"]
    descs = run["memo"].get("_landmark_descs")
    picks = np.linspace(0, len(qs.images) - 1, min(n_queries, len(qs.images))).round().astype(int) if qs.images else []
    rows = []
    for qi in picks:
        if chosen.scores.shape[1] == 0:
            break
        di = int(np.argmax(chosen.scores[qi]))
        ok = bool(gt[qi, di])
        label = f"query {qs.names[qi]} -> {db.names[di]}  {chosen.name} {chosen.scores[qi, di]:.3f}  " + \
                ("correct" if ok else "WRONG")
        if descs is not None:
            q_d, db_d = descs[1][qi], descs[0][di]
        else:  # no landmark method in this run: show the pair without boxes rather than run BING
            q_d = db_d = ImageDescription(np.zeros((0, 4), np.float32), np.zeros((0, 1064), np.float32),
                                          np.zeros(1064, np.float32), (0, 0))
        pic = draw_matches(qs.images[qi], db.images[di], q_d, db_d, recognizer.config.matching, height=240,
                           title=label, verify=recognizer.config.verification,
                           names=(f"query {qs.names[qi]}", f"database {db.names[di]}"))
        rows.append(pic)
    if not rows:
        canvas = np.zeros((60, 400, 3), np.uint8)
        cv2.putText(canvas, "no queries", (10, 35), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 1)
    else:
        width = max(r.shape[1] for r in rows)
        canvas = np.concatenate([np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)
    if not cv2.imwrite(str(path), canvas):   # OpenCV says False, never why
        raise OSError(f"cannot write {path}")
