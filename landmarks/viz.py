"""Pictures a user looks at to trust or debug a match."""
from __future__ import annotations

import cv2
import numpy as np

from calc_core.preprocess import to_uint8

from .config import MatchConfig
from .match import cosine_similarity
from .recognizer import ImageDescription
from .score import match_terms


def _as_bgr(image: np.ndarray) -> np.ndarray:
    image = to_uint8(image)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image.copy()


def _colour(k: int) -> tuple[int, int, int]:
    hue = int(k * 47) % 180  # well-spread hues so neighbouring matches differ
    return tuple(int(c) for c in cv2.cvtColor(np.uint8([[[hue, 220, 255]]]), cv2.COLOR_HSV2BGR)[0, 0])


def draw_matches(img_a: np.ndarray, img_b: np.ndarray, desc_a: ImageDescription, desc_b: ImageDescription,
                 config: MatchConfig | None = None, height: int = 360, title: str | None = None,
                 show_unmatched: bool = True) -> np.ndarray:
    """Side-by-side BGR picture: both images at the same height, every proposal box in grey,
    the matched (mutual) landmark pairs in colour joined by lines, each labelled with its term."""
    cfg = config or MatchConfig()
    a, b = _as_bgr(img_a), _as_bgr(img_b)
    sa, sb = height / a.shape[0], height / b.shape[0]
    a = cv2.resize(a, (max(1, round(a.shape[1] * sa)), height))
    b = cv2.resize(b, (max(1, round(b.shape[1] * sb)), height))
    canvas = np.concatenate([a, b], axis=1)
    off = a.shape[1]

    def rect(box, scale, dx, colour, thick):
        x0, y0, x1, y1 = (np.asarray(box) * scale).round().astype(int)
        cv2.rectangle(canvas, (x0 + dx, y0), (x1 + dx - 1, y1 - 1), colour, thick)
        return (x0 + x1) // 2 + dx, (y0 + y1) // 2

    if show_unmatched:
        for box in desc_a.boxes:
            rect(box, sa, 0, (128, 128, 128), 1)
        for box in desc_b.boxes:
            rect(box, sb, off, (128, 128, 128), 1)
    n_pairs = 0
    if desc_a.n_landmarks and desc_b.n_landmarks:
        sim = cosine_similarity(desc_a.landmarks, desc_b.landmarks)
        ii, jj, terms = match_terms(sim, desc_a.box_sizes, desc_b.box_sizes, cfg)
        n_pairs = len(ii)
        for k, (i, j, t) in enumerate(zip(ii, jj, terms)):
            colour = _colour(k)
            ca = rect(desc_a.boxes[i], sa, 0, colour, 2)
            cb = rect(desc_b.boxes[j], sb, off, colour, 2)
            cv2.line(canvas, ca, cb, colour, 1, cv2.LINE_AA)
            cv2.putText(canvas, f"{t:.2f}", (ca[0] + 3, ca[1] - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    label = title if title is not None else f"{n_pairs} matched landmark pairs"
    cv2.rectangle(canvas, (0, 0), (min(canvas.shape[1], 9 * len(label) + 10), 22), (0, 0, 0), -1)
    cv2.putText(canvas, label, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def draw_score_matrix(scores: np.ndarray, closures: list[tuple[int, int]], min_side: int = 400) -> np.ndarray:
    """A (frames, frames) score matrix as a BGR picture: brighter = more similar, grey where a
    frame had no score (itself, recent frames, the future), a red dot per accepted closure
    (row = the frame that closed the loop, column = the frame it matched)."""
    scores = np.asarray(scores, np.float64)
    n = max(scores.shape[0], 1)
    finite = np.isfinite(scores)
    pic = np.full(scores.shape + (3,), 96, np.uint8)
    if finite.any():
        lo, hi = np.percentile(scores[finite], [1, 99])
        scaled = np.clip((scores - lo) / (hi - lo if hi > lo else 1.0), 0, 1)
        colour = cv2.applyColorMap((np.nan_to_num(scaled) * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
        pic[finite] = colour[finite]
    scale = max(1, int(np.ceil(min_side / n)))
    pic = cv2.resize(pic, (pic.shape[1] * scale, pic.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    for i, j in closures:
        cv2.circle(pic, (int(j * scale + scale // 2), int(i * scale + scale // 2)), max(2, scale), (0, 0, 255), -1)
    return pic
