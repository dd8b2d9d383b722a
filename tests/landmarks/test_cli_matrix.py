"""Every subcommand x missing, invalid and oversized inputs: exit 2, one 'error:' line, no traceback.

Also ``db add`` (image arguments, the map, --config) and ``python -m eval.ablate`` (the ablation
file, the data, --out), each case checked against what its error line must say.
"""
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from eval.ablate import main as ablate_main
from landmarks.cli import main


def run_main(entry, args) -> int:
    try:
        return entry([str(a) for a in args])
    except SystemExit as exc:           # argparse
        return exc.code


def assert_one_error_line(rc: int, err: str, *mentions: str) -> None:
    """Exit code 2, no traceback, one line starting with 'error:', and every mention in the message."""
    assert rc == 2, err
    assert "Traceback" not in err and err.count("error:") == 1, err
    assert err.startswith("error:") or "\nerror:" in err, err
    for text in mentions:
        assert text in err, (text, err)


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bad")
    garbage = root / "garbage.jpg"
    garbage.write_bytes(os.urandom(2048))
    folder = root / "a-folder.jpg"
    folder.mkdir()
    fifo = root / "fifo.jpg"
    os.mkfifo(fifo)
    huge = root / "huge.jpg"
    with open(huge, "wb") as f:           # sparse: 600 MB declared, nothing written
        f.truncate(600 * 2**20)
    return {"missing": root / "missing.jpg", "garbage": garbage, "folder": folder, "fifo": fifo, "huge": huge}


COMMANDS = {
    "describe": lambda x: ["describe", x],
    "match": lambda x: ["match", x, x],
    "db query": lambda x: ["db", "query", x, x],
    "db info": lambda x: ["db", "info", x],
    "relocalise": lambda x: ["relocalise", x, x, "--threshold", "0.5"],
    "loops": lambda x: ["loops", x],
    "eval folders": lambda x: ["eval", "folders", "--database", x, "--queries", x, "--tolerance", "0",
                               "--methods", "pixels", "--no-cache"],
    "config": lambda x: ["describe", x, "--config", x],
    "weights": lambda x: ["describe", x, "--weights", x],
}


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("kind", ["missing", "garbage", "folder", "fifo", "huge"])
def test_bad_input_gives_one_error_line(command, kind, bad_inputs, capsys):
    if command == "loops" and kind == "folder":
        pytest.skip("an empty folder is a valid (frameless) stream, tested in test_loops")
    rc = run_main(main, COMMANDS[command](bad_inputs[kind]))
    assert_one_error_line(rc, capsys.readouterr().err)


# -- db add ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def good_image(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("good") / "place.png"
    cv2.imwrite(str(path), np.random.default_rng(0).integers(0, 256, (60, 80, 3), dtype=np.uint8))
    return path


# an argument that names no image at all is refused before the map is touched
DB_ADD_IMAGE_ERRORS = {"missing": "no such file or folder", "folder": "a folder with no image files",
                       "fifo": "not a regular file (a FIFO or device?)"}


@pytest.mark.parametrize("kind", list(DB_ADD_IMAGE_ERRORS))
def test_db_add_refuses_an_argument_that_names_no_image(kind, bad_inputs, good_image, tmp_path, capsys):
    map_path = tmp_path / "map.npz"
    rc = run_main(main, ["db", "add", map_path, good_image, bad_inputs[kind]])
    assert_one_error_line(rc, capsys.readouterr().err, f"{bad_inputs[kind]}: {DB_ADD_IMAGE_ERRORS[kind]}")
    assert not map_path.exists()          # a typo must not save a map, not even of the good image


@pytest.mark.parametrize("kind", ["garbage", "huge"])
def test_db_add_skips_an_image_file_whose_content_is_bad(kind, bad_inputs, tmp_path, capsys):
    """The other side of the line: a file that exists but holds no usable image is skipped,
    warned about and listed (a batch of photos must survive one bad file)."""
    rc = run_main(main, ["db", "add", tmp_path / "map.npz", bad_inputs[kind]])
    captured = capsys.readouterr()
    assert rc == 0 and "error:" not in captured.err, captured.err
    assert f"warning: skipped {bad_inputs[kind]}" in captured.err
    assert "added 0 images, skipped 1" in captured.out


DB_ADD_MAP_ERRORS = {"garbage": "not a readable database file", "huge": "not a readable database file",
                     "folder": "a folder", "fifo": "not a regular file"}


@pytest.mark.parametrize("kind", list(DB_ADD_MAP_ERRORS))
def test_db_add_refuses_a_map_it_cannot_read_and_leaves_it_alone(kind, bad_inputs, good_image, capsys):
    before = os.stat(bad_inputs[kind])
    rc = run_main(main, ["db", "add", bad_inputs[kind], good_image])
    assert_one_error_line(rc, capsys.readouterr().err, f"{bad_inputs[kind]}: ", DB_ADD_MAP_ERRORS[kind])
    after = os.stat(bad_inputs[kind])
    assert (after.st_size, after.st_mtime_ns) == (before.st_size, before.st_mtime_ns)


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root reads files without read permission")
def test_db_add_refuses_a_map_without_read_permission(good_image, tmp_path, capsys):
    locked = tmp_path / "locked.npz"
    locked.write_bytes(b"PK")
    locked.chmod(0)
    rc = run_main(main, ["db", "add", locked, good_image])
    assert_one_error_line(rc, capsys.readouterr().err, f"{locked}: not a readable database file")


def test_db_add_refuses_a_map_path_under_a_file(bad_inputs, good_image, capsys):
    map_path = bad_inputs["garbage"] / "maps" / "map.npz"
    rc = run_main(main, ["db", "add", map_path, good_image])
    assert_one_error_line(rc, capsys.readouterr().err, f"{bad_inputs['garbage']} is a file, not a folder")


# --config of db add: every kind of bad file, and a file that is text but not TOML
DB_ADD_CONFIG_ERRORS = {"missing": "config file not found", "garbage": "not UTF-8 text", "folder": "is a folder",
                        "fifo": "is not a regular file", "huge": "more than the", "not_toml": "not valid TOML"}


@pytest.mark.parametrize("kind", list(DB_ADD_CONFIG_ERRORS))
def test_db_add_refuses_a_bad_config(kind, bad_inputs, good_image, tmp_path, capsys):
    config = bad_inputs.get(kind)
    if kind == "not_toml":
        config = tmp_path / "broken.toml"
        config.write_text("[matching\nshortlist = 5\n")
    map_path = tmp_path / "map.npz"
    rc = run_main(main, ["db", "add", map_path, good_image, "--config", config])
    assert_one_error_line(rc, capsys.readouterr().err, str(config), DB_ADD_CONFIG_ERRORS[kind])
    assert not map_path.exists()


# -- python -m eval.ablate ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ablation_files(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("ablate")
    grid = root / "grid.toml"
    grid.write_text('[base]\n"proposals.source" = "grid"\n')   # needs no BING files before the data
    not_toml = root / "not_toml.toml"
    not_toml.write_text('methods = ["landmarks"\n')
    return {"grid": grid, "not_toml": not_toml, "missing": root / "missing.toml", "nowhere": root / "nowhere"}


# case -> (arguments, given the ablation files and the bad inputs; what the error says)
ABLATE_CASES = {
    "missing ablation file": (lambda f, bad: [f["missing"], "--dataset", "gardens_point_mini"],
                              lambda f, bad: [f"ablation file not found: {f['missing']}"]),
    "ablation file not TOML": (lambda f, bad: [f["not_toml"], "--dataset", "gardens_point_mini"],
                               lambda f, bad: [f"{f['not_toml']}: not valid TOML"]),
    "ablation file a FIFO": (lambda f, bad: [bad["fifo"], "--dataset", "gardens_point_mini"],
                             lambda f, bad: [str(bad["fifo"]), "not a regular file"]),
    "missing data root": (lambda f, bad: [f["grid"], "--dataset", "gardens_point", "--data-root", f["nowhere"],
                                          "--no-download"],
                          lambda f, bad: [f"Gardens Point Walking is not under {f['nowhere']}"]),
    "data root a file": (lambda f, bad: [f["grid"], "--dataset", "gardens_point", "--data-root", bad["garbage"],
                                         "--no-download"],
                         lambda f, bad: [f"data root {bad['garbage']}", "is a file, not a folder"]),
    "missing mini folder": (lambda f, bad: [f["grid"], "--dataset", "gardens_point_mini", "--mini-dir", f["nowhere"]],
                            lambda f, bad: ["gardens_point_mini not found", str(f["nowhere"])]),
    "missing folders": (lambda f, bad: [f["grid"], "--dataset", "folders", "--database", f["nowhere"],
                                        "--queries", f["nowhere"], "--tolerance", "0"],
                        lambda f, bad: [f"folder {f['nowhere']}"]),
}


@pytest.mark.parametrize("case", list(ABLATE_CASES))
def test_ablate_with_bad_inputs_gives_one_error_line(case, ablation_files, bad_inputs, tmp_path, monkeypatch,
                                                     capsys):
    monkeypatch.setenv("LANDMARKS_NO_DOWNLOAD", "1")        # never reach for the network
    arguments, mentions = ABLATE_CASES[case]
    rc = run_main(ablate_main, [*arguments(ablation_files, bad_inputs), "--out", tmp_path / "out"])
    assert_one_error_line(rc, capsys.readouterr().err, *mentions(ablation_files, bad_inputs))
    assert not (tmp_path / "out").exists()                   # nothing ran


def test_ablate_refuses_an_out_path_that_is_a_file_before_running(ablation_files, bad_inputs, mini_dir, capsys):
    rc = run_main(ablate_main, [ablation_files["grid"], "--dataset", "gardens_point_mini", "--mini-dir", mini_dir,
                                "--no-cache", "--out", bad_inputs["garbage"]])
    assert_one_error_line(rc, capsys.readouterr().err, f"--out {bad_inputs['garbage']} is a file, not a folder")
