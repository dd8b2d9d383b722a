"""Speed, memory and accuracy-cost benchmark of the recogniser, on this machine, in one table.

    python -m eval.bench [--quick] [--json FILE] [--threads N]

Every number is measured next to its baseline in the same process, so a busy machine slows both
alike and the ratios stay meaningful:

1. encoder throughput (crops/s) of the deployed ``CalcEncoder`` (precision "auto": bf16 autocast,
   channels_last and the convolution LRN where the CPU has native bf16) against the plain fp32
   port (``CalcEncoder3(fast_lrn=False)``, NCHW, same weights) on the same batch of real crops
   cut at BING boxes of gardens_point_mini, plus the lowest cosine between the two descriptors;
2. ``PlaceRecognizer.describe`` of a 640x480 real image (50 landmarks), total and per stage;
3. query time against databases of 100 / 1k / 10k / 30k images, exhaustive and two-stage
   (holistic shortlist of 100, then landmark re-ranking), the databases made of real
   descriptions replicated with small perturbations; at 1k images, where the exhaustive time
   goes (scoring from float16 storage, from a float32 copy, the similarity product alone);
4. recall@1 lost by the two-stage query on three sets, each hiding its true matches among the
   same 1,000 distinct real photos (described at the set's own resolution): gardens_point_mini
   day queries against their night images (real day->night change, but only 10 queries), and
   the model card's held-back synthetic check (200 photos never trained on, each queried by a
   homography-warped, tone-changed, noisy copy) at its own strength and at a strength beyond
   CALC's training augmentations, with 0.5-point steps; ``two_stage_recall_drop`` is the
   largest net drop, ``two_stage_recall_lost_points`` the most any set lost before its gains,
   both over the sets that can show a loss (a shortlist shorter than the database, and queries
   that exhaustive matching gets right), and None (``two_stage_recall_measured`` false) if none can;
5. bytes stored per image, peak RSS, and what float16 storage costs in score and recall@1;
6. the same for int8 storage (``matching.storage = "int8"``): query times beside float16 up to
   ``exhaustive_max`` images, bytes per image, recall@1 and score changes against float16 on
   every recall set;
7. describe and the exhaustive 1k query (float16 and int8) called in turn with the plain port
   encoding one image's crops: raw ms and each one's ratio to the port's time in the same rounds
   (``ratio_to_port``). Nothing is rescaled to another machine.

``--quick`` uses small sizes and few repeats (about a minute on a busy 2-core machine).
"""
from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import platform
import resource
import statistics
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import cv2
import numpy as np
import torch

from calc_core import CalcEncoder, WeightsError, l2_normalize, retain_freed_memory
from calc_core.data import load_gray, split_images
from calc_core.encoder import BUNDLED_WEIGHTS, cpu_has_fast_bf16
from calc_core.model import CalcEncoder3, paper_forward
from calc_core.preprocess import resize, to_gray, to_tensor_batch
from calc_core.synthetic import make_synthetic_set
from calc_core.train import TrainConfig
from eval.datasets import REPO_ROOT, gardens_point_mini, list_images
from eval.metrics import recall_at_k
from landmarks import ImageDescription, PlaceDatabase, PlaceRecognizer, RecognizerConfig
from landmarks.config import CropConfig, ProposalConfig
from landmarks.crops import crop_landmarks
from landmarks.images import InvalidImageError, load_image
from landmarks.score import BlockSimilarity, landmark_scores, pad_landmarks

SHARED = REPO_ROOT.parent / "shared"
DEFAULT_BING_DIR = SHARED / "models" / "bing"
DEFAULT_TRAIN_IMAGES = SHARED / "data" / "train_images"


@dataclass
class BenchParams:
    """Sizes and repeat counts; ``full()`` and ``quick()`` are the two presets."""

    encoder_batches: tuple[int, ...] = (256, 51)   # the first is the headline batch
    encoder_warmup: int = 2
    encoder_repeats: int = 5
    describe_warmup: int = 2
    describe_runs: int = 15
    n_pairs: int = 10                               # gardens_point_mini day/night pairs used
    n_train_images: int = 36                        # extra real images (variety of the databases)
    db_sizes: tuple[int, ...] = (100, 1_000, 10_000, 30_000)
    exhaustive_max: int = 10_000                    # exhaustive query timed up to this size
    shortlist: int = 100
    query_warmup: int = 1
    query_repeats: int = 5
    descriptor_noise: float = 0.01                  # per-element sd before ReLU + renormalising
    box_jitter: float = 0.03                        # sd of box-corner jitter, fraction of box side
    fresh_process_rounds: int = 2                   # encoder in fresh processes, malloc policy A/B (0: skip)
    shortlist_sweep: tuple[int, ...] = (300, 1_000)  # other shortlist sizes: largest-db query time
    # recall tests: every set's true matches hide among the same distinct real photos (a real map
    # holds distinct images; perturbed copies of a few photos would make each one a cluster)
    recall_distractors: int = 1_000
    recall_shortlist_sweep: tuple[int, ...] = (25, 300)  # other shortlist sizes: recall@1 on every set
    heldout_places: int = 200                       # the model card's held-back check photos
    # the synthetic sets: name, tone-change strength, pixel noise (calc_core.synthetic); CALC is
    # trained at strength 0.7 and noise 0.02, so the second set's changes go beyond its training
    synthetic_sets: tuple[tuple[str, float, float], ...] = (("heldout_synthetic", 1.0, 0.02),
                                                             ("heldout_strong", 1.6, 0.05))
    reference_rounds: int = 9                       # rounds interleaving the port with the absolute targets
    seed: int = 0

    @classmethod
    def full(cls) -> "BenchParams":
        return cls()

    @classmethod
    def quick(cls) -> "BenchParams":
        # batch 51 only: the plain fp32 port needs ~10 s per batch of 256 on a busy 2-core box
        # describe needs no warm-up there: 20+ images have been described before it is timed
        return cls(encoder_batches=(51,), encoder_warmup=1, encoder_repeats=4, describe_warmup=0,
                   describe_runs=3, n_train_images=4, db_sizes=(100, 1_000), exhaustive_max=1_000,
                   query_repeats=3, fresh_process_rounds=1, shortlist_sweep=(200,), recall_distractors=100,
                   recall_shortlist_sweep=(25,), heldout_places=20, reference_rounds=3)


# ----------------------------------------------------------------------------------------------
# set-up


def machine_info(encoder: CalcEncoder) -> dict:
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
    """The bundled encoder, else the untrained seed-0 one (said in the table)."""
    try:
        enc = CalcEncoder.pretrained(precision="auto")
        return enc, f"bundled ({enc.weights_hash})"
    except WeightsError:
        return CalcEncoder.untrained(0, precision="auto"), \
            f"untrained(0): bundled weights missing ({BUNDLED_WEIGHTS.name})"


def proposal_config(bing_dir: str | Path | None = None) -> ProposalConfig:
    """BING from ``bing_dir``, else $LANDMARKS_BING_DIR, else ../shared/models/bing where it exists."""
    if bing_dir is not None:
        return ProposalConfig(bing_dir=str(bing_dir), allow_download=False)
    if not os.environ.get("LANDMARKS_BING_DIR") and DEFAULT_BING_DIR.is_dir():
        return ProposalConfig(bing_dir=str(DEFAULT_BING_DIR), allow_download=False)
    return ProposalConfig(allow_download=False)


def make_recognizer(encoder: CalcEncoder, bing_dir: str | Path | None = None) -> PlaceRecognizer:
    # uncentred landmarks: the bench compares float16 with int8 storage, whose codes are unsigned
    return PlaceRecognizer(RecognizerConfig(proposals=proposal_config(bing_dir), crops=CropConfig(centre=False)),
                           encoder=encoder)


def train_image_sample(n: int, root: Path = DEFAULT_TRAIN_IMAGES) -> list[Path]:
    """n images spread evenly over the sub-folders of the training set (deterministic)."""
    if n <= 0 or not root.is_dir():
        return []
    groups = [list_images(d) for d in sorted(p for p in root.iterdir() if p.is_dir())] or [list_images(root)]
    groups = [g for g in groups if g]
    out: list[Path] = []
    for k in range(n):
        g = groups[k % len(groups)]
        r = k // len(groups)
        per_group = -(-n // len(groups))
        out.append(g[(r * len(g)) // per_group])
    return out


@contextlib.contextmanager
def shortlist_of(db: PlaceDatabase, value: int):
    """Query ``db`` with matching.shortlist = value (0 = exhaustive), restored afterwards."""
    cfg = db.recognizer.config.matching
    old = cfg.shortlist
    cfg.shortlist = value
    try:
        yield
    finally:
        cfg.shortlist = old


def _interleaved_median_ms(fns: Sequence[Callable[[], object]], warmup: int, repeats: int
                           ) -> list[tuple[float, object]]:
    """Per function: the median wall-clock ms of ``repeats`` calls after ``warmup`` calls, and
    its last result. The functions are called in turn, round after round, so a machine that
    speeds up or slows down during the measurement affects them alike."""
    for _ in range(warmup):
        for fn in fns:
            fn()
    times: list[list[float]] = [[] for _ in fns]
    outs: list[object] = [None] * len(fns)
    for _ in range(max(repeats, 1)):
        for k, fn in enumerate(fns):
            t = time.perf_counter()
            outs[k] = fn()
            times[k].append((time.perf_counter() - t) * 1000)
    return [(statistics.median(t), o) for t, o in zip(times, outs)]


def _median_ms(fn: Callable[[], object], warmup: int, repeats: int) -> tuple[float, object]:
    """_interleaved_median_ms of one function."""
    return _interleaved_median_ms([fn], warmup, repeats)[0]


def cycled(items: Sequence, fn: Callable[[object], object]) -> Callable[[], object]:
    """A no-argument call of ``fn`` on the next of ``items``, round and round (timed queries vary)."""
    it = itertools.cycle(items)
    return lambda: fn(next(it))


# ----------------------------------------------------------------------------------------------
# 1. encoder throughput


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
        gray = to_gray(image)
        if recognizer.equalize:
            gray = cv2.equalizeHist(gray)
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

    Batch 51 (50 landmarks + the whole image) is one image's batch as describe() runs it; other
    sizes take crops in order across images.
    """
    plain = plain_fp32_twin(encoder)
    pool = np.concatenate(per_image_batches, axis=0)
    by_batch = {}
    for bs in batches:
        one_image = [b for b in per_image_batches if len(b) == bs]
        batch = one_image[0] if one_image else pool[np.arange(bs) % len(pool)]
        (opt_ms, opt_desc), (plain_ms, plain_desc) = _interleaved_median_ms(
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


def bench_fresh_process_malloc(batch: int = 51, repeats: int = 9, rounds: int = 2) -> dict:
    """Encoder ms per batch in fresh processes, with calc_core.retain_freed_memory and without.

    In a fresh process glibc's adaptive malloc thresholds are still low, so freed activations go
    back to the kernel and are faulted in again on the next pass (a long-running process that has
    freed big blocks before has usually raised them itself). Same torch thread count as this
    process. Processes alternate, ``rounds`` of each; medians of their medians.
    """
    import subprocess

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


# ----------------------------------------------------------------------------------------------
# 2. per-image description


def bench_describe(recognizer: PlaceRecognizer, image: np.ndarray, warmup: int, runs: int) -> dict:
    for _ in range(warmup):
        recognizer.describe(image)
    timings = [recognizer.describe(image).timings_ms for _ in range(max(runs, 1))]
    stages = [k for k in timings[0] if k != "total"]
    return {"describe_ms_median": statistics.median(t["total"] for t in timings),
            "describe_ms_by_stage": {k: statistics.median(t[k] for t in timings) for k in stages},
            "describe_image_size": [int(image.shape[1]), int(image.shape[0])],
            "describe_n_landmarks": recognizer.config.proposals.n_landmarks, "describe_runs": len(timings)}


# ----------------------------------------------------------------------------------------------
# databases of perturbed real descriptions


class PerturbedStream:
    """Endless perturbed copies of real descriptions, taking the bases in turn.

    Descriptors get Gaussian noise, are clipped at 0 (CALC outputs are ReLU outputs) and
    renormalised; boxes get their corners jittered and stay inside the image. The noise comes
    from a fixed bank of rows drawn per landmark at random, so every copy differs cheaply.
    """

    def __init__(self, bases: Sequence[ImageDescription], rng: np.random.Generator, noise: float = 0.01,
                 jitter: float = 0.03, bank_rows: int = 8192):
        if not bases:
            raise ValueError("PerturbedStream needs at least one base description")
        self.bases = list(bases)
        self.rng = rng
        self.jitter = jitter
        dim = self.bases[0].holistic.shape[-1]
        self.bank = rng.standard_normal((bank_rows, dim), dtype=np.float32) * np.float32(noise)
        self.count = 0

    def _noisy(self, x: np.ndarray) -> np.ndarray:
        rows = self.rng.integers(0, len(self.bank), size=x.shape[:-1])
        return l2_normalize(np.maximum(x + self.bank[rows], 0))

    def next(self) -> ImageDescription:
        base = self.bases[self.count % len(self.bases)]
        self.count += 1
        w, h = base.image_size
        b = base.boxes.astype(np.float32)
        side = np.tile(b[:, 2:] - b[:, :2], 2)
        b = b + self.rng.standard_normal(b.shape, dtype=np.float32) * np.float32(self.jitter) * side
        b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, w)
        b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, h)
        b[:, :2] = np.minimum(b[:, :2], np.float32([w - 1, h - 1]))
        b[:, 2:] = np.maximum(b[:, 2:], b[:, :2] + 1)
        return ImageDescription(boxes=b, landmarks=self._noisy(base.landmarks), holistic=self._noisy(base.holistic),
                                image_size=(w, h))

    def fill(self, db: PlaceDatabase | Sequence[PlaceDatabase], n: int, prefix: str = "d") -> None:
        """Add perturbed copies to ``db`` (or to each of several, the same copies) until it holds ``n`` images."""
        dbs = [db] if isinstance(db, PlaceDatabase) else list(db)
        while len(dbs[0]) < n:
            key, desc = f"{prefix}{self.count}", self.next()
            for d in dbs:
                d.add(key, desc)


# ----------------------------------------------------------------------------------------------
# 3. query time at scale


def time_queries(db: PlaceDatabase, queries: Sequence[ImageDescription], shortlist: int,
                 warmup: int, repeats: int) -> float:
    """Median ms of db.query(q, k=5) over ``repeats`` real queries (cycled), after a warm-up."""
    with shortlist_of(db, shortlist):
        ms, _ = _median_ms(cycled(queries, lambda q: db.query(q, k=5)), warmup, repeats)
    return ms


def bench_verification(db: PlaceDatabase, queries: Sequence[ImageDescription], shortlist: int,
                       warmup: int, repeats: int) -> dict:
    """Two-stage query time with spatial verification off and on (interleaved, same queries), and
    the difference per verified pair (every shortlisted image is verified)."""
    cfg = db.recognizer.config.verification
    saved = cfg.enabled

    def query_with(enabled: bool) -> Callable[[], object]:
        def one(q):
            cfg.enabled = enabled
            return db.query(q, k=5)
        return cycled(queries, one)

    try:
        with shortlist_of(db, shortlist):
            (off, _), (on, _) = _interleaved_median_ms([query_with(False), query_with(True)], warmup, repeats)
    finally:
        cfg.enabled = saved
    pairs = min(shortlist, len(db)) if shortlist else len(db)
    return {"verify_query_ms_off": off, "verify_query_ms_on": on, "verify_pairs_per_query": pairs,
            "verify_ms_per_pair": (on - off) / max(pairs, 1)}


def bench_queries(recognizer: PlaceRecognizer, bases: Sequence[ImageDescription],
                  queries: Sequence[ImageDescription], p: BenchParams,
                  at_1k: Callable[[PlaceDatabase, PlaceDatabase], dict] | None = None) -> tuple[dict, PlaceDatabase]:
    """One database grown to each size in turn (the largest built once); both query modes timed.

    An int8-storage twin holding the same images is timed beside it up to ``exhaustive_max``.
    ``at_1k(db, db8)``, when given, runs on the two while they hold 1,000 images (if 1,000 is
    an exhaustive size), and what it returns joins the results.
    """
    db = PlaceDatabase(recognizer, storage="float16")
    db8 = PlaceDatabase(recognizer, storage="int8")
    stream = PerturbedStream(bases, np.random.default_rng(p.seed + 1), p.descriptor_noise, p.box_jitter)
    exhaustive, two_stage, exhaustive8, two_stage8, build_s, stages, extra = {}, {}, {}, {}, 0.0, {}, {}
    # where the exhaustive query's time goes, at the largest exhaustive size up to 1k (the target's)
    stage_size = max((n for n in p.db_sizes if n <= min(1_000, p.exhaustive_max)), default=None)
    for n in sorted(p.db_sizes):
        t = time.perf_counter()
        stream.fill([db, db8] if n <= p.exhaustive_max else db, n)
        build_s += time.perf_counter() - t
        if n <= p.exhaustive_max:
            exhaustive[n] = time_queries(db, queries, 0, p.query_warmup, p.query_repeats)
            exhaustive8[n] = time_queries(db8, queries, 0, p.query_warmup, p.query_repeats)
            two_stage8[n] = time_queries(db8, queries, p.shortlist, p.query_warmup, p.query_repeats)
        if n == stage_size:
            stages = bench_scoring_stages(db, queries, p.query_warmup, p.query_repeats)
            stages.update(bench_verification(db, queries, p.shortlist, p.query_warmup, p.query_repeats))
        if n == 1_000 and n <= p.exhaustive_max and at_1k is not None:
            extra = at_1k(db, db8)
        two_stage[n] = time_queries(db, queries, p.shortlist, p.query_warmup, p.query_repeats)
    # the shortlist size trades time for recall: other sizes timed on the largest database
    largest = max(p.db_sizes)
    sweep_ms = {k: time_queries(db, queries, k, p.query_warmup, p.query_repeats)
                for k in p.shortlist_sweep if k < largest}
    headline = {n: (exhaustive[n] if n <= 1_000 and n in exhaustive else two_stage[n]) for n in two_stage}
    bytes8 = storage_bytes_per_image(db8)
    return {"query_ms": headline, "query_ms_exhaustive": exhaustive, "query_ms_two_stage": two_stage,
            "query_ms_exhaustive_int8": exhaustive8, "query_ms_two_stage_int8": two_stage8,
            "bytes_per_image_int8": bytes8["bytes_per_image"], "query_ms_largest_by_shortlist": sweep_ms,
            "query_shortlist": p.shortlist, "query_db_build_s": build_s, **stages, **extra}, db


def bench_scoring_stages(db: PlaceDatabase, queries: Sequence[ImageDescription], warmup: int, repeats: int,
                         chunk: int = 64) -> dict:
    """Where an exhaustive query's landmark scoring spends its time, on ``db``'s own float16
    arrays, timed apart from the query rows: three passes called in turn, round after round, on
    the same query each round (cycled): landmark_scores as the database runs it (float16 blocks
    widened to float32), the same from a float32 copy of the store (no widening), and the
    float32 similarity product alone over the same blocks (no reductions). The two scoring
    passes must agree (same numbers, only the widening differs)."""
    snap = db._snapshot()
    cfg = db.recognizer.config.matching
    lm32 = snap.landmarks.astype(np.float32)

    def scores(lm: np.ndarray) -> Callable[[], object]:
        return cycled(queries, lambda q: landmark_scores(q.landmarks, q.box_sizes, lm, snap.sizes, snap.counts, cfg,
                                                         chunk)[0])

    def product(query: ImageDescription) -> None:
        # the blocks landmark_scores computes from the float32 copy, without its reductions
        similarity = BlockSimilarity(query.landmarks, lm32, chunk)
        with torch.inference_mode():
            for start in range(0, similarity.B, chunk):
                similarity(start, min(start + chunk, similarity.B))

    (ms16, s16), (ms32, s32), (ms_prod, _) = _interleaved_median_ms(
        [scores(snap.landmarks), scores(lm32), cycled(queries, product)], warmup, repeats)
    return {"scoring_stages_db_size": snap.n, "scoring_ms_float16": ms16, "scoring_ms_float32_copy": ms32,
            "scoring_ms_product_only": ms_prod, "scoring_float16_vs_float32_copy_max_abs_diff": float(np.abs(s16 - s32).max())}


# ----------------------------------------------------------------------------------------------
# 7. the absolute targets at the speed they assume

# The issue's absolute targets (1,000 crops/s, describe <= 100 ms, 1k query <= 30 ms) assume a
# machine on which the plain fp32 port encodes about this many crops/s; this shared machine's
# speed drifts by 2x between phases of one run.


def bench_at_reference_speed(port: Callable[[], object], port_crops: int, timed: dict[str, Callable[[], object]],
                             warmup: int, repeats: int) -> dict:
    """Each function of ``timed`` and the plain fp32 port encoding ``port_crops`` crops, called
    in turn round after round (the port first), so that each figure has the port's speed of the
    same minutes beside it: raw medians (``reference_ms``) and their ratios to the port's median
    (``ratio_to_port``), which drift less than raw times on a shared machine."""
    names = list(timed)
    results = _interleaved_median_ms([port, *(timed[k] for k in names)], warmup, repeats)
    port_ms = results[0][0]
    port_cps = port_crops / port_ms * 1000
    ms = {k: results[i + 1][0] for i, k in enumerate(names)}
    return {"reference_port_crops_per_s": port_cps, "reference_port_crops": port_crops, "reference_rounds": repeats,
            "reference_ms": ms,
            "reference_port_ms": port_ms, "ratio_to_port": {k: v / port_ms for k, v in ms.items()}}


def reference_speed_section(recognizer: PlaceRecognizer, image: np.ndarray, port_batch: np.ndarray,
                            db: PlaceDatabase, db8: PlaceDatabase, queries: Sequence[ImageDescription],
                            warmup: int, rounds: int, log: Callable[[str], None] = lambda s: None) -> dict:
    """bench_at_reference_speed for describe(``image``) and the exhaustive query against ``db``
    (float16) and ``db8`` (int8; bench_queries passes its own two at 1,000 images), beside the
    plain port encoding ``port_batch`` (one image's crops). Empty with 0 ``rounds``."""
    if not rounds:
        return {}
    log("describe and the 1k query beside the plain port ...")
    plain = plain_fp32_twin(recognizer.encoder)
    timed = {"describe": lambda: recognizer.describe(image),
             "query_1k_exhaustive_float16": cycled(queries, lambda q: db.query(q, k=5)),
             "query_1k_exhaustive_int8": cycled(queries, lambda q: db8.query(q, k=5))}
    with shortlist_of(db, 0), shortlist_of(db8, 0):
        return bench_at_reference_speed(lambda: plain_encode(plain, port_batch), len(port_batch), timed,
                                        warmup, rounds)


# ----------------------------------------------------------------------------------------------
# 4. recall lost by the two-stage query


def database_scores(db: PlaceDatabase, queries: Sequence[ImageDescription], shortlist: int,
                 method: str | None = None) -> np.ndarray:
    """(Q, B) scores of every query against ``db`` with matching.shortlist = ``shortlist``."""
    with shortlist_of(db, shortlist):
        return np.stack([db.scores(q, method)[0] for q in queries])


def top1_hits(scores: np.ndarray) -> np.ndarray:
    """Per query: is its true match (the database's i-th image for query i) ranked first?"""
    gt = np.eye(*scores.shape, dtype=bool)
    return np.array([recall_at_k(s[None], g[None], 1) == 1.0 for s, g in zip(scores, gt)])


def bench_two_stage_recall(recognizer: PlaceRecognizer, database: Sequence[ImageDescription],
                           queries: Sequence[ImageDescription], distractors: Iterable[ImageDescription],
                           shortlist: int, sweep: Sequence[int] = ()) -> dict:
    """Query i's true match is database[i], hidden among ``distractors``; two-stage (holistic
    shortlist of ``shortlist``, and of each size in ``sweep``) against exhaustive recall@1, for
    float16 storage, plus what int8 storage changes against float16 on the same images."""
    db = PlaceDatabase(recognizer, storage="float16")
    db8 = PlaceDatabase(recognizer, storage="int8")
    keyed = itertools.chain(((f"true{i}", d) for i, d in enumerate(database)),
                            ((f"d{i}", d) for i, d in enumerate(distractors)))
    for key, d in keyed:
        db.add(key, d)
        db8.add(key, d)
    s16, s8 = database_scores(db, queries, 0), database_scores(db8, queries, 0)     # exhaustive
    exh, two = top1_hits(s16), top1_hits(database_scores(db, queries, shortlist))
    r_exh, r_two, r_exh8 = exh.mean(), two.mean(), top1_hits(s8).mean()
    # how often the true match survives the holistic shortlist at all (the two-stage ceiling)
    hol = database_scores(db, queries, 0, method="holistic")
    gt = np.eye(*hol.shape, dtype=bool)
    by_shortlist = {k: {"recall_at_1": top1_hits(database_scores(db, queries, k)).mean(),
                        "shortlist_hit_rate": recall_at_k(hol, gt, k)}
                    for k in sweep if k < len(db)}
    return {"recall_at_1_exhaustive": r_exh, "recall_at_1_two_stage": r_two, "shortlist": shortlist,
            "shortlist_hit_rate": recall_at_k(hol, gt, shortlist), "two_stage_by_shortlist": by_shortlist,
            "two_stage_recall_drop": (r_exh - r_two) * 100, "recall_db_size": len(db),
            # paired: queries exhaustive gets right and two-stage wrong, and the other way round
            "two_stage_lost": int((exh & ~two).sum()), "two_stage_gained": int((two & ~exh).sum()),
            "two_stage_lost_points": float((exh & ~two).mean() * 100),
            # what two-stage can lose is only what exhaustive gets right, and a shortlist as long as
            # the database is exhaustive: a set measures the loss only with hits and a real shortlist
            "exhaustive_hits": int(exh.sum()), "two_stage_measured": bool(0 < shortlist < len(db) and exh.any()),
            "recall_n_queries": len(queries), "recall_at_1_holistic": recall_at_k(hol, gt, 1),
            # int8 storage: its exhaustive recall, and how far its scores move from float16 storage
            "recall_at_1_exhaustive_int8": r_exh8, "int8_recall_at_1_drop": (r_exh - r_exh8) * 100,
            "int8_max_abs_score_diff": float(np.abs(s16 - s8).max()),
            "int8_median_abs_score_diff": float(np.median(np.abs(s16 - s8))),
            "int8_scores_changed_fraction": float((np.abs(s16 - s8) > 1e-3).mean()),
            "int8_top1_agreement": float((s16.argmax(1) == s8.argmax(1)).mean())}


def heldout_paths(root: Path, n_places: int, n_distractors: int) -> tuple[list[Path], list[Path]]:
    """The model card's synthetic check photos and distinct distractor photos.

    Places: the first ``n_places`` photos of calc_core's held-back split (never trained on).
    Distractors: ``n_distractors`` photos spread evenly over the training split (other scenes;
    none of them is a place).
    """
    train, held = split_images(root, TrainConfig().held_out_fraction)
    if n_distractors > len(train):
        raise ValueError(f"{root}: {n_distractors} distractors asked for, {len(train)} training photos there")
    return held[:n_places], [train[(i * len(train)) // n_distractors] for i in range(n_distractors)]


def load_resized(paths: Sequence[Path], longer_side: int) -> list[np.ndarray]:
    """Colour images scaled so their longer side is ``longer_side`` (unreadable files left out)."""
    out = []
    for path in paths:
        try:
            image = load_image(path)
        except InvalidImageError:
            continue
        h, w = image.shape[:2]
        f = longer_side / max(h, w)
        size = (max(1, round(w * f)), max(1, round(h * f)))
        out.append(cv2.resize(image, size, interpolation=cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR))
    return out


def recall_sets(recognizer: PlaceRecognizer, night: Sequence[ImageDescription], day: Sequence[ImageDescription],
                p: BenchParams, train_root: Path, log: Callable[[str], None] = lambda s: None) -> dict:
    """Two-stage vs exhaustive recall@1 on every set, by name; each set's true matches hide among
    the same ``p.recall_distractors`` distinct real photos of the training split, described as
    the set's own database images are (the shape term compares box sizes in pixels, so a map's
    images must share a resolution).

    ``gardens_point_mini``: the day queries against their night images (real day->night change,
    but 10 queries: one query is 10 points); its distractors in colour, scaled to the night
    images' longer side.
    ``p.synthetic_sets``: the model card's check, a held-back photo per place queried by its
    homography-warped, tone-changed, noisy copy (calc_core.synthetic, fixed seed), at each set's
    strength: 200 queries (0.5-point steps), but synthetic changes only; everything gray and at
    most 320 px, as calc_core loads it.
    Without the training photos the mini set is scored against its night images alone and the
    synthetic sets are skipped, each with a log line.
    """
    names = ["gardens_point_mini"] + [name for name, _, _ in p.synthetic_sets]
    if len(set(names)) != len(names):
        raise ValueError(f"recall set names must be unique (and not 'gardens_point_mini'): {names}")
    try:
        place_paths, other_paths = heldout_paths(train_root, p.heldout_places, p.recall_distractors)
        missing = None
    except (FileNotFoundError, ValueError) as exc:
        place_paths, other_paths, missing = [], [], str(exc)
    mini_side = max((max(d.image_size) for d in night), default=0)
    mini_pool = load_resized(other_paths, mini_side) if mini_side else []
    if p.recall_distractors and not mini_pool:
        log(f"gardens_point_mini recall set without distractors: {missing or f'no readable photos in {train_root}'}")
    log(f"describing {len(mini_pool)} distractor photos at {mini_side} px for gardens_point_mini ...")
    out = {"gardens_point_mini": bench_two_stage_recall(recognizer, night, day, [recognizer.describe(x) for x in mini_pool],
                                                        p.shortlist, p.recall_shortlist_sweep)}
    if not p.synthetic_sets:
        return out
    places = load_gray(place_paths, TrainConfig().max_side)
    if not places:
        why = missing or ("heldout_places = 0" if not p.heldout_places else f"no readable held-back photos in {train_root}")
        log(f"synthetic recall sets skipped: {why}")
        return out
    log(f"describing {len(other_paths)} distractor and {len(places)} held-back photos for the synthetic sets ...")
    others = [recognizer.describe(x) for x in load_gray(other_paths, TrainConfig().max_side)]
    originals = [recognizer.describe(x) for x in places]
    for name, strength, noise in p.synthetic_sets:
        log(f"[{name}] describing {len(places)} queries ...")
        check = make_synthetic_set(places, photometric=strength, noise_sigma=noise)
        out[name] = bench_two_stage_recall(recognizer, originals, [recognizer.describe(x) for x in check.queries],
                                           others, p.shortlist, p.recall_shortlist_sweep)
        out[name].update(tone_strength=strength, noise_sigma=noise)
    return out


def recall_headline(sets: dict) -> dict:
    """The two-stage recall headline over the sets that can show a loss (a real shortlist, and
    queries exhaustive matching gets right): the worst set's net drop (none of the sets is the
    real traversal the target is about) and the most any of them lost before its gains (a net
    drop can hide losses behind gains). None, and ``two_stage_recall_measured`` False, when no
    set can show a loss: a 0.0 there would read as a pass."""
    drops = {k: v["two_stage_recall_drop"] for k, v in sets.items()}
    measured = [k for k, v in sets.items() if v["two_stage_measured"]]
    worst = max(measured, key=drops.get) if measured else None
    return {"two_stage_recall_drop_by_set": drops, "two_stage_recall_measured": bool(measured),
            "recall_headline_set": worst, "two_stage_recall_drop": drops[worst] if measured else None,
            "two_stage_recall_lost_points": max(sets[k]["two_stage_lost_points"] for k in measured) if measured else None}


# ----------------------------------------------------------------------------------------------
# 5. memory and the cost of float16 storage


def storage_bytes_per_image(db: PlaceDatabase) -> dict:
    """Bytes per stored image from the database's own arrays (filled rows, and as allocated)."""
    snap = db._snapshot()
    n = max(snap.n, 1)
    parts = {name: getattr(snap, name).nbytes / n for name in db._arrays}   # every array of its storage
    allocated = sum(db._arrays[name].nbytes for name in parts) / n
    return {"bytes_per_image": sum(parts.values()), "bytes_per_image_by_array": parts,
            "bytes_per_image_allocated": allocated, "bytes_db_images": snap.n,
            "bytes_db_padding": int(snap.landmarks.shape[1])}


def padded(descs: Sequence[ImageDescription], dtype) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B, P, D) descriptors, (B, P, 2) box sizes and (B,) counts, as the database stores them."""
    return pad_landmarks([d.landmarks for d in descs], [d.box_sizes for d in descs], dtype)


def bench_float16(recognizer: PlaceRecognizer, database: Sequence[ImageDescription],
                  queries: Sequence[ImageDescription]) -> dict:
    """Landmark scores with float16 storage (what the database keeps) vs float32 storage.

    The float16 path is landmark_scores as the database calls it (float16 storage widened to
    float32 block by block); scoring the float16-rounded descriptors given as float32 as well
    separates storage rounding from compute.
    """
    cfg = recognizer.config.matching
    lm32, wh, counts = padded(database, np.float32)
    lm16 = lm32.astype(np.float16)

    def score_all(lm: np.ndarray) -> np.ndarray:
        return np.stack([landmark_scores(q.landmarks, q.box_sizes, lm, wh, counts, cfg)[0] for q in queries])

    s32, s16, s16_in32 = score_all(lm32), score_all(lm16), score_all(lm16.astype(np.float32))
    gt = np.eye(len(queries), len(database), dtype=bool)
    r32, r16 = recall_at_k(s32, gt, 1), recall_at_k(s16, gt, 1)
    diff = np.abs(s32 - s16)
    return {"fp16_max_abs_score_diff": float(diff.max()),
            "fp16_scores_changed_fraction": float((diff > 1e-4).mean()),
            "fp16_storage_only_max_abs_score_diff": float(np.abs(s32 - s16_in32).max()),
            "fp16_storage_only_scores_changed_fraction": float((np.abs(s32 - s16_in32) > 1e-4).mean()),
            "fp16_score_range": [float(s32.min()), float(s32.max())],
            "recall_at_1_fp32_storage": r32, "recall_at_1_fp16_storage": r16,
            "recall_at_1_fp16_storage_fp32_compute": recall_at_k(s16_in32, gt, 1),
            "fp16_recall_at_1_diff": (r32 - r16) * 100, "fp16_n_pairs": len(queries)}


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


# ----------------------------------------------------------------------------------------------
# the whole run


def run(p: BenchParams, mini_root: str | Path | None = None, train_root: Path = DEFAULT_TRAIN_IMAGES,
        bing_dir: str | Path | None = None, log: Callable[[str], None] = lambda s: None) -> dict:
    """Every measurement of the table as one dict (the keys ``--json`` writes)."""
    t_start = time.perf_counter()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    cpu_start = ru.ru_utime + ru.ru_stime
    _log = log
    log = lambda s: _log(f"[{time.perf_counter() - t_start:6.1f} s] {s}")  # noqa: E731
    encoder, weights = load_encoder()
    recognizer = make_recognizer(encoder, bing_dir)
    res: dict = {"params": asdict(p), "weights": weights, "machine": machine_info(encoder)}

    ds = gardens_point_mini(mini_root)
    night_paths, day_paths = ds.database[:p.n_pairs], ds.queries[:p.n_pairs]
    log(f"describing {2 * len(day_paths)} gardens_point_mini images ...")
    night_img = [load_image(x) for x in night_paths]
    day_img = [load_image(x) for x in day_paths]
    night = [recognizer.describe(x) for x in night_img]
    day = [recognizer.describe(x) for x in day_img]
    train_paths = train_image_sample(p.n_train_images, train_root)
    log(f"describing {len(train_paths)} training images ...")
    train = [recognizer.describe(x) for x in train_paths]

    log("encoder throughput ...")
    batches = real_crops(recognizer, night_img + day_img, night + day)
    res.update(bench_encoder(encoder, batches, p.encoder_batches, p.encoder_warmup, p.encoder_repeats))
    res["encoder_crops_available"] = int(sum(len(b) for b in batches))

    if p.fresh_process_rounds:
        log("encoder in fresh processes, freed memory retained or not ...")
        res.update(bench_fresh_process_malloc(repeats=p.encoder_repeats + 4, rounds=p.fresh_process_rounds))

    log("describe 640x480 ...")
    img640 = cv2.resize(day_img[0], (640, 480), interpolation=cv2.INTER_AREA)
    res.update(bench_describe(recognizer, img640, p.describe_warmup, p.describe_runs))

    port_batch = next((b for b in batches if len(b) == 51), batches[0])

    def beside_the_port(db: PlaceDatabase, db8: PlaceDatabase) -> dict:
        return reference_speed_section(recognizer, img640, port_batch, db, db8, day, p.query_warmup,
                                       p.reference_rounds, log)

    log(f"query time at {', '.join(map(str, p.db_sizes))} images ...")
    q_res, big_db = bench_queries(recognizer, night + day + train, day, p, at_1k=beside_the_port)
    res.update(q_res)
    res.update(storage_bytes_per_image(big_db))
    del big_db

    log("two-stage recall ...")
    res["recall_sets"] = sets = recall_sets(recognizer, night, day, p, train_root, log)
    res.update(recall_headline(sets))
    res.update(bench_float16(recognizer, night, day))
    log("done")
    res["peak_rss_mb"] = peak_rss_mb()
    res["n_base_descriptions"] = len(night) + len(day) + len(train)
    res["runtime_s"] = time.perf_counter() - t_start
    ru = resource.getrusage(resource.RUSAGE_SELF)
    res["cpu_s"] = ru.ru_utime + ru.ru_stime - cpu_start
    # below ~1 per thread means other processes held the cores: wall-clock times are inflated
    res["cpu_per_wall"] = res["cpu_s"] / res["runtime_s"]
    return res


# ----------------------------------------------------------------------------------------------
# output


def _fmt_size(n: int) -> str:
    return f"{n // 1000}k" if n >= 1000 and n % 1000 == 0 else str(n)


def format_table(r: dict) -> str:
    m = r["machine"]
    rows: list[tuple[str, str, str]] = []

    def row(what: str, value: str, note: str = ""):
        rows.append((what, value, note))

    for bs, e in r["encoder_by_batch"].items():
        row(f"encoder, batch {bs}: optimised ({r['machine']['precision']})", f"{e['crops_per_s']:.1f} crops/s",
            f"plain fp32 NCHW port {e['crops_per_s_fp32']:.1f} crops/s -> x{e['speedup_vs_fp32']:.2f}")
    row("encoder: min cosine optimised vs fp32", f"{r['encoder_min_cosine']:.5f}", "target >= 0.99")
    if "fresh_process_encode_ms_retained" in r:
        b = r["fresh_process_batch"]
        row(f"encoder, fresh process, batch {b}: freed memory retained",
            f"{b / r['fresh_process_encode_ms_retained'] * 1000:.1f} crops/s",
            f"glibc default {b / r['fresh_process_encode_ms_default'] * 1000:.1f} crops/s -> "
            f"x{r['fresh_process_retain_speedup']:.2f} (calc_core.retain_freed_memory, which the CLI calls)")
    w, h = r["describe_image_size"]
    row(f"describe {w}x{h}, {r['describe_n_landmarks']} landmarks: total", f"{r['describe_ms_median']:.1f} ms",
        f"median of {r['describe_runs']}")
    for k, v in r["describe_ms_by_stage"].items():
        row(f"  stage {k}", f"{v:.1f} ms", "median per stage")
    sl = r["query_shortlist"]
    for n in r["query_ms_two_stage"]:
        exh = r["query_ms_exhaustive"].get(n)
        head = "exhaustive" if n <= 1_000 and exh is not None else f"two-stage ({sl})"
        note = (f"exhaustive {exh:.1f} ms" if exh is not None else "exhaustive not timed") + \
            f", two-stage {r['query_ms_two_stage'][n]:.1f} ms" + \
            (" (shortlist >= size: also exhaustive)" if n <= sl else "")
        if n in r.get("query_ms_exhaustive_int8", {}):
            note += (f"; int8 storage: exhaustive {r['query_ms_exhaustive_int8'][n]:.1f} ms, "
                     f"two-stage {r['query_ms_two_stage_int8'][n]:.1f} ms")
        row(f"query, {_fmt_size(n)} images [{head}]", f"{r['query_ms'][n]:.1f} ms", note)
    if "scoring_ms_float16" in r:
        row(f"  exhaustive landmark scoring, {_fmt_size(r['scoring_stages_db_size'])} images, float16",
            f"{r['scoring_ms_float16']:.1f} ms",
            f"timed apart, interleaved with: the same from a float32 copy (no widening) "
            f"{r['scoring_ms_float32_copy']:.1f} ms (max |score diff| "
            f"{r['scoring_float16_vs_float32_copy_max_abs_diff']:.1e}); the float32 similarity product alone "
            f"{r['scoring_ms_product_only']:.1f} ms")
    if "ratio_to_port" in r:
        cps, rounds = r["reference_port_crops_per_s"], r["reference_rounds"]
        w, h = r["describe_image_size"]
        names = {"describe": f"describe {w}x{h}", "query_1k_exhaustive_float16": "query, 1k exhaustive, float16",
                 "query_1k_exhaustive_int8": "query, 1k exhaustive, int8"}
        for k, ratio in r["ratio_to_port"].items():
            row(f"beside the plain port: {names.get(k, k)}", f"{r['reference_ms'][k]:.1f} ms",
                f"x{ratio:.2f} the plain fp32 port's time for {r['reference_port_crops']} crops "
                f"({r['reference_port_ms']:.1f} ms, {cps:.0f} crops/s) in the same {rounds} rounds, in turn")
    if "verify_ms_per_pair" in r:
        row("spatial verification", f"{r['verify_ms_per_pair']:.3f} ms per pair",
            f"two-stage query {r['verify_query_ms_off']:.1f} ms off, {r['verify_query_ms_on']:.1f} ms on (interleaved), "
            f"{r['verify_pairs_per_query']} pairs verified per query; every other query time includes it")
    largest = max(r["query_ms_two_stage"])
    for name, rs in r["recall_sets"].items():
        what = (f"{rs['recall_n_queries']} day queries vs {rs['recall_db_size']} images (night"
                + (" + distinct photos)" if rs['recall_db_size'] > rs['recall_n_queries'] else " only)")
                if name == "gardens_point_mini" else
                f"{rs['recall_n_queries']} warped queries, tone change {rs['tone_strength']:g}, noise "
                f"{rs['noise_sigma']:g}, vs {rs['recall_db_size']} images (held-back originals + distinct photos)")
        row(f"[{name}] recall@1 exhaustive / two-stage ({rs['shortlist']})",
            f"{rs['recall_at_1_exhaustive'] * 100:.1f}% / {rs['recall_at_1_two_stage'] * 100:.1f}%",
            f"{what}; exhaustive finds {rs['exhaustive_hits']} of {rs['recall_n_queries']}"
            + ("" if rs["two_stage_measured"] else " (two-stage is exhaustive: shortlist 0 or >= size)"
               if rs["exhaustive_hits"] else " (nothing that two-stage could lose)")
            + f"; holistic alone {rs['recall_at_1_holistic'] * 100:.1f}%; true match in the holistic top "
            f"{rs['shortlist']}: {rs['shortlist_hit_rate'] * 100:.1f}%")
        row(f"[{name}] two-stage recall@1 drop", f"{rs['two_stage_recall_drop']:.1f} points",
            f"exhaustive minus two-stage, % points; {rs['two_stage_lost']} queries lost "
            f"({rs['two_stage_lost_points']:.1f} points), {rs['two_stage_gained']} gained"
            + (" (the headline: the largest drop)" if name == r["recall_headline_set"] else ""))
        for k, v in rs["two_stage_by_shortlist"].items():
            ms = r.get("query_ms_largest_by_shortlist", {}).get(k)
            row(f"  shortlist {k}: recall@1 two-stage", f"{v['recall_at_1'] * 100:.1f}%",
                f"true match in the holistic top {k}: {v['shortlist_hit_rate'] * 100:.1f}%"
                + (f"; query at {_fmt_size(largest)} images {ms:.1f} ms" if ms is not None else ""))
        row(f"[{name}] int8 vs float16 storage: recall@1 drop", f"{rs['int8_recall_at_1_drop']:.1f} points",
            f"exhaustive, same images: float16 {rs['recall_at_1_exhaustive'] * 100:.1f}% -> int8 "
            f"{rs['recall_at_1_exhaustive_int8'] * 100:.1f}%; top-1 agrees for {rs['int8_top1_agreement'] * 100:.1f}% "
            f"of queries; |score diff| median {rs['int8_median_abs_score_diff']:.1e}, max "
            f"{rs['int8_max_abs_score_diff']:.1e}, {rs['int8_scores_changed_fraction'] * 100:.1f}% moved > 1e-3")
    if r.get("two_stage_recall_measured"):
        row("two-stage recall@1: largest net drop", f"{r['two_stage_recall_drop']:.1f} points",
            f"[{r['recall_headline_set']}]; the most any set lost before its gains: "
            f"{r['two_stage_recall_lost_points']:.1f} points (over the sets that can show a loss)")
    elif "two_stage_recall_measured" in r:
        row("two-stage recall@1: largest net drop", "not measured",
            "no set can show a loss (each needs a shortlist shorter than its database and exhaustive hits)")
    parts = r["bytes_per_image_by_array"]
    row("storage per image", f"{r['bytes_per_image'] / 1024:.1f} KiB",
        f"landmarks {parts['landmarks'] / 1024:.1f} KiB (fp16, P={r['bytes_db_padding']}), "
        f"holistic {parts['holistic'] / 1024:.1f} KiB, rest {sum(v for k, v in parts.items() if k not in ('landmarks', 'holistic')):.0f} B; "
        f"allocated {r['bytes_per_image_allocated'] / 1024:.1f} KiB")
    row("int8 storage per image", f"{r['bytes_per_image_int8'] / 1024:.1f} KiB",
        "8-bit codes + a float32 scale and an int32 code sum each (matching.storage = \"int8\")")
    row("peak RSS", f"{r['peak_rss_mb']:.0f} MiB", f"largest db {_fmt_size(max(r['query_ms_two_stage']))} images")
    k = r["fp16_n_pairs"]
    lo, hi = r["fp16_score_range"]
    row("fp16 vs fp32 storage: max |score diff|", f"{r['fp16_max_abs_score_diff']:.2e}",
        f"{r['fp16_scores_changed_fraction'] * 100:.0f}% of {k}x{k} scores changed (range {lo:.3f}..{hi:.3f}); "
        f"fp16-rounded storage scored in fp32: {r['fp16_storage_only_max_abs_score_diff']:.2e}, "
        f"{r['fp16_storage_only_scores_changed_fraction'] * 100:.0f}% changed")
    row("fp16 storage recall@1 drop", f"{r['fp16_recall_at_1_diff']:.1f} points",
        f"fp32 {r['recall_at_1_fp32_storage'] * 100:.0f}% -> fp16 {r['recall_at_1_fp16_storage'] * 100:.0f}% "
        f"(fp16 storage + fp32 compute {r['recall_at_1_fp16_storage_fp32_compute'] * 100:.0f}%); fp32 minus fp16, % points")

    header = (f"landmarks benchmark{' (--quick)' if r.get('quick') else ''} | {m['cpu']}, "
              f"{m['logical_cpus']} logical CPUs, load {m['load_avg_1_5_15min']} | torch {m['torch']}, "
              f"{m['torch_threads']} threads | bf16 {'used' if m['bf16_used'] else 'not used'} "
              f"(AMX-BF16 {'yes' if m['amx_bf16'] else 'no'}) | freed memory "
              f"{'retained' if m.get('freed_memory_retained') else 'returned (glibc default)'} | weights {r['weights']}")
    w1 = max(len(x[0]) for x in rows + [("measurement", "", "")])
    w2 = max(len(x[1]) for x in rows + [("", "value", "")])
    lines = [header, "-" * min(len(header), 140), f"{'measurement':<{w1}}  {'value':>{w2}}  baseline / notes"]
    lines.append("-" * (w1 + w2 + 20))
    lines += [f"{a:<{w1}}  {b:>{w2}}  {c}" for a, b, c in rows]
    lines.append(f"total benchmark time {r['runtime_s']:.1f} s wall, {r['cpu_s']:.1f} s CPU "
                 f"({r['cpu_per_wall']:.2f} CPU-s per wall-s with {m['torch_threads']} torch threads; much below "
                 f"that = other processes held the cores); all timings are wall-clock medians on this machine")
    return "\n".join(lines)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, few repeats (about a minute)")
    ap.add_argument("--json", metavar="FILE", help="also write every measurement to FILE as JSON")
    ap.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's own choice)")
    ap.add_argument("--default-malloc", action="store_true",
                    help="leave glibc's malloc thresholds alone (default: retain freed memory, as the CLI does)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    retained = False if args.default_malloc else retain_freed_memory()
    p = BenchParams.quick() if args.quick else BenchParams.full()
    from landmarks.download import DownloadError
    from landmarks.proposals import BingModelError

    try:
        res = run(p, log=lambda s: print(s, file=sys.stderr, flush=True))
    except (FileNotFoundError, DownloadError, BingModelError, ValueError) as exc:
        # the bench needs gardens_point_mini and training photos (../shared/data/train_images)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    res["quick"] = bool(args.quick)
    res["machine"]["freed_memory_retained"] = retained
    print(format_table(res))
    if args.json:
        Path(args.json).write_text(json.dumps(_jsonable(res), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
