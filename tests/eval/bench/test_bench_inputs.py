"""eval.bench.inputs: the training photos that vary the benchmark's databases."""
from __future__ import annotations

from eval.bench.inputs import train_image_sample


def test_train_image_sample_spreads_over_folders(tmp_path):
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        for i in range(5):
            (tmp_path / folder / f"{i}.jpg").write_bytes(b"x")
    picked = train_image_sample(4, tmp_path)
    assert len(picked) == 4 and len(set(picked)) == 4
    assert {p.parent.name for p in picked} == {"a", "b"}
    assert train_image_sample(0, tmp_path) == []
