import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from calc_core.config import ConfigError, from_dict
from calc_core.data import sample_batch, split_images
from calc_core.model import CalcAutoencoder, init_weights
from calc_core.train import TrainConfig, info_nce, reconstruction_loss, train


def _photos(n=6, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        img = np.zeros((240, 320), np.uint8)
        for _ in range(12):  # a few random rectangles: structure HOG can see
            x, y = rng.integers(0, 300), rng.integers(0, 220)
            img[y:y + rng.integers(10, 60), x:x + rng.integers(10, 80)] = rng.integers(50, 255)
        out.append(img)
    return out


def test_batch_shapes_and_ranges():
    b = sample_batch(_photos(), 4, np.random.default_rng(0), equalize=True, min_scale=0.5, flip=True,
                     photometric=0.5, noise_sigma=0.02, other_photometric=0.5)
    assert b.inputs.shape == (4, 1, 120, 160) and b.others.shape == (4, 1, 120, 160)
    assert b.targets.shape == (4, 3648) and b.targets.dtype == np.float32
    assert 0 <= b.inputs.min() and b.inputs.max() <= 1


@pytest.mark.parametrize("contrastive", [0.0, 1.0])
def test_a_few_steps_reduce_the_loss_on_a_fixed_batch(contrastive):
    torch.manual_seed(0)
    b = sample_batch(_photos(), 8, np.random.default_rng(0), equalize=True, min_scale=1.0, flip=False,
                     photometric=0.0, noise_sigma=0.0)
    model = CalcAutoencoder()
    init_weights(model, 0)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x, y, o = map(torch.from_numpy, (b.inputs, b.targets, b.others))

    def loss_fn():
        z, pred = model(x)
        loss = reconstruction_loss(pred, y)
        if contrastive:
            loss = loss + contrastive * info_nce(z, model.encoder(o), 0.1)
        return loss

    first = loss_fn().item()
    for _ in range(15):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
    assert loss_fn().item() < 0.8 * first


def test_info_nce_is_low_for_matching_views_and_high_for_shuffled():
    z = torch.nn.functional.normalize(torch.randn(16, 32), dim=1)
    assert float(info_nce(z, z, 0.1)) < float(info_nce(z, z.roll(1, 0), 0.1))


def test_reconstruction_loss_is_half_sum_of_squares():
    pred, target = torch.zeros(2, 3), torch.tensor([[1.0, 2.0, 0.0], [0.0, 0.0, 2.0]])
    assert float(reconstruction_loss(pred, target)) == pytest.approx(0.5 * (5 + 4) / 2)


def test_held_out_split_is_stable_and_disjoint(tmp_path):
    import cv2
    for k in range(40):
        cv2.imwrite(str(tmp_path / f"{k}.png"), np.zeros((4, 4), np.uint8))
    train1, held1 = split_images(tmp_path, 0.25)
    train2, held2 = split_images(tmp_path, 0.25)
    assert held1 == held2 and not set(train1) & set(held1) and len(train1) + len(held1) == 40
    assert 0 < len(held1) < 40


def test_config_rejects_unknown_and_mistyped_options():
    with pytest.raises(ConfigError, match="unknown option.*learning_rate"):
        from_dict(TrainConfig, {"learning_rate": 1e-3})
    with pytest.raises(ConfigError, match="'optimizer'.*one of 'adam', 'sgd'"):
        from_dict(TrainConfig, {"optimizer": "rmsprop"})
    with pytest.raises(ConfigError, match="'batch_size'"):
        from_dict(TrainConfig, {"batch_size": "big"})
    with pytest.raises(ConfigError, match="min_scale"):
        from_dict(TrainConfig, {"min_scale": 0})


def test_tiny_training_run_checkpoints_and_resumes(tmp_path, mini_dir):
    import cv2
    data = tmp_path / "photos"
    data.mkdir()
    for k, img in enumerate(_photos(30, seed=1)):
        cv2.imwrite(str(data / f"{k}.png"), img)
    real = tmp_path / "real"       # a development-data folder holding only the mini set
    real.mkdir()
    (real / "gardens_point_mini").symlink_to(mini_dir)
    cfg = TrainConfig(data_dir=str(data), out_dir=str(tmp_path / "run"), held_out_fraction=0.2, check_size=5,
                      batch_size=4, max_steps=3, eval_every=2, checkpoint_every=2, log_every=1,
                      target_norm="standard", contrastive_weight=0.5, photometric=0.5,
                      appearance=("night", "color_gray"), box_crops=0.5, real_data_root=str(real))
    from eval.encoder_check import real_set_check    # what `python -m calc_core train` passes
    check = real_set_check(cfg.real_data_root)
    meta = train(replace(cfg, max_steps=2), progress=False, real_check=check)
    # a run cut off after its checkpoint still leaves usable weights, marked partial
    from calc_core import CalcEncoder
    assert CalcEncoder.from_file(tmp_path / "run" / "calc_encoder.pt").meta["steps"] == 2
    meta = train(replace(cfg, max_steps=3), resume=True, progress=False, real_check=check)
    assert meta["steps"] == 3
    assert set(meta["real_check"]) == {"gp_mini"}       # the sets found; the others are reported
    assert 0 <= meta["real_check"]["gp_mini"]["recall_at_1"] <= 1
    meta2 = train(replace(cfg, max_steps=5), resume=True, progress=False, real_check=check)
    assert meta2["steps"] == 5
    lines = [json.loads(l) for l in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    assert any("check" in l for l in lines) and lines[-1]["final"]["steps"] == 5
    assert [l["step"] for l in lines if "real" in l] == [0, 2, 4]   # logged at every evaluation
    from calc_core import CalcEncoder
    enc = CalcEncoder.from_file(tmp_path / "run" / "calc_encoder.pt")
    assert enc.meta["steps"] == 5


def test_shipped_recipe_is_v2_standard_plus_the_holistic_power_and_old_recipes_keep_their_photos():
    from pathlib import Path

    from calc_core.train import load_config

    root = Path(__file__).resolve().parents[2] / "configs"
    shipped, v2 = load_config(root / "calc_train.toml"), load_config(root / "calc_recipes" / "v2_standard.toml")
    # v2_standard made the network; the shipped file adds the square root of whole-image descriptors
    assert replace(shipped, out_dir=v2.out_dir, holistic_power=1.0) == v2 and shipped.holistic_power == 0.5
    v1 = load_config(root / "calc_recipes" / "contrastive_lr1e-4.toml")   # the landmark-crop encoder's
    assert v1.data_subsets == ("bsds500", "scene15", "sun_hays80") and v1.contrastive_weight == 10.0


def test_data_subsets_keep_only_those_folders_and_name_a_missing_one(tmp_path):
    import cv2

    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        for k in range(5):
            cv2.imwrite(str(tmp_path / sub / f"{k}.png"), np.zeros((8, 8), np.uint8))
    train_a, held_a = split_images(tmp_path, 0.3, ("a",))
    assert len(train_a) + len(held_a) == 5 and all(p.parent.name == "a" for p in train_a + held_a)
    train_all, held_all = split_images(tmp_path, 0.3)
    assert set(held_a) == {p for p in held_all if p.parent.name == "a"}   # the same split, subset or not
    with pytest.raises(FileNotFoundError, match="c"):
        split_images(tmp_path, 0.3, ("a", "c"))


class _Terminal:
    """A stand-in stderr that says it is a terminal (and keeps what is written to it)."""

    def __init__(self):
        self.written = []

    def isatty(self):
        return True

    def write(self, text):
        self.written.append(text)

    def flush(self):
        pass


@pytest.mark.parametrize("terminal", [False, True])
def test_train_command_shows_its_bar_on_a_terminal_only(tmp_path, monkeypatch, terminal):
    import sys

    import calc_core.train as train_module
    from calc_core.__main__ import main

    (tmp_path / "photos").mkdir()
    config = tmp_path / "train.toml"
    config.write_text(f'data_dir = "{tmp_path / "photos"}"\nreal_data_root = ""\n')
    seen = {}
    monkeypatch.setattr(train_module, "train", lambda cfg, resume, progress, real_check: seen.update(progress=progress))
    if terminal:
        monkeypatch.setattr(sys, "stderr", _Terminal())
    assert main(["train", "--config", str(config)]) == 0
    assert seen == {"progress": terminal}


def test_training_photos_load_through_the_progress_bar(tmp_path, monkeypatch):
    """Reading thousands of photos takes minutes before the first step: on a terminal, a bar."""
    import cv2

    import calc_core.data
    import calc_core.train as train_module

    data = tmp_path / "photos"
    data.mkdir()
    for k, img in enumerate(_photos(10, seed=2)):
        cv2.imwrite(str(data / f"{k}.png"), img)
    labels = []
    monkeypatch.setattr(calc_core.data, "progress", lambda items, label, **kw: labels.append(label) or iter(items))

    class Loaded(Exception):
        pass

    def stop(*args):
        raise Loaded
    monkeypatch.setattr(train_module, "make_synthetic_set", stop)   # both loads done, no training
    with pytest.raises(Loaded):
        train(TrainConfig(data_dir=str(data), out_dir=str(tmp_path / "run"), held_out_fraction=0.2), progress=False)
    assert labels == ["loading training photos", "loading check photos"]
