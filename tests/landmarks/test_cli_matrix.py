"""Every subcommand x missing, invalid and oversized inputs: exit 2, one 'error:' line, no traceback.

Also ``db add`` (image arguments, the map, --config) and ``python -m eval.ablate`` (the ablation
file, the data, --out), each case checked against what its error line must say.
"""
import errno
import os
import re
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest

import landmarks.database
from calc_core.__main__ import main as calc_core_main
from calc_core.encoder import BUNDLED_WEIGHTS as BUNDLED
from eval.ablate import main as ablate_main
from eval.bench.__main__ import main as bench_main
from landmarks.cli import main


def run_main(entry, args) -> int:
    try:
        return entry([str(a) for a in args])
    except SystemExit as exc:           # argparse
        return exc.code


def assert_one_error_line(rc: int, err: str, *mentions: str) -> None:
    """Exit code 2, no traceback, one line starting with 'error:' (or argparse's 'PROG: error:'),
    and every mention in the message."""
    assert rc == 2, err
    assert "Traceback" not in err and err.count("error:") == 1, err
    assert re.search(r"^(python -m [\w.]+: )?error:", err, re.MULTILINE), err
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
    warned about and listed (a batch of photos must survive one bad file). With nothing else to
    add, no map is made (an error: a map of nothing is no map)."""
    rc = run_main(main, ["db", "add", tmp_path / "map.npz", bad_inputs[kind]])
    captured = capsys.readouterr()
    assert rc == 2 and [line for line in captured.err.splitlines() if line.startswith("error:")] == [
        f"error: no map was made at {tmp_path / 'map.npz'}: none of the 1 image(s) could be added (1 skipped, "
        f"listed on stdout)"], captured.err
    assert f"warning: skipped {bad_inputs[kind]}" in captured.err
    assert f"  skipped: {bad_inputs[kind]}" in captured.out and not (tmp_path / "map.npz").exists()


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


@pytest.mark.parametrize("command, name", [("add", "map.npz"), ("build", "map")])
def test_db_add_and_build_refuse_a_map_path_under_a_file(bad_inputs, good_image, capsys, command, name):
    map_path = bad_inputs["garbage"] / "maps" / name
    rc = run_main(main, ["db", command, map_path, good_image])
    assert_one_error_line(rc, capsys.readouterr().err, f"{bad_inputs['garbage']} is a file, not a folder")


# --config of db add: every kind of bad file, and a file that is text but not TOML
DB_ADD_CONFIG_ERRORS = {"missing": "config file not found", "garbage": "not UTF-8 text", "folder": "is a folder",
                        "fifo": "is not a regular file", "huge": "more than the", "not_toml": "not valid TOML",
                        "under_a_file": "cannot read it (Not a directory)", "empty": "--config: an empty path"}


@pytest.mark.parametrize("kind", list(DB_ADD_CONFIG_ERRORS))
def test_db_add_refuses_a_bad_config(kind, bad_inputs, good_image, tmp_path, capsys):
    config = {"under_a_file": bad_inputs["garbage"] / "landmarks.toml", "empty": ""}.get(kind, bad_inputs.get(kind))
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
    "missing weights": (lambda f, bad: [f["grid"], "--dataset", "gardens_point_mini", "--weights", f["missing"]],
                        lambda f, bad: [f"CALC weights file not found: {f['missing']}"]),
    "weights a FIFO": (lambda f, bad: [f["grid"], "--dataset", "gardens_point_mini", "--weights", bad["fifo"]],
                       lambda f, bad: [f"CALC weights {bad['fifo']}: not a regular file"]),
    "weights 600 MB": (lambda f, bad: [f["grid"], "--dataset", "gardens_point_mini", "--weights", bad["huge"]],
                       lambda f, bad: [f"CALC weights {bad['huge']}: 629,145,600 bytes, more than the"]),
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


# -- db add: the map cannot be written (tests run as root, whom a read-only folder does not stop,
# so the call that would fail is made to fail) ------------------------------------------------------
def _denied(*args, **kwargs):
    raise PermissionError(errno.EACCES, "Permission denied", "/maps/.map.npz.x1y2.tmp")


def _disk_full(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


MAP_WRITE_FAULTS = {   # what fails -> (object, attribute, replacement, what the error line says)
    "lock file": (landmarks.database.FileLock, "acquire", _denied, "cannot create its lock file"),
    "temp file": (tempfile, "mkstemp", _denied, "cannot save the map"),
    "full disk": (np, "savez", _disk_full, "cannot save the map"),
}


@pytest.mark.parametrize("fault", list(MAP_WRITE_FAULTS))
def test_db_add_that_cannot_write_the_map_names_the_map(fault, good_image, tmp_path, monkeypatch, capsys):
    config = tmp_path / "grid.toml"
    config.write_text('[proposals]\nsource = "grid"\nn_landmarks = 5\n')   # no BING needed
    map_path = tmp_path / "map.npz"
    assert run_main(main, ["db", "add", map_path, good_image, "--config", config]) == 0
    before = map_path.read_bytes()
    capsys.readouterr()
    owner, name, replacement, says = MAP_WRITE_FAULTS[fault]
    monkeypatch.setattr(owner, name, replacement)
    other = tmp_path / "other.png"
    other.write_bytes(good_image.read_bytes())
    rc = run_main(main, ["db", "add", map_path, other, "--config", config])
    err = capsys.readouterr().err
    reason = "No space left on device" if fault == "full disk" else "Permission denied"
    assert_one_error_line(rc, err, str(map_path), says, reason)
    assert "Errno" not in err and ".tmp" not in err, err    # what and where, not the hidden temp file
    assert map_path.read_bytes() == before
    assert not list(tmp_path.glob("*.tmp"))


# -- landmarks eval gardens_point / gardens_point_mini ---------------------------------------------
# case -> (arguments, given the mini folder, a missing path, an empty folder and the bad inputs; what the error says)
EVAL_CASES = {
    "gardens_point, missing data root": (
        lambda mini, nowhere, empty, bad: ["gardens_point", "--data-root", nowhere, "--no-download"],
        lambda mini, nowhere, empty, bad: [f"Gardens Point Walking is not under {nowhere}"]),
    "gardens_point, data root a file": (
        lambda mini, nowhere, empty, bad: ["gardens_point", "--data-root", bad["garbage"]],
        lambda mini, nowhere, empty, bad: [f"data root {bad['garbage']}", "is a file, not a folder"]),
    "gardens_point_mini, data root a file": (   # where the descriptor cache goes
        lambda mini, nowhere, empty, bad: ["gardens_point_mini", "--mini-dir", mini, "--data-root", bad["garbage"],
                                           "--methods", "pixels"],
        lambda mini, nowhere, empty, bad: [f"data root {bad['garbage']}", "is a file, not a folder"]),
    "gardens_point_mini, mini folder a file": (
        lambda mini, nowhere, empty, bad: ["gardens_point_mini", "--mini-dir", bad["garbage"]],
        lambda mini, nowhere, empty, bad: [f"gardens_point_mini not found at {bad['garbage']}"]),
    "gardens_point_mini, mini folder empty": (
        lambda mini, nowhere, empty, bad: ["gardens_point_mini", "--mini-dir", empty],
        lambda mini, nowhere, empty, bad: [f"gardens_point_mini not found at {empty}", "night/ and day/"]),
    "gardens_point_mini, missing mini folder, --no-download": (
        lambda mini, nowhere, empty, bad: ["gardens_point_mini", "--mini-dir", nowhere, "--no-download"],
        lambda mini, nowhere, empty, bad: [f"gardens_point_mini not found at {nowhere}"]),
}


@pytest.mark.parametrize("case", list(EVAL_CASES))
def test_eval_gardens_point_with_bad_inputs_gives_one_error_line(case, mini_dir, bad_inputs, tmp_path, monkeypatch,
                                                                 capsys):
    monkeypatch.setenv("LANDMARKS_NO_DOWNLOAD", "1")        # never reach for the network
    arguments, mentions = EVAL_CASES[case]
    paths = (mini_dir, tmp_path / "nowhere", tmp_path / "empty", bad_inputs)
    (tmp_path / "empty").mkdir()
    rc = run_main(main, ["eval", *arguments(*paths), "--out", tmp_path / "out"])
    assert_one_error_line(rc, capsys.readouterr().err, *mentions(*paths))
    assert not (tmp_path / "out").exists()


# -- python -m calc_core ---------------------------------------------------------------------------
@pytest.fixture
def calc_files(tmp_path, bad_inputs) -> dict[str, Path]:
    not_toml = tmp_path / "not_toml.toml"
    not_toml.write_text("[train\nlr = 1\n")
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("nonsense_option = 3\n")
    photos = tmp_path / "photos"
    photos.mkdir()
    config = tmp_path / "calc.toml"         # whiten reads its photo folder from here
    config.write_text(f'data_dir = "{photos}"\n')
    return {"missing.toml": tmp_path / "missing.toml", "not_toml": not_toml, "unknown": unknown, "config": config,
            "missing.pt": tmp_path / "missing.pt", "under a file": bad_inputs["garbage"] / "w.pt",
            "folder": tmp_path, "garbage": bad_inputs["garbage"], "fifo": bad_inputs["fifo"], "huge": bad_inputs["huge"]}


# case -> (arguments, given the files above; what the error says)
CALC_CORE_CASES = {
    "train, missing config": (lambda f: ["train", "--config", f["missing.toml"]],
                              lambda f: [f"config file not found: {f['missing.toml']}"]),
    "train, config not TOML": (lambda f: ["train", "--config", f["not_toml"]],
                               lambda f: [f"{f['not_toml']}: not valid TOML"]),
    "train, unknown option": (lambda f: ["train", "--config", f["unknown"]],
                              lambda f: [f"{f['unknown']}: unknown option(s) nonsense_option"]),
    "evaluate, missing weights": (lambda f: ["evaluate", f["missing.pt"], "--no-download"],
                                  lambda f: [f"cannot read CALC weights {f['missing.pt']}"]),
    "evaluate, weights not a weights file": (lambda f: ["evaluate", f["garbage"], "--no-download"],
                                             lambda f: [f"{f['garbage']}: not a readable CALC weights file"]),
    "evaluate, data root a file": (lambda f: ["evaluate", "--data-root", f["garbage"], "--no-download"],
                                   lambda f: [f"--data-root {f['garbage']}: is a file, not a folder"]),
    "evaluate, --json under a file": (lambda f: ["evaluate", "--json", f["under a file"], "--no-download"],
                                      lambda f: [f"--json {f['under a file']}: no folder {f['garbage']}"]),
    "whiten, missing weights": (lambda f: ["whiten", f["missing.pt"], "--out", f["folder"] / "w.pt",
                                           "--config", f["config"]],
                                lambda f: [f"cannot read CALC weights {f['missing.pt']}"]),
    "whiten, --out under a file": (lambda f: ["whiten", BUNDLED, "--out", f["under a file"], "--config", f["config"]],
                                   lambda f: [f"cannot write weights to {f['under a file']}", "is a file"]),
    "whiten, --out a file that is not weights": (lambda f: ["whiten", BUNDLED, "--out", f["garbage"],
                                                          "--config", f["config"]],
                                                 lambda f: [f"cannot write weights to {f['garbage']}: it exists "
                                                            "and is not a weights file"]),
    "power, missing weights": (lambda f: ["power", f["missing.pt"], "--power", "0.5", "--out", f["folder"] / "w.pt"],
                               lambda f: [f"cannot read CALC weights {f['missing.pt']}"]),
    "power, --out under a file": (lambda f: ["power", BUNDLED, "--power", "0.5", "--out", f["under a file"]],
                                  lambda f: [f"cannot write weights to {f['under a file']}", "is a file"]),
    "power, --out a folder": (lambda f: ["power", BUNDLED, "--power", "0.5", "--out", f["folder"]],
                              lambda f: [f"cannot write weights to {f['folder']}: it is a folder"]),
    "train, config a FIFO": (lambda f: ["train", "--config", f["fifo"]],
                             lambda f: [str(f["fifo"]), "not a regular file (a FIFO or device?)"]),
    "train, config 600 MB": (lambda f: ["train", "--config", f["huge"]],
                             lambda f: [str(f["huge"]), "629,145,600 bytes, more than the"]),
    "evaluate, weights a FIFO": (lambda f: ["evaluate", f["fifo"], "--no-download"],
                                 lambda f: [f"CALC weights {f['fifo']}: not a regular file (a FIFO or device?)"]),
    "evaluate, weights 600 MB": (lambda f: ["evaluate", f["huge"], "--no-download"],
                                 lambda f: [f"CALC weights {f['huge']}: 629,145,600 bytes, more than the"]),
    "power, weights a FIFO": (lambda f: ["power", f["fifo"], "--power", "0.5", "--out", f["folder"] / "w.pt"],
                              lambda f: [f"CALC weights {f['fifo']}: not a regular file"]),
    "export-onnx, missing weights": (lambda f: ["export-onnx", f["folder"] / "m.onnx", "--weights", f["missing.pt"]],
                                     lambda f: [f"cannot read CALC weights {f['missing.pt']}"]),
}


@pytest.mark.parametrize("case", list(CALC_CORE_CASES))
def test_calc_core_with_bad_inputs_gives_one_error_line(case, calc_files, capsys):
    arguments, mentions = CALC_CORE_CASES[case]
    rc = run_main(calc_core_main, arguments(calc_files))
    assert_one_error_line(rc, capsys.readouterr().err, *mentions(calc_files))
    assert not list(calc_files["folder"].glob("*.pt")) and not list(calc_files["folder"].glob("*.onnx"))


# -- python -m eval.bench --------------------------------------------------------------------------
BENCH_CASES = {   # case -> (arguments, given a missing folder and the bad inputs; what the error says)
    "unknown option": (lambda nowhere, bad: ["--bogus"], lambda nowhere, bad: ["unrecognized arguments: --bogus"]),
    "--threads 0": (lambda nowhere, bad: ["--threads", "0"], lambda nowhere, bad: ["--threads must be >= 1"]),
    "--json under a file": (lambda nowhere, bad: ["--json", bad["garbage"] / "b.json"],
                            lambda nowhere, bad: [f"--json {bad['garbage'] / 'b.json'}"]),
    "missing mini folder": (lambda nowhere, bad: ["--quick", "--mini-dir", nowhere],
                            lambda nowhere, bad: [f"gardens_point_mini not found at {nowhere}"]),
    "mini folder a file": (lambda nowhere, bad: ["--quick", "--mini-dir", bad["garbage"]],
                           lambda nowhere, bad: [f"gardens_point_mini not found at {bad['garbage']}"]),
    "--data-root a file": (lambda nowhere, bad: ["--quick", "--data-root", bad["garbage"]],
                           lambda nowhere, bad: [f"--data-root {bad['garbage']}: is a file, not a folder"]),
    "--data-root a FIFO": (lambda nowhere, bad: ["--quick", "--data-root", bad["fifo"]],
                           lambda nowhere, bad: [f"--data-root {bad['fifo']}: not a folder (a FIFO or device?)"]),
    "--data-root 600 MB": (lambda nowhere, bad: ["--quick", "--data-root", bad["huge"]],
                           lambda nowhere, bad: [f"--data-root {bad['huge']}: is a file, not a folder"]),
    "--train-dir a FIFO": (lambda nowhere, bad: ["--quick", "--train-dir", bad["fifo"]],
                           lambda nowhere, bad: [f"--train-dir {bad['fifo']}: not a folder (a FIFO or device?)"]),
    "--train-dir 600 MB": (lambda nowhere, bad: ["--quick", "--train-dir", bad["huge"]],
                           lambda nowhere, bad: [f"--train-dir {bad['huge']}: is a file, not a folder"]),
    "--json a FIFO": (lambda nowhere, bad: ["--quick", "--json", bad["fifo"]],
                      lambda nowhere, bad: [f"--json {bad['fifo']}: not a regular file (a FIFO or device?)"]),
    # an existing regular file is simply overwritten: the run gets as far as the missing data
    "--json 600 MB": (lambda nowhere, bad: ["--quick", "--json", bad["huge"], "--mini-dir", nowhere],
                      lambda nowhere, bad: [f"gardens_point_mini not found at {nowhere}"]),
}


@pytest.mark.parametrize("case", list(BENCH_CASES))
def test_bench_with_bad_inputs_gives_one_error_line(case, bad_inputs, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("LANDMARKS_NO_DOWNLOAD", "1")
    arguments, mentions = BENCH_CASES[case]
    rc = run_main(bench_main, arguments(tmp_path / "nowhere", bad_inputs))
    assert_one_error_line(rc, capsys.readouterr().err, *mentions(tmp_path / "nowhere", bad_inputs))


def test_bench_without_gardens_point_mini_gives_one_error_line(tmp_path, monkeypatch, capsys):
    """The data missing as the environment names it ($LANDMARKS_GP_MINI), not an option."""
    monkeypatch.setenv("LANDMARKS_NO_DOWNLOAD", "1")
    monkeypatch.setenv("LANDMARKS_GP_MINI", str(tmp_path / "nowhere"))
    rc = run_main(bench_main, ["--quick"])
    assert_one_error_line(rc, capsys.readouterr().err, f"gardens_point_mini not found at {tmp_path / 'nowhere'}")


# -- landmarks eval on a full disk: the file named in one line, no partial file left ---------------
def _partial_then_disk_full(path, *args, **kwargs):
    """What a full disk leaves: the file created (0 bytes), then ENOSPC."""
    Path(str(path)).write_bytes(b"")
    raise OSError(errno.ENOSPC, "No space left on device")


EVAL_WRITE_FAULTS = {   # what fails -> (object, attribute, the file the error line must name, relative to tmp_path)
    "descriptor cache": (np, "savez", "cache"),
    "results.json": (Path, "write_text", "out/results.json"),
}


@pytest.mark.parametrize("fault", list(EVAL_WRITE_FAULTS))
def test_eval_on_a_full_disk_names_the_file_and_leaves_no_partial_file(fault, mini_dir, tmp_path, monkeypatch,
                                                                       capsys):
    monkeypatch.setenv("LANDMARKS_NO_DOWNLOAD", "1")
    owner, name, names = EVAL_WRITE_FAULTS[fault]
    monkeypatch.setattr(owner, name, _partial_then_disk_full)
    rc = run_main(main, ["eval", "gardens_point_mini", "--mini-dir", mini_dir, "--methods", "pixels",
                         "--cache-dir", tmp_path / "cache", "--out", tmp_path / "out"])
    err = capsys.readouterr().err
    assert_one_error_line(rc, err, f"cannot write {tmp_path / names}", "No space left on device")
    assert "Errno" not in err, err
    partial = [p for p in tmp_path.rglob("*") if p.is_file() and (".tmp" in p.name or p.stat().st_size == 0)]
    assert not partial, partial


# -- a failed fetch: one error line, where to put the file by hand on the same line ---------------
def test_download_error_is_one_line_with_the_manual_path_and_hint():
    from landmarks.download import DownloadError

    err = DownloadError("m.bin", "https://example.org/m.bin", "/cache/m.bin", "timed out\n(after 3 tries)",
                        hint="or pass --model-dir")
    assert str(err) == ("could not fetch m.bin from https://example.org/m.bin: timed out; (after 3 tries); "
                        "put it by hand at /cache/m.bin; or pass --model-dir")


FETCH_FAILURES = {   # what cannot be fetched -> (module attribute with the URL, its replacement's file name,
    # arguments, where the message says the files go: all nine BING files in one folder, not the one that failed)
    "BING models": ("landmarks.proposals.BING_URL", "{name}", lambda img, tmp: ["describe", img],
                    "Put them in a folder and pass --bing-dir FOLDER"),
    "gardens_point_mini": ("eval.datasets.GP_MINI_URL", "{folder}/{name}",
                           lambda img, tmp: ["eval", "gardens_point_mini", "--data-root", tmp / "data",
                                             "--methods", "pixels", "--no-cache"], "put it by hand at"),
}


@pytest.mark.parametrize("what", list(FETCH_FAILURES))
def test_a_failed_fetch_prints_exactly_one_error_line(what, good_image, tmp_path, monkeypatch, capsys):
    """The README promises one line offline; the message used to span three."""
    monkeypatch.delenv("LANDMARKS_NO_DOWNLOAD", raising=False)
    monkeypatch.delenv("LANDMARKS_BING_DIR", raising=False)
    monkeypatch.delenv("LANDMARKS_GP_MINI", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    attribute, name, arguments, where = FETCH_FAILURES[what]
    monkeypatch.setattr(attribute, (tmp_path / "empty-mirror").as_uri() + "/" + name)
    # not found anywhere (../shared holds a copy), so it is fetched into the data root
    monkeypatch.setattr("eval.datasets.gp_mini_candidates", lambda root, data_root: [Path(data_root) / "gp_mini"])
    rc = run_main(main, arguments(good_image, tmp_path))
    err = capsys.readouterr().err
    assert_one_error_line(rc, err, "could not fetch", "empty-mirror", where)
    assert len(err.strip().splitlines()) == 1 and "put it by hand at" not in err.replace(where, ""), err


# -- --no-download / $LANDMARKS_NO_DOWNLOAD also forbid the BING model fetch ----------------------
def _no_network(*args, **kwargs):
    pytest.fail("tried to download although downloading is off")


BING_VETO_COMMANDS = {   # command -> (entry point, arguments given the mini folder and an ablation file)
    "landmarks eval": (main, lambda mini, grid: ["eval", "gardens_point_mini", "--mini-dir", mini,
                                                 "--methods", "landmarks", "--no-cache"]),
    "eval.ablate": (ablate_main, lambda mini, grid: [grid, "--dataset", "gardens_point_mini", "--mini-dir", mini,
                                                     "--no-cache"]),
}


@pytest.mark.parametrize("veto", ["--no-download", "LANDMARKS_NO_DOWNLOAD=1"])
@pytest.mark.parametrize("command", list(BING_VETO_COMMANDS))
def test_no_download_says_where_to_put_the_bing_files(command, veto, mini_dir, tmp_path, monkeypatch, capsys):
    import landmarks.download

    monkeypatch.delenv("LANDMARKS_BING_DIR", raising=False)
    monkeypatch.delenv("LANDMARKS_NO_DOWNLOAD", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))   # no BING files in the cache
    monkeypatch.setattr(landmarks.download, "download", _no_network)
    if veto.startswith("LANDMARKS"):
        monkeypatch.setenv("LANDMARKS_NO_DOWNLOAD", "1")
    grid = tmp_path / "bing.toml"
    grid.write_text('[base]\n"proposals.source" = "bing"\n')
    entry, arguments = BING_VETO_COMMANDS[command]
    rc = run_main(entry, [*arguments(mini_dir, grid), *(["--no-download"] if veto == "--no-download" else []),
                          "--out", tmp_path / "out"])
    assert_one_error_line(rc, capsys.readouterr().err, "BING model files", "--bing-dir FOLDER",
                          str(tmp_path / "xdg"))
