import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from calc_core.config import ConfigError, from_dict
from calc_core.data import sample_batch, split_images
from calc_core.model import CalcAutoencoder, init_weights
from calc_core.train import CheckpointError, TrainConfig, TrainingDiverged, info_nce, reconstruction_loss, train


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


def test_shipped_recipe_is_v2_color_gray_plus_the_holistic_power_and_old_recipes_keep_their_photos():
    from pathlib import Path

    from calc_core.train import load_config

    root = Path(__file__).resolve().parents[2] / "configs"
    shipped, v2 = load_config(root / "calc_train.toml"), load_config(root / "calc_recipes" / "v2_color_gray.toml")
    # v2_color_gray made the network; the shipped file adds the square root of whole-image descriptors
    assert replace(shipped, out_dir=v2.out_dir, holistic_power=1.0) == v2 and shipped.holistic_power == 0.5
    # and it is v2_standard with colour-to-gray views only, over the same steps
    standard = load_config(root / "calc_recipes" / "v2_standard.toml")
    assert replace(v2, appearance=(), appearance_p=standard.appearance_p, max_steps=standard.max_steps,
                   max_minutes=standard.max_minutes, eval_every=standard.eval_every, out_dir=standard.out_dir) == standard
    # v2_color_gray_clahe is v2_color_gray with CLAHE, over the same steps (budget, threads, folder aside)
    clahe = load_config(root / "calc_recipes" / "v2_color_gray_clahe.toml")
    assert clahe.equalization == "clahe"
    assert replace(clahe, clahe=False, threads=v2.threads, max_minutes=v2.max_minutes, out_dir=v2.out_dir) == v2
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


# -- resuming, refusing, diverging: runs of a few steps on 20 synthetic photos ----------------------
def _photo_folder(path, n=20, seed=3):
    import cv2

    path.mkdir()
    for k, img in enumerate(_photos(n, seed)):
        cv2.imwrite(str(path / f"{k}.png"), img)
    return path


def _small(tmp_path, **changes) -> TrainConfig:
    """A run of two steps, one CPU thread, no real sets: cheap enough for a test."""
    base = dict(data_dir=str(tmp_path / "photos"), out_dir=str(tmp_path / "run"), held_out_fraction=0.2,
                check_size=3, batch_size=2, max_steps=2, eval_every=100, checkpoint_every=2, log_every=1,
                threads=1, bf16="off", real_data_root="")
    return TrainConfig(**{**base, **changes})


def _strict_json_lines(path):
    """Each line of a log as JSON; NaN and Infinity (which Python's json writes) are refused."""
    def refuse(name):
        raise ValueError(f"{name} in {path}")
    return [json.loads(line, parse_constant=refuse) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    """A finished two-step run (adam, batch 2): its folder, and the config it ran with."""
    root = tmp_path_factory.mktemp("first_run")
    _photo_folder(root / "photos")
    cfg = _small(root)
    train(cfg, progress=False)
    return root / "run", cfg


def _copy_run(run, to):
    import shutil

    shutil.copytree(run, to)
    return to


def _no_photos_loaded(monkeypatch):
    import calc_core.train as train_module

    def refuse(*args, **kwargs):
        raise AssertionError("the photos were loaded before the refusal")
    monkeypatch.setattr(train_module, "load_gray", refuse)


class Killed(Exception):
    pass


def test_a_resume_after_a_kill_logs_each_step_once_and_keeps_the_earlier_records(tmp_path):
    _photo_folder(tmp_path / "photos")
    cfg = _small(tmp_path, max_steps=4, eval_every=3)
    evaluations = []

    def killed_at_the_second_evaluation(encoder):   # step 3: one step after the checkpoint of step 2
        evaluations.append(1)
        if len(evaluations) == 2:
            raise Killed
        return {}
    with pytest.raises(Killed):
        train(cfg, progress=False, real_check=killed_at_the_second_evaluation)
    log = tmp_path / "run" / "train_log.jsonl"
    with log.open("ab") as f:
        f.write(b'{"step": 4, "minu')             # and a write the kill cut short
    kept = b"".join(log.read_bytes().splitlines(keepends=True)[:3])   # evaluation 0, steps 1 and 2
    assert [json.loads(line).get("step") for line in kept.splitlines()] == [0, 1, 2]
    meta = train(cfg, resume=True, progress=False)
    assert meta["steps"] == 4
    assert log.read_bytes().startswith(kept)      # the records up to the checkpoint, byte for byte
    lines = _strict_json_lines(log)
    assert [r["step"] for r in lines if "loss" in r] == [1, 2, 3, 4]
    assert [r["step"] for r in lines if "check" in r] == [0, 3]
    assert "final" in lines[-1] and sum("final" in r for r in lines) == 1


def test_resuming_a_finished_run_changes_nothing_and_says_so(first_run, tmp_path, monkeypatch, capsys):
    run, cfg = first_run
    copy = _copy_run(run, tmp_path / "run")
    before = {p.name: p.read_bytes() for p in copy.iterdir()}
    _no_photos_loaded(monkeypatch)   # minutes for the full set, for nothing
    meta = train(replace(cfg, out_dir=str(copy)), resume=True, progress=False)
    assert f"{copy}: the run finished at step 2" in capsys.readouterr().out
    assert meta["steps"] == 2 and meta["final_loss"] is not None
    assert {p.name: p.read_bytes() for p in copy.iterdir()} == before
    monkeypatch.undo()
    # a larger budget trains on from the checkpoint
    more = train(replace(cfg, out_dir=str(copy), max_steps=3), resume=True, progress=False)
    assert more["steps"] == 3


def test_resume_without_a_checkpoint_is_refused_and_the_log_kept(tmp_path):
    _photo_folder(tmp_path / "photos")
    run = tmp_path / "run"
    run.mkdir()
    (run / "train_log.jsonl").write_text('{"step": 1, "loss": 1.0}\n')
    with pytest.raises(FileNotFoundError, match=f"cannot resume: no checkpoint in {run} .*a run stopped before "
                                                "its first checkpoint: move it aside to start afresh"):
        train(_small(tmp_path, max_steps=1), resume=True, progress=False)
    assert (run / "train_log.jsonl").read_text() == '{"step": 1, "loss": 1.0}\n'
    assert sorted(p.name for p in run.iterdir()) == ["train_log.jsonl"]
    # nor can a fresh run take the folder: the message says what to move (the log is all there is)
    with pytest.raises(FileExistsError, match="holds the log of a run stopped before its first checkpoint"):
        train(_small(tmp_path, max_steps=1), progress=False)
    assert sorted(p.name for p in run.iterdir()) == ["train_log.jsonl"]


@pytest.mark.parametrize("name", ["checkpoint.pt", "summary.json"])
def test_a_fresh_run_into_a_folder_holding_a_run_is_refused_and_nothing_deleted(tmp_path, name):
    _photo_folder(tmp_path / "photos")
    run = tmp_path / "run"
    run.mkdir()
    (run / name).write_bytes(b"an earlier run's")
    with pytest.raises(FileExistsError, match=f"{run} already holds a run \\({name}\\); pass --resume to "
                                              f"continue it or choose another out_dir"):
        train(_small(tmp_path, max_steps=1), progress=False)
    assert [(p.name, p.read_bytes()) for p in run.iterdir()] == [(name, b"an earlier run's")]


@pytest.mark.parametrize("option, value, says", [
    ("optimizer", "sgd", "optimizer 'adam' -> 'sgd'"),                  # was a KeyError in opt.step()
    ("target_norm", "standard", "target_norm 'none' -> 'standard'"),    # was a KeyError on the statistics
    ("weight_decay", 0.5, "weight_decay 0.0 -> 0.5"),                   # the optimizer kept 0.0
    ("batch_size", 3, "batch_size 2 -> 3"),
    ("held_out_fraction", 0.5, "held_out_fraction 0.2 -> 0.5"),         # check photos may have been trained on
    ("check_size", 2, "check_size 3 -> 2"),                             # the logged check would change
    ("data_init", True, "data_init False -> True"),
])
def test_a_resume_that_changes_what_defines_the_run_is_refused_naming_the_change(
        first_run, tmp_path, monkeypatch, option, value, says):
    run, cfg = first_run
    run = _copy_run(run, tmp_path / "run")
    before = (run / "checkpoint.pt").read_bytes(), (run / "train_log.jsonl").read_bytes()
    _no_photos_loaded(monkeypatch)
    with pytest.raises(ConfigError, match=f"cannot resume {run / 'checkpoint.pt'} with other options: "
                                          f"{says} \\(a resume may change only"):
        train(replace(cfg, out_dir=str(run), max_steps=3, **{option: value}), resume=True, progress=False)
    assert ((run / "checkpoint.pt").read_bytes(), (run / "train_log.jsonl").read_bytes()) == before


def test_a_resume_names_every_changed_option_and_another_photo_folder(first_run, tmp_path, monkeypatch):
    run, cfg = first_run
    run = _copy_run(run, tmp_path / "run")
    _no_photos_loaded(monkeypatch)
    with pytest.raises(ConfigError) as refused:
        train(replace(cfg, out_dir=str(run), data_dir=str(tmp_path / "other"), lr=1e-4, flip=True),
              resume=True, progress=False)
    assert f"data_dir {cfg.data_dir!r} -> {str(tmp_path / 'other')!r}; lr 0.001 -> 0.0001; flip False -> True" \
        in str(refused.value)


def test_budgets_intervals_output_and_logging_may_change_on_resume_and_the_photo_folder_as_written():
    import os

    from calc_core.config import to_dict
    from calc_core.train import check_resumable

    stored = to_dict(TrainConfig(data_dir="photos"))
    check_resumable(stored, TrainConfig(data_dir=os.path.abspath("photos"), max_steps=7, max_minutes=1.5,
                                        out_dir="elsewhere", log_every=3, eval_every=4, checkpoint_every=5,
                                        threads=2, bf16="on", real_data_root="", holistic_power=0.5), "ck.pt")
    with pytest.raises(ConfigError, match="data_dir 'photos' -> 'photos2'"):
        check_resumable(stored, TrainConfig(data_dir="photos2"), "ck.pt")
    # an option a checkpoint does not record (added since) is taken as its default, what that run had
    del stored["box_crops"]
    check_resumable(stored, TrainConfig(data_dir="photos"), "ck.pt")
    with pytest.raises(ConfigError, match="box_crops 0.0 -> 0.5"):
        check_resumable(stored, TrainConfig(data_dir="photos", box_crops=0.5), "ck.pt")


def test_the_recipes_that_resume_another_change_only_what_a_resume_may_change():
    from pathlib import Path

    from calc_core.config import to_dict
    from calc_core.train import check_resumable, load_config

    root = Path(__file__).resolve().parents[2] / "configs" / "calc_recipes"
    standard, long, longer = (load_config(root / f"{name}.toml") for name in ("v2_standard", "v2_long", "v2_longer"))
    # v2_longer resumes v2_long's checkpoint with a new budget and folder, nothing else
    assert replace(longer, max_minutes=long.max_minutes, out_dir=long.out_dir) == long
    assert (longer.max_minutes, longer.out_dir) == (295, "runs/v2/longer")
    check_resumable(to_dict(long), longer, "runs/v2/longer/checkpoint.pt")
    check_resumable(to_dict(standard), long, "runs/v2/long/checkpoint.pt")   # and v2_long v2_standard's
    # v2_color_gray_long resumes a v2_color_gray run with a step budget and powered whole images
    color_gray, color_gray_long = (load_config(root / f"{name}.toml") for name in ("v2_color_gray", "v2_color_gray_long"))
    check_resumable(to_dict(color_gray), color_gray_long, "runs/v2/color_gray_long/checkpoint.pt")
    assert (color_gray_long.max_steps, color_gray_long.holistic_power) == (13_187, 0.5)   # v2_long's steps
    assert replace(color_gray_long, max_steps=color_gray.max_steps, max_minutes=color_gray.max_minutes,
                   out_dir=color_gray.out_dir, holistic_power=1.0) == color_gray


@pytest.mark.parametrize("kind", ["empty", "text", "truncated", "a calc_encoder.pt renamed"])
def test_a_bad_checkpoint_is_one_error_naming_it_before_the_photos_load(first_run, tmp_path, monkeypatch, kind):
    run, cfg = first_run
    good = (run / "checkpoint.pt").read_bytes()
    content = {"empty": b"", "text": b"step = 30\n", "truncated": good[: len(good) // 2],
               "a calc_encoder.pt renamed": (run / "calc_encoder.pt").read_bytes()}[kind]
    out = tmp_path / "run"
    out.mkdir()
    (out / "checkpoint.pt").write_bytes(content)
    _no_photos_loaded(monkeypatch)
    with pytest.raises(CheckpointError, match=f"^{out / 'checkpoint.pt'}: not a training checkpoint \\(") as refused:
        train(replace(cfg, out_dir=str(out), max_steps=3), resume=True, progress=False)
    assert "\n" not in str(refused.value)


def test_a_nan_loss_stops_training_before_its_step_and_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    import calc_core.train as train_module
    from calc_core import CalcEncoder

    losses = []

    def nan_at_step_3(pred, target):
        losses.append(1)
        loss = reconstruction_loss(pred, target)
        return loss * float("nan") if len(losses) == 3 else loss
    monkeypatch.setattr(train_module, "reconstruction_loss", nan_at_step_3)
    _photo_folder(tmp_path / "photos")
    run = tmp_path / "run"
    with pytest.raises(TrainingDiverged, match=f"the loss is nan at step 3; nothing saved for it, the last "
                                               f"checkpoint, {run / 'checkpoint.pt'}, is of step 2"):
        train(_small(tmp_path, max_steps=4), progress=False)
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 2
    assert CalcEncoder.from_file(run / "calc_encoder.pt").meta["steps"] == 2   # it refuses NaN weights
    assert [r["step"] for r in _strict_json_lines(run / "train_log.jsonl")] == [0, 1, 2]


@pytest.mark.parametrize("option, value", [
    ("max_minutes", 0), ("max_minutes", -1.0), ("contrastive_temperature", 0.0), ("lr", -1.0), ("lr", 0.0),
    ("momentum", -1.0), ("momentum", 1.0), ("weight_decay", -1.0), ("noise_sigma", -0.5), ("photometric", -0.5), ("photometric", 2.5),
    ("contrastive_weight", -1.0), ("threads", -3), ("seed", -1), ("max_side", 1), ("data_dir", ""), ("out_dir", ""),
])
def test_config_refuses_values_that_cannot_mean_anything_naming_the_option(option, value):
    with pytest.raises(ConfigError, match=f"option '{option}' must"):
        from_dict(TrainConfig, {option: value})


def test_train_checks_a_config_built_in_python_before_anything_else(tmp_path):
    with pytest.raises(ConfigError, match="option 'max_minutes' must be a finite number > 0, got 0"):
        train(_small(tmp_path, max_minutes=0), progress=False)   # was a ZeroDivisionError after loading
    assert not (tmp_path / "run").exists()


def test_a_folder_of_unreadable_photos_says_how_many_files_were_tried(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for k in range(3):
        (photos / f"{k}.png").write_bytes(b"not a png" * k)
    with pytest.raises(FileNotFoundError, match=f"no readable training images under {photos}: none of the "
                                                f"3 image files tried could be read \\(first: {photos / '0.png'}\\)"):
        train(_small(tmp_path, held_out_fraction=0.01), progress=False)   # 0.01: none of the three held out


def test_clahe_needs_the_global_equalisation_and_is_what_the_weights_record():
    with pytest.raises(ConfigError, match="option 'clahe' comes before the global equalisation"):
        from_dict(TrainConfig, {"clahe": True, "equalize": False})
    assert from_dict(TrainConfig, {"clahe": True}).equalization == "clahe"
    assert (TrainConfig().equalization, TrainConfig(equalize=False).equalization) == (True, False)
