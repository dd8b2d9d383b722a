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


def _panel(image: np.ndarray, height: int, max_width: int, min_width: int) -> tuple[np.ndarray, float, int, int]:
    """``image`` scaled to ``height`` rows, or less when that would make it wider than
    ``max_width``, centred on a black panel ``height`` tall and ``min_width`` to ``max_width``
    wide (letterboxed); with the scale and the offset (dx, dy) of the image in the panel."""
    h, w = image.shape[:2]
    scale = min(height / h, max_width / w)
    nw, nh = max(1, min(max_width, round(w * scale))), max(1, min(height, round(h * scale)))
    scaled = cv2.resize(image, (nw, nh))
    if nh == height and nw >= min_width:   # the usual case: the image is the panel
        return scaled, scale, 0, 0
    panel = np.zeros((height, max(nw, min_width), 3), np.uint8)
    dx, dy = (panel.shape[1] - nw) // 2, (height - nh) // 2
    panel[dy:dy + nh, dx:dx + nw] = scaled
    return panel, scale, dx, dy


def draw_matches(img_a: np.ndarray, img_b: np.ndarray, desc_a: ImageDescription, desc_b: ImageDescription,
                 config: MatchConfig | None = None, height: int = 360, title: str | None = None,
                 verify: VerifyConfig | None = None, names: tuple[str, str] | None = None,
                 n_labels: int = 5, pair: PairMatches | None = None, max_aspect: float = 3.0,
                 min_aspect: float = 0.5) -> np.ndarray:
    """Side-by-side BGR picture of two images' mutual landmark matches.

    Each image is scaled to ``height`` rows; one wider than ``max_aspect`` x ``height`` is
    scaled to that width instead and letterboxed (black above and below), one narrower than
    ``min_aspect`` x ``height`` is centred on a panel that wide: however odd the images, the
    picture stays at most ``2 * max_aspect * height`` wide (a 2000 x 3 image no longer makes it
    240640 pixels wide, past what JPEG can store) and its labels have room.

    Only matched boxes are drawn: the spatially consistent pairs (``verify``, default the
    recogniser's defaults) in colour joined by lines, the others (off the placement, counted at
    ``inconsistent_weight``) as thin grey boxes; the
    ``n_labels`` best consistent pairs carry their score term (1 = identical descriptors and box
    shapes). ``names`` label the two images; ``title`` replaces the summary line at the top;
    ``pair`` is :func:`verify_pair`'s result when the caller has it already."""
    cfg = config or MatchConfig()
    max_width, min_width = max(1, round(max_aspect * height)), max(1, round(min_aspect * height))
    a, sa, ax, ay = _panel(_as_bgr(img_a), height, max_width, min_width)
    b, sb, bx, by = _panel(_as_bgr(img_b), height, max_width, min_width)
    canvas = np.concatenate([a, b], axis=1)
    off = a.shape[1]
    shift = {0: (ax, ay), off: (off + bx, by)}   # where each image lies in the canvas

    def rect(box, scale, side, colour, thick):
        dx, dy = shift[side]
        x0, y0, x1, y1 = (np.asarray(box) * scale).round().astype(int)
        cv2.rectangle(canvas, (x0 + dx, y0 + dy), (x1 + dx - 1, y1 + dy - 1), colour, thick)
        return (x0 + x1) // 2 + dx, (y0 + y1) // 2 + dy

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


def draw_score_matrix(scores: np.ndarray, closures: list[tuple[int, int]], min_side: int = 400,
                      frames: int | None = None) -> np.ndarray:
    """A (frames, frames) score matrix as a BGR picture: brighter = more similar, grey where a
    frame had no score (itself, recent frames, the future), a red dot per accepted closure
    (row = the frame that closed the loop, column = the frame it matched), in a white margin that
    says so, with the first and last frame numbers on both axes. ``frames``: how many frames the
    rows stand for, when the matrix is pooled over blocks of frames (the axis labels)."""
    scores = np.asarray(scores, np.float64)
    n = max(scores.shape[0], 1)
    last = (frames if frames is not None else n) - 1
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
    text((left + pic.shape[1] - 30, top - 8), str(last))
    text((4, top + 12), "0")
    text((4, top + side - 4), str(last))
    return canvas
