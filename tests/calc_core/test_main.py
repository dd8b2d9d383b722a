"""``python -m calc_core``: bad arguments and paths are one ``error:`` line, exit code 2, and are
found before the photos load or the evaluation runs."""
import re
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from calc_core.__main__ import main
from calc_core.encoder import BUNDLED_WEIGHTS


def _run(argv) -> int:
    try:
        return main([str(a) for a in argv])
    except SystemExit as exc:   # argparse
        return exc.code


def _one_error_line(rc, err, *mentions):
    assert rc == 2, err
    assert "Traceback" not in err and err.count("error:") == 1, err
    assert re.search(r"^(python -m calc_core( \w+)?: )?error:", err, re.MULTILINE), err
    for text in mentions:
        assert text in err, (text, err)


@pytest.fixture
def config(tmp_path) -> Path:
    """A training config on three small photos, no real sets, output in tmp_path/run."""
    photos = tmp_path / "photos"
    photos.mkdir()
    for k in range(3):
        cv2.imwrite(str(photos / f"{k}.png"), np.random.default_rng(k).integers(0, 255, (120, 160), np.uint8))
    path = tmp_path / "train.toml"
    path.write_text(f'data_dir = "{photos}"\nout_dir = "{tmp_path / "run"}"\nreal_data_root = ""\n'
                    f'max_steps = 1\nbatch_size = 2\ncheck_size = 2\nthreads = 1\nbf16 = "off"\n')
    return path


class Reached(Exception):
    """What a stand-in raises where the command should never get: a run that did not stop in time."""


def _never(*args, **kwargs):
    raise Reached


def _unwritable_folder(tmp_path) -> Path:
    """A folder this process cannot write into: a read-only one, or, for root (who may write into
    that), /sys; skipped where there is neither."""
    folder = tmp_path / "read_only"
    folder.mkdir()
    folder.chmod(0o555)
    for candidate in (folder, Path("/sys")):
        try:
            with tempfile.TemporaryFile(dir=candidate):
                pass
        except OSError:
            return candidate
    pytest.skip("no folder this process cannot write into")


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf"])
def test_max_minutes_is_checked_after_the_override(config, monkeypatch, capsys, value):
    import calc_core.train as train_module

    monkeypatch.setattr(train_module, "train", _never)
    rc = _run(["train", "--config", config, "--max-minutes", value])   # 0 was dropped, -1 and nan took the budget off
    _one_error_line(rc, capsys.readouterr().err, f"{config} with --max-minutes {float(value)}", "'max_minutes'")


def test_an_override_reaches_the_training_config(config, monkeypatch, tmp_path):
    import calc_core.train as train_module

    seen = {}
    monkeypatch.setattr(train_module, "train", lambda cfg, **kw: seen.update(minutes=cfg.max_minutes, out=cfg.out_dir))
    assert _run(["train", "--config", config, "--max-minutes", "0.5", "--out-dir", tmp_path / "o"]) == 0
    assert seen == {"minutes": 0.5, "out": str(tmp_path / "o")}


def test_train_resume_without_a_checkpoint_names_the_folder(config, tmp_path, capsys):
    rc = _run(["train", "--config", config, "--resume"])
    _one_error_line(rc, capsys.readouterr().err, f"cannot resume: no checkpoint in {tmp_path / 'run'}")
    assert not list((tmp_path / "run").iterdir())


def test_train_resume_from_a_bad_checkpoint_names_it(config, tmp_path, capsys):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "checkpoint.pt").write_text("not a checkpoint")
    rc = _run(["train", "--config", config, "--resume"])
    _one_error_line(rc, capsys.readouterr().err, f"{tmp_path / 'run' / 'checkpoint.pt'}: not a training checkpoint")


OUT_DIR_CASES = {   # case -> (the out_dir, given tmp_path; what the error says about it)
    "a file": (lambda tmp: tmp / "a_file", "is a file, not a folder"),   # were bare tracebacks
    "under a file": (lambda tmp: tmp / "a_file" / "sub", ": cannot write there (Not a directory)"),
    "not writable": (_unwritable_folder, ": cannot write there"),         # was found after the photos loaded
}


@pytest.mark.parametrize("case", list(OUT_DIR_CASES))
def test_train_into_an_output_folder_it_cannot_use_names_it_before_the_photos_load(
        config, tmp_path, monkeypatch, capsys, case):
    import calc_core.train as train_module

    (tmp_path / "a_file").write_text("")
    where, says = OUT_DIR_CASES[case]
    out = where(tmp_path)
    monkeypatch.setattr(train_module, "load_gray", _never)
    rc = _run(["train", "--config", config, "--out-dir", out])
    _one_error_line(rc, capsys.readouterr().err, f"out_dir {out}", says)


def test_a_diverged_run_is_one_error_line(config, monkeypatch, capsys):
    import calc_core.train as train_module

    def diverge(*args, **kwargs):
        raise train_module.TrainingDiverged("training diverged: the loss is nan at step 3")
    monkeypatch.setattr(train_module, "train", diverge)
    _one_error_line(_run(["train", "--config", config]), capsys.readouterr().err, "the loss is nan at step 3")


def test_evaluate_with_a_missing_config_is_an_error_not_the_defaults(tmp_path, monkeypatch, capsys):
    import eval.encoder_report as report

    monkeypatch.setattr(report, "descriptors", _never)   # the evaluation would start here
    rc = _run(["evaluate", "--config", tmp_path / "typo.toml", "--no-download"])
    _one_error_line(rc, capsys.readouterr().err, f"config file not found: {tmp_path / 'typo.toml'}")


def test_evaluate_json_that_cannot_be_written_is_said_before_the_evaluation(config, tmp_path, monkeypatch, capsys):
    import eval.encoder_report as report

    monkeypatch.setattr(report, "descriptors", _never)
    out = _unwritable_folder(tmp_path) / "figures.json"
    rc = _run(["evaluate", "--config", config, "--json", out, "--no-download"])
    _one_error_line(rc, capsys.readouterr().err, f"--json {out}: cannot write it")
    # a writable one is tried without being left behind by a run that then stops
    with pytest.raises(Reached):
        _run(["evaluate", "--config", config, "--json", tmp_path / "figures.json", "--no-download"])
    assert not (tmp_path / "figures.json").exists()


@pytest.mark.parametrize("flag, value", [("--eps", "nan"), ("--eps", "inf"), ("--eps", "0"), ("--eps", "-1"),
                                         ("--photos", "0"), ("--photos", "1"), ("--photos", "-5")])
def test_whiten_refuses_eps_and_photos_that_break_the_file_naming_the_flag(config, tmp_path, capsys, flag, value):
    out = tmp_path / "w.pt"
    rc = _run(["whiten", BUNDLED_WEIGHTS, "--out", out, "--config", config, flag, value])
    _one_error_line(rc, capsys.readouterr().err, f"argument {flag}: must be")
    assert not out.exists()
