"""Sizes and repeat counts of the benchmark: one dataclass, two presets (``full`` and ``quick``)."""
from __future__ import annotations

from dataclasses import dataclass

from landmarks.config import ProposalConfig

# one image's encoder batch as describe() runs it: the default's landmarks and the whole image
IMAGE_BATCH = ProposalConfig().n_landmarks + 1


@dataclass
class BenchParams:
    """Sizes and repeat counts; ``full()`` and ``quick()`` are the two presets."""

    encoder_batches: tuple[int, ...] = (256, IMAGE_BATCH)   # the first is the headline batch
    encoder_warmup: int = 2
    encoder_repeats: int = 5
    describe_warmup: int = 2
    describe_runs: int = 15
    # landmarks per image of every description (the default config's; the tests bench fewer)
    n_landmarks: int = ProposalConfig().n_landmarks
    fewer_landmarks: int = 50                       # describe timed beside n_landmarks (configs/realtime.toml's)
    n_pairs: int = 10                               # gardens_point_mini day/night pairs used
    n_train_images: int = 36                        # extra real images (variety of the databases)
    db_sizes: tuple[int, ...] = (100, 1_000, 10_000, 30_000)
    exhaustive_max: int = 10_000                    # exhaustive query timed up to this size
    shortlist: int = 100   # the two-stage K timed: configs/realtime.toml's (the recogniser default is 500)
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
    # the holistic shortlist at scale (shortlist_scale.py): synthetic maps of these sizes, timed queries per size
    shortlist_scale_sizes: tuple[int, ...] = (10_000, 100_000, 1_000_000)
    shortlist_scale_queries: int = 50
    hnsw_ef_sweep: tuple[int, ...] = (128, 256, 1024)   # HNSW efSearch values beside the default (512)
    # a sharded map queried from a fresh process (sharded.py): images (~110 KiB of landmarks each)
    sharded_images: int = 6_000
    sharded_shard_size: int = 1_000
    # a sharded map built from this many training photos, on Ray workers and in one process (build.py)
    build_images: int = 1_000
    build_shard_size: int = 50
    build_workers: int = 2
    seed: int = 0

    @property
    def image_batch(self) -> int:
        """One image's encoder batch as describe() runs it: its landmarks and the whole image."""
        return self.n_landmarks + 1

    @classmethod
    def full(cls) -> "BenchParams":
        return cls()

    @classmethod
    def quick(cls) -> "BenchParams":
        # one image's batch only: the plain fp32 port needs ~10 s per batch of 256 on a busy 2-core box
        # describe needs no warm-up there: 20+ images have been described before it is timed
        return cls(encoder_batches=(IMAGE_BATCH,), encoder_warmup=1, encoder_repeats=4, describe_warmup=0,
                   describe_runs=3, n_train_images=4, db_sizes=(100, 1_000), exhaustive_max=1_000,
                   query_repeats=3, fresh_process_rounds=1, shortlist_sweep=(200,), recall_distractors=100,
                   recall_shortlist_sweep=(25,), heldout_places=20, reference_rounds=3,
                   shortlist_scale_sizes=(10_000, 100_000), sharded_images=2_000, sharded_shard_size=500)   # 1M: 4.3 GB and a ~20 min HNSW build on 2 cores
