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


def test_without_training_photos_the_sample_is_empty_and_says_how_to_point_elsewhere(tmp_path, monkeypatch):
    from eval.bench.inputs import TRAIN_DIR_HINT, train_images_dir

    said = []
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    for root in (tmp_path / "absent", tmp_path / "empty"):
        said.clear()
        assert train_image_sample(3, root, said.append) == []
        assert said == [f"query-time databases without training photos (gardens_point_mini's only): no images in "
                        f"{root} ({TRAIN_DIR_HINT})"]
    assert "--train-dir" in TRAIN_DIR_HINT and "$LANDMARKS_TRAIN_DIR" in TRAIN_DIR_HINT
    monkeypatch.setenv("LANDMARKS_TRAIN_DIR", str(tmp_path / "env"))
    assert train_images_dir() == tmp_path / "env" and train_images_dir(tmp_path / "flag") == tmp_path / "flag"


def test_describe_all_goes_through_the_progress_bar(grid_recognizer, monkeypatch):
    import numpy as np

    import eval.bench.inputs as inputs

    labels = []
    monkeypatch.setattr(inputs, "progress", lambda items, label, **kw: labels.append(label) or iter(items))
    images = [np.full((48, 64, 3), v, np.uint8) for v in (40, 200)]
    assert len(inputs.describe_all(grid_recognizer, images, "night images")) == 2 and labels == ["night images"]
