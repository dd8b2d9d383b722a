"""BING objectness (Cheng et al., CVPR 2014) in numpy + OpenCV, from OpenCV's trained model files.

Why not ``cv2.saliency.ObjectnessBING``: on every call it re-reads its nine gzipped model files,
runs all three colour-space models, walks pixels through ``Mat::at``, printf()s and writes a text
file (~100 ms for a 320x240 image here). This module computes the same windows, scores and order
(most object-like first within each colour space; tests/landmarks/test_bing.py checks them bit for
bit against the binding) in a few milliseconds, one colour space at a time.

The algorithm, per window size (w, h) the model was trained for:

1. resize the image so a w x h window becomes 8 x 8;
2. gradient magnitude min(|gx| + |gy|, 255) (colour space: max over B, G, R; HSV; or gray);
3. stage I: correlate the 8x8 linear filter with the gradient map. As in the original, the filter
   is its 2-term binary approximation and only the top 4 bits of the gradient count, so the score
   is exactly  c0 * <s0, g >> 4> + c1 * <s1, g >> 4>  for sign patterns s0, s1;
4. non-maximum suppression of 5x5 neighbourhoods, keeping the best 250 windows per size;
5. stage II: score * a_size + b_size, calibrating scores across sizes.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

ColourSpace = Literal["MAXBGR", "HSV", "I"]
COLOUR_SPACES: tuple[str, ...] = ("MAXBGR", "HSV", "I")

WINDOW = 8                 # filter side (the model's W)
NMS_RADIUS = 2             # suppression neighbourhood (2 * 2 + 1)^2 (the model's NSS)
PER_SIZE = 250             # windows kept per size, as the OpenCV binding keeps
_MIN_T = int(np.ceil(np.log2(10)))    # window sides are powers of 2 from 2^4 = 16 ...
_NUM_T = int(np.ceil(np.log2(500))) - _MIN_T + 1   # ... to 2^9 = 512: 6 widths x 6 heights


class BingModelFileError(ValueError):
    """A BING model file is unreadable or not shaped like OpenCV's ObjNessB2W8* files."""


@dataclass(frozen=True)
class BingModel:
    colour_space: str
    sizes: np.ndarray          # (K, 2) int window (width, height) of each trained size
    calibration: np.ndarray    # (K, 2) float32 stage-II (a, b): objectness = a * score + b
    signs: np.ndarray          # (2, 8, 8) float32 +-1: the binary approximation of the filter
    coeffs: np.ndarray         # (2,) float32 its coefficients


def binary_approximation(filt: np.ndarray, terms: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Greedy binary approximation filt ~ sum_k c_k s_k, s_k in {-1, +1}^64 (BING's eq. 4).

    Accumulated in float32 in raster order, as OpenCV's FilterTIG does, so scores match its bits.
    """
    residual = np.asarray(filt, np.float32).reshape(-1).copy()
    signs = np.empty((terms, residual.size), np.float32)
    coeffs = np.empty(terms, np.float32)
    for k in range(terms):
        s = np.where(residual >= 0, np.float32(1), np.float32(-1))
        avg = np.float32(0)
        for value in residual * s:                # sequential float32 sum, not pairwise
            avg = np.float32(avg + value)
        avg = np.float32(avg / np.float32(residual.size))
        signs[k], coeffs[k] = s, avg
        residual = (residual - avg * s).astype(np.float32)
    return signs.reshape(terms, WINDOW, WINDOW), coeffs


def _read_mat(path: Path, node: str) -> np.ndarray:
    if not path.is_file():
        raise BingModelFileError(f"BING model file {path} not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        try:
            mat = fs.getNode(node).mat() if fs.isOpened() else None
        finally:
            fs.release()
    except (cv2.error, SystemError):    # the binding reports some parse errors as SystemError
        mat = None
    if mat is None:
        raise BingModelFileError(f"BING model file {path} is unreadable or has no matrix {node!r}")
    return mat


def load_model(folder: str | Path, colour_space: str = "MAXBGR") -> BingModel:
    """The trained BING model ObjNessB2W8<colour_space>.{wS1,idx,wS2}.yml.gz in ``folder``."""
    if colour_space not in COLOUR_SPACES:
        raise ValueError(f"unknown BING colour space {colour_space!r}; accepted: {', '.join(COLOUR_SPACES)}")
    name = f"ObjNessB2W8{colour_space}"
    folder = Path(folder)
    filt = _read_mat(folder / f"{name}.wS1.yml.gz", name)
    raw_idx = _read_mat(folder / f"{name}.idx.yml.gz", name).reshape(-1)
    idx = raw_idx.astype(np.int64)
    calib = _read_mat(folder / f"{name}.wS2.yml.gz", name).astype(np.float32)
    if filt.shape != (WINDOW, WINDOW) or calib.shape != (len(idx), 2) or len(idx) == 0 \
            or idx.min() < 0 or idx.max() >= _NUM_T * _NUM_T or not np.array_equal(raw_idx, idx) \
            or not np.isfinite(filt).all() or not np.isfinite(calib).all():
        raise BingModelFileError(f"BING model {folder / name}.*: not a trained BING model (filter {filt.shape}, "
                                 f"sizes {idx.shape}, calibration {calib.shape}, non-integer sizes or "
                                 f"non-finite weights)")
    sizes = np.stack([2.0 ** (idx % _NUM_T + _MIN_T), 2.0 ** (idx // _NUM_T + _MIN_T)], 1).round().astype(np.int64)
    signs, coeffs = binary_approximation(filt)
    return BingModel(colour_space, sizes, calib, signs, coeffs)


def _central_difference(channels: np.ndarray, axis: int) -> np.ndarray:
    """|I(x+1) - I(x-1)| per channel along ``axis``; at the borders 2 |one-sided difference|."""
    c = np.moveaxis(channels.astype(np.int16), axis, 0)
    d = np.empty_like(c)
    d[1:-1] = np.abs(c[2:] - c[:-2])
    d[0] = 2 * np.abs(c[1] - c[0])
    d[-1] = 2 * np.abs(c[-1] - c[-2])
    return np.moveaxis(d, 0, axis)


def gradient_magnitude(bgr: np.ndarray, colour_space: str = "MAXBGR") -> np.ndarray:
    """BING's uint8 gradient map min(|gx| + |gy|, 255) of a uint8 BGR image (at least 2x2).

    MAXBGR: the largest channel difference; HSV: the sum of the HSV channel differences, halved
    inside the image; I: the gray-level difference.
    """
    if colour_space == "MAXBGR":
        gx = _central_difference(bgr, 1).max(axis=2)
        gy = _central_difference(bgr, 0).max(axis=2)
    elif colour_space == "HSV":
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
        gx = _central_difference(hsv, 1).sum(axis=2)
        gy = _central_difference(hsv, 0).sum(axis=2)
        # the original halves the inner differences and takes the border ones undoubled, which
        # is halving everything _central_difference gives (its border terms are doubled)
        gx //= 2
        gy //= 2
    elif colour_space == "I":
        gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        gx = _central_difference(gray, 1)
        gy = _central_difference(gray, 0)
    else:
        raise ValueError(f"unknown BING colour space {colour_space!r}; accepted: {', '.join(COLOUR_SPACES)}")
    return np.minimum(gx.astype(np.int32) + gy, 255).astype(np.uint8)


def window_scores(mag: np.ndarray, model: BingModel) -> np.ndarray:
    """Stage-I score of every 8x8 window of a gradient map: (H - 7, W - 7) float32, [y, x] = top-left."""
    top_bits = (mag >> 4).astype(np.float32)
    h, w = mag.shape
    out = np.zeros((h - WINDOW + 1, w - WINDOW + 1), np.float32)
    for sign, coeff in zip(model.signs, model.coeffs):
        # correlation with a +-1 kernel of 4-bit values: integer sums, exact in float32
        corr = cv2.filter2D(top_bits, cv2.CV_32F, sign, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT)
        out += coeff * np.rint(corr[:h - WINDOW + 1, :w - WINDOW + 1])
    return out


def non_maximum_suppression(scores: np.ndarray, radius: int = NMS_RADIUS, max_keep: int = PER_SIZE
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Greedy NMS on a score map: visit windows best first (equal scores: later raster index first),
    keep one unless a kept one lies within ``radius`` (Chebyshev), stop after ``max_keep``.

    Computed in rounds instead of a per-pixel loop: a window ranked above every still-undecided
    neighbour is kept by the greedy pass whatever happens elsewhere, and its neighbours are dropped.
    Returns (rows, cols) of the kept windows in greedy (rank) order.
    """
    h, w = scores.shape
    flat = scores.reshape(-1)
    order = np.argsort(flat, kind="stable")[::-1]            # best first; ties: higher index first
    rank = np.empty(flat.size, np.float32)                   # exact in float32 below 2^24 windows
    rank[order] = np.arange(flat.size, 0, -1, dtype=np.float32)   # larger = better, all > 0
    rank = rank.reshape(h, w)
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    undecided = np.ones((h, w), bool)
    kept = np.zeros((h, w), bool)
    while True:
        prio = np.where(undecided, rank, np.float32(0))
        winners = undecided & (prio == cv2.dilate(prio, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0))
        kept |= winners
        undecided &= ~cv2.dilate(winners.view(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT,
                                 borderValue=0).astype(bool)
        if not undecided.any():
            break
        # kept windows ranked above every undecided one are final: the greedy pass meets them first
        if np.count_nonzero(kept & (rank > rank[undecided].max())) >= max_keep:
            break
    rows, cols = np.nonzero(kept)
    best_first = np.argsort(-rank[rows, cols], kind="stable")
    sel = best_first[:max_keep]
    return rows[sel], cols[sel]


def bing_windows(bgr: np.ndarray, model: BingModel, per_size: int = PER_SIZE, min_side: float = 0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """All BING windows of a uint8 BGR image: boxes (N, 4) int32 0-based (x0, y0, x1, y1), x1/y1
    exclusive, and their stage-II objectness (N,) float32, in OpenCV's order of computation
    (sizes last-trained first, within a size best stage-I score first).

    Window sizes with a side below ``min_side`` pixels are skipped: they are the largest score
    maps, and clipping at the image border only shrinks boxes, so none of theirs could pass a
    minimum-side filter applied afterwards.
    """
    img_h, img_w = bgr.shape[:2]
    boxes, objectness = [], []
    for k in range(len(model.sizes) - 1, -1, -1):
        width, height = (int(v) for v in model.sizes[k])
        if height > img_h * 2 or width > img_w * 2:
            continue
        height, width = min(height, img_h), min(width, img_w)
        if min(width, height) < min_side:
            continue
        map_w, map_h = round(WINDOW * img_w / width), round(WINDOW * img_h / height)
        if map_w < WINDOW or map_h < WINDOW:
            continue
        mag = gradient_magnitude(cv2.resize(bgr, (map_w, map_h), interpolation=cv2.INTER_LINEAR_EXACT),
                                 model.colour_space)
        scores = window_scores(mag, model)
        rows, cols = non_maximum_suppression(scores, max_keep=per_size)
        # window origin back in image pixels: OpenCV scales by the integer ratio side // 8
        x0 = cols * (width // WINDOW)
        y0 = rows * (height // WINDOW)
        b = np.stack([x0, y0, np.minimum(x0 + width, img_w), np.minimum(y0 + height, img_h)], 1)
        boxes.append(b.astype(np.int32))
        a, c = model.calibration[k]
        objectness.append((scores[rows, cols] * a + c).astype(np.float32))
    if not boxes:
        return np.zeros((0, 4), np.int32), np.zeros(0, np.float32)
    return np.concatenate(boxes), np.concatenate(objectness)


def bing_boxes(bgr: np.ndarray, model: BingModel, min_side: float = 0) -> np.ndarray:
    """BING boxes of a uint8 BGR image, most object-like first: (N, 4) int32 (x0, y0, x1, y1)."""
    boxes, objectness = bing_windows(bgr, model, min_side=min_side)
    # equal objectness: the later-computed window first, as OpenCV's descending sort orders them
    return boxes[np.argsort(objectness, kind="stable")[::-1]]
