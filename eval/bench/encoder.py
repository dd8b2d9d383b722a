"""1. Encoder throughput: the deployed ``CalcEncoder`` against the plain fp32 port on the same
real crops, and the encoder in fresh processes with freed memory retained or returned."""
from __future__ import annotations

import json
import statistics
import subprocess
import sys
from typing import Sequence

import numpy as np
import torch

from calc_core import CalcEncoder, l2_normalize
from calc_core.model import CalcEncoder3, paper_forward
from calc_core.preprocess import resize, to_gray, to_tensor_batch
from eval.datasets import REPO_ROOT
from landmarks import ImageDescription, PlaceRecognizer
from landmarks.crops import crop_landmarks

from .params import IMAGE_BATCH
from .timing import interleaved_median_ms


def plain_fp32_twin(encoder: CalcEncoder) -> CalcEncoder3:
    """The straight port (nn.LocalResponseNorm, NCHW, fp32) carrying the same weights."""
    net = CalcEncoder3(fast_lrn=False)
    net.load_state_dict(encoder.net.state_dict())
    return net.eval()


@torch.inference_mode()
def plain_encode(net: CalcEncoder3, batch: np.ndarray) -> np.ndarray:
    """What encode_prepared does, with the plain network and no precision/layout tricks."""
    x = torch.from_numpy(to_tensor_batch(batch))
    return l2_normalize(paper_forward(net, x).numpy())


def real_crops(recognizer: PlaceRecognizer, images: Sequence[np.ndarray],
               descriptions: Sequence[ImageDescription]) -> list[np.ndarray]:
    """Per image: its landmark crops plus the whole image, exactly the batch describe() encodes."""
    out = []
    for image, desc in zip(images, descriptions):
        gray = recognizer.equalised(to_gray(image))
        crops = crop_landmarks(gray, desc.boxes, recognizer.config.crops.aspect)
        out.append(np.concatenate([crops, resize(gray)[None]], axis=0))
    return out


def min_cosine(a: np.ndarray, b: np.ndarray) -> float:
    """Lowest row-wise cosine of two descriptor sets (two all-zero rows count as identical)."""
    na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    both_zero = (na == 0) & (nb == 0)
    cos = np.einsum("ij,ij->i", a, b) / np.maximum(na * nb, 1e-12)
    return float(np.where(both_zero, 1.0, cos).min())


def bench_encoder(encoder: CalcEncoder, per_image_batches: Sequence[np.ndarray], batches: Sequence[int],
                  warmup: int, repeats: int) -> dict:
    """crops/s of the optimised vs the plain encoder at each batch size, same crops for both.

    Batch IMAGE_BATCH (the default's landmarks + the whole image) is one image's batch as describe()
    runs it; other sizes take crops in order across images.
    """
    plain = plain_fp32_twin(encoder)
    pool = np.concatenate(per_image_batches, axis=0)
    by_batch = {}
    for bs in batches:
        one_image = [b for b in per_image_batches if len(b) == bs]
        batch = one_image[0] if one_image else pool[np.arange(bs) % len(pool)]
        (opt_ms, opt_desc), (plain_ms, plain_desc) = interleaved_median_ms(
            [lambda: encoder.encode_prepared(batch, batch_size=len(batch)), lambda: plain_encode(plain, batch)],
            warmup, repeats)
        cos = min_cosine(opt_desc, plain_desc)
        by_batch[bs] = {"crops_per_s": len(batch) / opt_ms * 1000, "crops_per_s_fp32": len(batch) / plain_ms * 1000,
                        "ms": opt_ms, "ms_fp32": plain_ms, "speedup_vs_fp32": plain_ms / opt_ms,
                        "min_cosine": cos}
    head = by_batch[batches[0]]
    return {"encoder_batch": batches[0], "encoder_crops_per_s": head["crops_per_s"],
            "encoder_crops_per_s_fp32": head["crops_per_s_fp32"],
            "encoder_speedup_vs_fp32": head["speedup_vs_fp32"],
            "encoder_min_cosine": min(v["min_cosine"] for v in by_batch.values()),
            "encoder_by_batch": by_batch}


_FRESH_PROCESS_ENCODE = """
import json, statistics, sys, time
import numpy as np
import torch
from calc_core import CalcEncoder, WeightsError, retain_freed_memory
retained = retain_freed_memory() if sys.argv[1] == "retain" else False
torch.set_num_threads(int(sys.argv[4]))
try:
    enc = CalcEncoder.pretrained(precision="auto")
except WeightsError:
    enc = CalcEncoder.untrained(0, precision="auto")
batch = np.random.default_rng(0).integers(0, 256, (int(sys.argv[2]), 120, 160), dtype=np.uint8)
times = []
for k in range(int(sys.argv[3]) + 2):
    t = time.perf_counter()
    enc.encode_prepared(batch)
    times.append((time.perf_counter() - t) * 1000)
print(json.dumps({"retained": retained, "ms": statistics.median(times[2:])}))
"""


def bench_fresh_process_malloc(batch: int = IMAGE_BATCH, repeats: int = 9, rounds: int = 2) -> dict:
    """Encoder ms per batch in fresh processes, with calc_core.retain_freed_memory and without.

    In a fresh process glibc's adaptive malloc thresholds are still low, so freed activations go
    back to the kernel and are faulted in again on the next pass (a long-running process that has
    freed big blocks before has usually raised them itself). Same torch thread count as this
    process. Processes alternate, ``rounds`` of each; medians of their medians.
    """
    ms: dict[str, list[float]] = {"retain": [], "default": []}
    for _ in range(rounds):
        for mode in ms:
            argv = [sys.executable, "-c", _FRESH_PROCESS_ENCODE, mode, str(batch), str(repeats),
                    str(torch.get_num_threads())]
            out = subprocess.run(argv, capture_output=True, text=True, check=True, cwd=REPO_ROOT)
            ms[mode].append(json.loads(out.stdout.strip().splitlines()[-1])["ms"])
    retained, default = statistics.median(ms["retain"]), statistics.median(ms["default"])
    return {"fresh_process_encode_ms_retained": retained, "fresh_process_encode_ms_default": default,
            "fresh_process_retain_speedup": default / retained, "fresh_process_batch": batch}
