"""Pictures a user looks at to trust or debug a match."""
from __future__ import annotations

import cv2
import numpy as np

from calc_core.preprocess import to_uint8

from .config import MatchConfig, VerifyConfig
from .recognizer import ImageDescription
from .verify import PairMatches, verify_pair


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
                 verify: VerifyConfig | None = None, names: tuple[str, str] | None = None,
                 n_labels: int = 5, pair: PairMatches | None = None) -> np.ndarray:
    """Side-by-side BGR picture of two images' mutual landmark matches.

    Only matched boxes are drawn: the spatially consistent pairs (``verify``, default the
    recogniser's defaults) in colour joined by lines, the others (off the placement, counted at
    ``inconsistent_weight``) as thin grey boxes; the
    ``n_labels`` best consistent pairs carry their score term (1 = identical descriptors and box
    shapes). ``names`` label the two images; ``title`` replaces the summary line at the top;
    ``pair`` is :func:`verify_pair`'s result when the caller has it already."""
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

    def text(at, label, colour=(255, 255, 255)):
        (w, h), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        x, y = at
        cv2.rectangle(canvas, (x, y - h - 4), (x + w + 4, y + 3), (0, 0, 0), -1)
        cv2.putText(canvas, label, (x + 2, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)

    n_pairs = n_kept = 0
    if desc_a.n_landmarks and desc_b.n_landmarks:
        pair = pair if pair is not None else verify_pair(desc_a, desc_b, cfg, verify or VerifyConfig())
        ii, jj, terms, kept = pair.i, pair.j, pair.terms, pair.consistent
        n_pairs, n_kept = len(ii), int(kept.sum())
        for i, j in zip(ii[~kept], jj[~kept]):
            rect(desc_a.boxes[i], sa, 0, (150, 150, 150), 1)
            rect(desc_b.boxes[j], sb, off, (150, 150, 150), 1)
        order = np.argsort(-terms[kept], kind="stable")
        for rank, k in enumerate(np.flatnonzero(kept)[order]):
            colour = _colour(rank)
            ca = rect(desc_a.boxes[ii[k]], sa, 0, colour, 2)
            cb = rect(desc_b.boxes[jj[k]], sb, off, colour, 2)
            cv2.line(canvas, ca, cb, colour, 1, cv2.LINE_AA)
            if rank < n_labels:
                text((ca[0] + 3, ca[1] - 3), f"{terms[k]:.2f}", colour)
    if names:
        text((4, height - 6), names[0])
        text((off + 4, height - 6), names[1])
    text((4, 18), title if title is not None else
         f"{n_pairs} mutual landmark matches, {n_kept} spatially consistent (colour; grey: off the placement)")
    return canvas


def draw_score_matrix(scores: np.ndarray, closures: list[tuple[int, int]], min_side: int = 400) -> np.ndarray:
    """A (frames, frames) score matrix as a BGR picture: brighter = more similar, grey where a
    frame had no score (itself, recent frames, the future), a red dot per accepted closure
    (row = the frame that closed the loop, column = the frame it matched), in a white margin that
    says so, with the first and last frame numbers on both axes."""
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
    top, left, bottom = 44, 48, 8
    side = pic.shape[0]
    canvas = np.full((side + top + bottom, pic.shape[1] + left + 8, 3), 255, np.uint8)
    canvas[top:top + side, left:left + pic.shape[1]] = pic

    def text(xy, s, size=0.45):
        cv2.putText(canvas, s, xy, cv2.FONT_HERSHEY_SIMPLEX, size, (0, 0, 0), 1, cv2.LINE_AA)

    text((4, 16), f"rows: frames, columns: earlier frames, red: {len(closures)} closures", 0.4)
    text((left, top - 8), "0")
    text((left + pic.shape[1] - 30, top - 8), str(n - 1))
    text((4, top + 12), "0")
    text((4, top + side - 4), str(n - 1))
    return canvas
