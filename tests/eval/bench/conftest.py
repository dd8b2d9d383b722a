"""Fixtures of the bench tests: a recogniser that needs no BING files, and one tiny whole run."""
from __future__ import annotations

import pytest

from calc_core import CalcEncoder
from eval.bench.params import BenchParams
from eval.bench.runner import run
from landmarks import PlaceRecognizer, RecognizerConfig
from landmarks.config import CropConfig, ProposalConfig


@pytest.fixture(scope="module")
def grid_recognizer():
    """A recogniser that needs no BING files (the descriptions here are made directly)."""
    return PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=12),
                                            crops=CropConfig(centre=False)),   # int8 storage is benched
                           encoder=CalcEncoder.untrained(0))


@pytest.fixture(scope="session")
def tiny_run(mini_dir, bing_dir, train_dir) -> dict:
    """The whole benchmark on real data at tiny sizes: its results dict, as ``--json`` would write it."""
    # 25 landmarks per image, not the default's 200: the bench's code paths, at an eighth of the describing
    p = BenchParams(encoder_batches=(8,), encoder_warmup=0, encoder_repeats=1, describe_warmup=0,
                    describe_runs=1, n_landmarks=25, fewer_landmarks=10, n_pairs=1, n_train_images=1, db_sizes=(10, 30), exhaustive_max=10,
                    shortlist=5, query_warmup=0, query_repeats=1, fresh_process_rounds=0,
                    shortlist_sweep=(8,), recall_distractors=4, recall_shortlist_sweep=(2, 8), heldout_places=3,
                    synthetic_sets=(("mild", 0.5, 0.0), ("harsh", 1.5, 0.05)),
                    shortlist_scale_sizes=(300,), shortlist_scale_queries=3, sharded_images=40,
                    sharded_shard_size=16, build_images=6, build_shard_size=2)
    return run(p, mini_root=mini_dir, train_root=train_dir, bing_dir=bing_dir)
