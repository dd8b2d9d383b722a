"""Step 1: landmark proposals — boxes (x0, y0, x1, y1) in image pixels, best first.

BING (Cheng et al., CVPR 2014) computed by ``landmarks.bing`` from OpenCV's trained model files;
it returns exactly the boxes, in exactly the order, of opencv-contrib's
``cv2.saliency.ObjectnessBING`` (tested), at a fraction of its cost. As that binding does, the
colour-space models are taken in turn (MAXBGR, HSV, gray), each ranked most object-like first;
here the next one is computed only while fewer than ``n_landmarks`` boxes survive filtering and
non-maximum suppression, which is rarely (each gives ~2,000 windows).

``grid``, ``random`` and ``bing_random`` sources exist for the ablation "does BING matter?".
"""
from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from .bing import COLOUR_SPACES, BingModel, BingModelFileError, bing_boxes, load_model
from .config import ProposalConfig

BING_MODEL_FILES = {  # sha256 of the files in opencv_contrib (Apache-2.0)
    "ObjNessB2W8HSV.idx.yml.gz": "371eca212f3453bea69dd725339d83a733290d081ff1e0a3b127bd41bec40173",
    "ObjNessB2W8HSV.wS1.yml.gz": "e9c2856a4569400871eac10c4b8f8646221cbcf003e993c3b3f6464ed7f8c5a8",
    "ObjNessB2W8HSV.wS2.yml.gz": "504b1549771a471c01157a620580855399d13da502e2a847dd31308f03913f82",
    "ObjNessB2W8I.idx.yml.gz": "20619776b70b102b28dffc8f8a428701199f08382357444939f15bad8a8e188b",
    "ObjNessB2W8I.wS1.yml.gz": "dfa805f962a921c62278ff214bdf67fa97d41d6c0b87b1243481c8f69b32b57f",
    "ObjNessB2W8I.wS2.yml.gz": "a235c9c487cf3cfcb0434ab2ee5a747c8656ae2c60ea6a7fc47b089e7e93cf11",
    "ObjNessB2W8MAXBGR.idx.yml.gz": "c7951b18070a58a34416bb0849735d8bf51562be921b45f343a4e6f9f4250974",
    "ObjNessB2W8MAXBGR.wS1.yml.gz": "a71b5c719cd32ef8169f790c47153720e3008bdfb2c7405f97b84ab19e48f7d3",
    "ObjNessB2W8MAXBGR.wS2.yml.gz": "3974d58a5be3df7ae65158be488ca7f87393eaaa045cf4724566d92d1ff30920",
}
BING_URL = ("https://raw.githubusercontent.com/opencv/opencv_contrib/4.x/modules/saliency/samples/"
            "ObjectnessTrainedModel/{name}")


class BingModelError(FileNotFoundError):
    """The BING model files are not where they were looked for and could not be fetched."""


def _has_models(folder: Path) -> bool:
    return all((folder / name).is_file() for name in BING_MODEL_FILES)


# a development checkout beside ../shared (as the evaluation data is found): used before a download
BESIDE_REPO_BING = Path(__file__).resolve().parents[2] / "shared" / "models" / "bing"


def find_bing_dir(explicit: str | None = None, allow_download: bool = True) -> Path:
    """The BING model folder: explicit path, $LANDMARKS_BING_DIR, the user cache,
    ``../shared/models/bing`` beside the repository, else a download into the user cache."""
    if explicit:
        folder = Path(explicit).expanduser()
        where = "from --bing-dir, or the config's proposals.bing_dir, relative to the config file"
        if not folder.is_dir():
            raise BingModelError(f"BING model folder {folder} ({where}): "
                                 + ("a file, not a folder" if folder.exists() else "no such folder"))
        if not _has_models(folder):
            missing = [n for n in BING_MODEL_FILES if not (folder / n).is_file()]
            raise BingModelError(f"BING model folder {folder} ({where}) lacks {', '.join(missing)}")
        return folder
    env = os.environ.get("LANDMARKS_BING_DIR")
    if env:
        folder = Path(env).expanduser()
        if not _has_models(folder):
            raise BingModelError(f"LANDMARKS_BING_DIR={env} does not hold the BING model files "
                                 f"({', '.join(BING_MODEL_FILES)})")
        return folder
    from .download import DownloadError, download, downloads_vetoed, user_cache_dir

    cache = user_cache_dir() / "bing"
    if _has_models(cache):
        return cache
    if _has_models(BESIDE_REPO_BING):
        return BESIDE_REPO_BING
    if not allow_download or downloads_vetoed():
        raise BingModelError(_where_to_put(cache))
    try:   # a failed first fetch removes the folders it made; files already verified stay
        for name, digest in BING_MODEL_FILES.items():
            if not (cache / name).is_file():
                download(BING_URL.format(name=name), cache / name, f"sha256:{digest}", progress=False)
    except DownloadError as exc:
        raise BingModelError(f"{exc.failure}; {_where_to_put(cache)}") from None   # where to put all nine, not one
    return cache


def _where_to_put(cache: Path) -> str:
    return ("BING model files (ObjNessB2W8{MAXBGR,HSV,I}.{idx,wS1,wS2}.yml.gz from opencv_contrib "
            "modules/saliency/samples/ObjectnessTrainedModel) not found. Put them in a folder and pass "
            f"--bing-dir FOLDER, set LANDMARKS_BING_DIR or [proposals] bing_dir, or copy them to {cache}.")


class BingProposer:
    """BING's three colour-space models from one folder, all loaded (and so checked) at once:
    a bad HSV or gray file fails here, not on the rare image that needs it. Read-only after
    construction, so safe to share between threads."""

    def __init__(self, model_dir: Path):
        self.model_dir = Path(model_dir)
        try:
            self._models = {c: load_model(self.model_dir, c) for c in COLOUR_SPACES}
        except BingModelFileError as exc:   # one error type for "the BING model is unusable"
            raise BingModelError(str(exc)) from None

    def model(self, colour_space: str) -> BingModel:
        return self._models[colour_space]

    def ranked_boxes(self, bgr: np.ndarray, colour_space: str = "MAXBGR", min_side: float = 0) -> np.ndarray:
        """BING boxes of a uint8 BGR image, best first, 0-based int32 (x0, y0, x1, y1), x1/y1
        exclusive; window sizes with a side under ``min_side`` pixels are not computed."""
        return bing_boxes(bgr, self.model(colour_space), min_side)


def box_sizes(boxes: np.ndarray) -> np.ndarray:
    """(N, 4) boxes -> (N, 2) widths and heights."""
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    return np.stack([boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]], axis=1)


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over union of every box in a with every box in b."""
    a = np.asarray(a, np.float32).reshape(-1, 4)
    b = np.asarray(b, np.float32).reshape(-1, 4)
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = iw * ih
    area_a = np.prod(box_sizes(a), axis=1)
    area_b = np.prod(box_sizes(b), axis=1)
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-9)


def non_maximum_suppression(boxes: np.ndarray, iou_threshold: float, max_keep: int) -> np.ndarray:
    """Indices of boxes kept greedily in the given (rank) order, dropping heavy overlaps.

    At most ``max_keep`` rounds, each one vectorised over the remaining boxes, so thousands of
    BING boxes cost ~50 array operations, not a Python loop per box.
    """
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    remaining = np.arange(len(boxes))
    keep: list[int] = []
    while remaining.size and len(keep) < max_keep:
        best = remaining[0]
        keep.append(int(best))
        overlap = iou_matrix(boxes[best:best + 1], boxes[remaining[1:]])[0]
        remaining = remaining[1:][overlap <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def filter_boxes(boxes: np.ndarray, width: int, height: int, cfg: ProposalConfig) -> np.ndarray:
    """Drop boxes too small, too large or too elongated; keeps rank order. Returns a mask."""
    wh = box_sizes(boxes)
    w, h = wh[:, 0], wh[:, 1]
    short = min(width, height)
    ok = (w >= cfg.min_side * short) & (h >= cfg.min_side * short) & (w > 0) & (h > 0)
    ok &= (w * h) <= cfg.max_area * width * height
    ok &= np.maximum(w, h) <= cfg.max_aspect * np.maximum(np.minimum(w, h), 1e-9)
    return ok


def grid_boxes(width: int, height: int, n: int) -> np.ndarray:
    """A uniform multi-scale grid of about n boxes (ablation baseline for BING)."""
    boxes = []
    for cells in (2, 3, 4, 5, 6, 8):
        bw, bh = width / cells, height / cells
        for r in range(cells):
            for c in range(cells):
                boxes.append((c * bw, r * bh, (c + 1) * bw, (r + 1) * bh))
    boxes = np.asarray(boxes, np.float32)
    if len(boxes) > n:  # evenly thin the list across all scales
        boxes = boxes[np.linspace(0, len(boxes) - 1, n).round().astype(int)]
    return boxes


def random_boxes(width: int, height: int, n: int, cfg: ProposalConfig, rng: np.random.Generator) -> np.ndarray:
    """n random boxes obeying the same size/aspect limits as the BING filter (ablation baseline)."""
    short = min(width, height)
    lo = max(cfg.min_side * short, 1.0)
    out = np.zeros((0, 4), np.float32)
    while len(out) < n:
        w = rng.uniform(lo, width, 4 * n)
        h = rng.uniform(lo, height, 4 * n)
        x0 = rng.uniform(0, 1, 4 * n) * (width - w)
        y0 = rng.uniform(0, 1, 4 * n) * (height - h)
        cand = np.stack([x0, y0, x0 + w, y0 + h], 1).astype(np.float32)
        out = np.concatenate([out, cand[filter_boxes(cand, width, height, cfg)]])
    return out[:n]


def working_image(bgr: np.ndarray, working_side: int) -> tuple[np.ndarray, float]:
    """The image shrunk (never enlarged) so its longer side is ``working_side``; and the scale used."""
    h, w = bgr.shape[:2]
    scale = min(1.0, working_side / max(h, w))
    if scale < 1.0:
        bgr = cv2.resize(bgr, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    return bgr, scale


def as_bgr(image: np.ndarray) -> np.ndarray:
    """BING needs 3 channels: gray is replicated, BGRA loses alpha."""
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


def equalized_bgr(bgr: np.ndarray, mode: str) -> np.ndarray:
    """BING's input with its contrast normalised: "luma" equalises the luminance histogram and keeps
    the colour, "gray" gives the equalised gray image in all three channels; "off" is the identity."""
    if mode == "off":
        return bgr
    if mode == "gray":
        return cv2.cvtColor(cv2.equalizeHist(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)), cv2.COLOR_GRAY2BGR)
    ycrcb = cv2.cvtColor(bgr, cv2.COLOR_BGR2YCrCb)
    ycrcb[..., 0] = cv2.equalizeHist(np.ascontiguousarray(ycrcb[..., 0]))
    return cv2.cvtColor(ycrcb, cv2.COLOR_YCrCb2BGR)


def propose(image: np.ndarray, cfg: ProposalConfig, bing: BingProposer | None = None) -> np.ndarray:
    """Up to ``cfg.n_landmarks`` boxes (float32 (N, 4), full-resolution pixels), best first."""
    h, w = image.shape[:2]
    if cfg.source == "grid":
        return grid_boxes(w, h, cfg.n_landmarks)
    if cfg.source == "random":
        return _random_boxes_of(image, cfg.n_landmarks, cfg)
    if bing is None:
        raise ValueError(f"proposals.source = {cfg.source!r} needs a BingProposer")
    if cfg.source == "bing_random":   # under night, random boxes recur better than BING's (docs/ablations.md)
        n_random = cfg.n_landmarks // 2
        best = best_bing_boxes(image, replace(cfg, n_landmarks=cfg.n_landmarks - n_random), bing)
        return np.concatenate([best, _random_boxes_of(image, n_random, cfg)])
    return best_bing_boxes(image, cfg, bing)


def _random_boxes_of(image: np.ndarray, n: int, cfg: ProposalConfig) -> np.ndarray:
    """n random boxes, the same for the same image (seeded by its pixels and ``cfg.seed``)."""
    h, w = image.shape[:2]
    seed = cfg.seed + (int(np.asarray(image[::17, ::13], np.int64).sum()) % (2**31))
    return random_boxes(w, h, n, cfg, np.random.default_rng(seed))


def best_bing_boxes(image: np.ndarray, cfg: ProposalConfig, bing: BingProposer) -> np.ndarray:
    """BING's best ``cfg.n_landmarks`` boxes after size filtering and NMS, full-resolution pixels."""
    small, scale = working_image(as_bgr(image), cfg.working_side)
    small = np.ascontiguousarray(equalized_bgr(small, cfg.equalize))
    sh, sw = small.shape[:2]
    candidates = np.zeros((0, 4), np.float32)
    kept = candidates
    for colour_space in COLOUR_SPACES:
        # sizes filter_boxes would reject whole are not computed (the same boxes survive)
        raw = bing.ranked_boxes(small, colour_space, cfg.min_side * min(sh, sw)).astype(np.float32)
        raw[:, [0, 2]] = np.clip(raw[:, [0, 2]], 0, sw)
        raw[:, [1, 3]] = np.clip(raw[:, [1, 3]], 0, sh)
        # greedy NMS of a longer list keeps what it kept of the shorter one: just rerun it
        candidates = np.concatenate([candidates, raw[filter_boxes(raw, sw, sh, cfg)]])
        kept = candidates[non_maximum_suppression(candidates, cfg.nms_iou, cfg.n_landmarks)]
        if len(kept) >= cfg.n_landmarks:
            break
    return (kept / scale).astype(np.float32)
