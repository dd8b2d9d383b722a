"""Set-up: the encoder and recogniser the benchmark times, the sample of training photos that
varies its databases, and what the table says about the machine."""
from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Callable

import torch

from calc_core import CalcEncoder, WeightsError
from calc_core.encoder import BUNDLED_WEIGHTS, cpu_has_fast_bf16
from calc_core.progress import progress
from eval.datasets import REPO_ROOT, list_images
from eval.vocabulary import default_train_dir
from landmarks import PlaceRecognizer, RecognizerConfig
from landmarks.config import CropConfig, ProposalConfig

SHARED = REPO_ROOT.parent / "shared"
DEFAULT_BING_DIR = SHARED / "models" / "bing"
DEFAULT_TRAIN_IMAGES = SHARED / "data" / "train_images"
# what a line about missing training photos adds: how to point the bench at them
TRAIN_DIR_HINT = "--train-dir DIR or $LANDMARKS_TRAIN_DIR names the folder of training photos"


def train_images_dir(explicit: str | Path | None = None) -> Path:
    """The training photos: ``explicit`` (``--train-dir``), else $LANDMARKS_TRAIN_DIR, else
    ../shared/data/train_images beside the repository."""
    return Path(explicit).expanduser() if explicit else default_train_dir()


def describe_all(recognizer: PlaceRecognizer, images, label: str) -> list:
    """``recognizer.describe`` of every image (arrays or files), with a progress bar on a terminal."""
    return [recognizer.describe(x) for x in progress(images, label)]


def machine_info(encoder: CalcEncoder) -> dict:
    """What the table's header says about this machine: CPU, threads, load, bf16, versions."""
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        cpuinfo = ""
    model = next((line.split(":", 1)[1].strip() for line in cpuinfo.splitlines() if line.startswith("model name")),
                 platform.processor() or "unknown CPU")
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {"cpu": model, "logical_cpus": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "amx_bf16": " amx_bf16" in cpuinfo,
            "cpu_has_fast_bf16": cpu_has_fast_bf16(), "bf16_used": encoder.precision == "bf16",
            "precision": encoder.precision, "load_avg_1_5_15min": load, "python": platform.python_version()}


def load_encoder() -> tuple[CalcEncoder, str]:
    """The bundled crop encoder, else the untrained seed-0 one (said in the table)."""
    try:
        enc = CalcEncoder.pretrained(precision="auto")
        return enc, f"bundled ({enc.weights_hash})"
    except WeightsError:
        return CalcEncoder.untrained(0, precision="auto"), \
            f"untrained(0): bundled weights missing ({BUNDLED_WEIGHTS.name})"


def whole_image_encoder(crops: CalcEncoder) -> CalcEncoder:
    """What the recogniser's default uses for whole images beside ``crops``: the bundled holistic
    file when ``crops`` is the bundled crop file, else ``crops`` itself (one file for both)."""
    if crops.weights_hash.startswith("untrained"):
        return crops
    try:
        return CalcEncoder.pretrained("holistic", precision=crops.precision)
    except WeightsError:
        return crops


def proposal_config(bing_dir: str | Path | None = None, n_landmarks: int = ProposalConfig.n_landmarks
                    ) -> ProposalConfig:
    """BING from ``bing_dir``, else $LANDMARKS_BING_DIR, else ../shared/models/bing where it exists."""
    if bing_dir is None and not os.environ.get("LANDMARKS_BING_DIR") and DEFAULT_BING_DIR.is_dir():
        bing_dir = DEFAULT_BING_DIR
    if bing_dir is not None:
        return ProposalConfig(n_landmarks=n_landmarks, bing_dir=str(bing_dir), allow_download=False)
    return ProposalConfig(n_landmarks=n_landmarks, allow_download=False)


def make_recognizer(encoder: CalcEncoder, bing_dir: str | Path | None = None,
                    n_landmarks: int = ProposalConfig.n_landmarks) -> PlaceRecognizer:
    """The default recogniser around ``encoder`` (crops; whole images as :func:`whole_image_encoder`),
    with uncentred landmarks: the bench compares float16 with int8 storage, whose codes are unsigned."""
    return PlaceRecognizer(RecognizerConfig(proposals=proposal_config(bing_dir, n_landmarks),
                                            crops=CropConfig(centre=False)),
                           encoder=encoder, holistic_encoder=whole_image_encoder(encoder))


def train_image_sample(n: int, root: Path = DEFAULT_TRAIN_IMAGES, log: Callable[[str], None] = lambda s: None
                       ) -> list[Path]:
    """n images spread evenly over the sub-folders of the training set (deterministic); none,
    said in one line to ``log``, when ``root`` holds no images."""
    if n <= 0:
        return []
    groups = ([list_images(d) for d in sorted(p for p in root.iterdir() if p.is_dir())] or [list_images(root)]
              if root.is_dir() else [])
    groups = [g for g in groups if g]
    if not groups:
        log(f"query-time databases without training photos (gardens_point_mini's only): no images in {root} "
            f"({TRAIN_DIR_HINT})")
        return []
    out: list[Path] = []
    for k in range(n):
        g = groups[k % len(groups)]
        r = k // len(groups)
        per_group = -(-n // len(groups))
        out.append(g[(r * len(g)) // per_group])
    return out
