"""eval.bench.databases: perturbed copies of real descriptions stay valid descriptions."""
from __future__ import annotations

import numpy as np

from bench_descriptions import description
from eval.bench.databases import PerturbedStream, shortlist_of
from landmarks import PlaceDatabase


def test_perturbed_stream_keeps_descriptions_valid(grid_recognizer):
    bases = [description(0), description(1, n=7)]
    stream = PerturbedStream(bases, np.random.default_rng(0), noise=0.01, jitter=0.03, bank_rows=64)
    copies = [stream.next() for _ in range(6)]
    for k, c in enumerate(copies):
        base = bases[k % 2]
        assert c.landmarks.shape == base.landmarks.shape and c.boxes.shape == base.boxes.shape
        assert (c.landmarks >= 0).all() and (c.holistic >= 0).all()
        np.testing.assert_allclose(np.linalg.norm(c.landmarks, axis=1), 1, atol=1e-5)
        assert np.einsum("ij,ij->i", c.landmarks, base.landmarks).min() > 0.8   # a small perturbation
        w, h = c.image_size
        assert (c.boxes[:, :2] >= 0).all() and (c.boxes[:, 2] <= w).all() and (c.boxes[:, 3] <= h).all()
        assert (c.boxes[:, 2:] > c.boxes[:, :2]).all()
    assert not np.array_equal(copies[0].landmarks, copies[2].landmarks)   # copies differ
    db = PlaceDatabase(grid_recognizer)
    stream.fill(db, 9)
    assert len(db) == 9


def test_shortlist_of_restores_the_setting_even_after_an_error(grid_recognizer):
    db = PlaceDatabase(grid_recognizer)
    cfg = grid_recognizer.config.matching
    before = cfg.shortlist
    try:
        with shortlist_of(db, 0):
            assert cfg.shortlist == 0
            raise RuntimeError("a timing that failed")
    except RuntimeError:
        pass
    assert cfg.shortlist == before
