"""CLI fault tests: bad arguments, configs and files exit with code 2 and one clear line, never a
traceback; ``db add`` skips and lists corrupt files.

A few run ``python -m landmarks`` in a subprocess (the real entry point; each costs a few seconds
of importing torch); the rest call ``landmarks.cli.main`` in-process, which is the same code.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from calc_core import CalcEncoder
from calc_core.encoder import pack_weights
from landmarks import PlaceDatabase, PlaceRecognizer, ProposalConfig, RecognizerConfig
from landmarks.cli import main
from landmarks.proposals import BING_MODEL_FILES

from shared_data import BING_DIR, GP_MINI, HAVE_BING, REPO, SHARED, needs_bing  # noqa: E402


def run_cli(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    env = {**os.environ, "LANDMARKS_BING_DIR": str(BING_DIR),
           "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "landmarks", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def assert_clean_failure(rc: int, stderr: str, *mentions: str) -> None:
    """Exit code 2, no traceback, and one line starting with 'error:' (ours) or argparse's usage
    message whose error line names the culprit."""
    assert rc == 2, stderr
    assert "Traceback" not in stderr, stderr
    error_lines = [line for line in stderr.splitlines() if "error:" in line]
    assert len(error_lines) == 1, stderr
    line = error_lines[0]
    assert line.startswith("error:") or stderr.startswith("usage:"), stderr
    if line.startswith("error:"):
        assert len(stderr.strip().splitlines()) == 1, stderr  # our errors are a single line
    for m in mentions:
        assert m in line, (m, stderr)


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("cli")
    weights = root / "untrained.pt"
    torch.save(pack_weights(CalcEncoder.untrained(0).net, True, {}), weights)
    rng = np.random.default_rng(0)
    images = root / "images"
    images.mkdir()
    for i in range(3):
        pic = cv2.GaussianBlur(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8), (0, 0), 2)
        cv2.imwrite(str(images / f"place{i}.png"), pic)
    ok, jpeg = cv2.imencode(".jpg", pic)
    (images / "corrupt.jpg").write_bytes(jpeg.tobytes()[: len(jpeg) // 2])  # cut in half
    (images / "notes.txt").write_text("not an image; not even looked at")
    configs = {
        "unknown_key": "[proposals]\nn_landmarkz = 10\n",
        "wrong_type": "[proposals]\nn_landmarks = \"many\"\n",
        "bad_value": "[matching]\nfusion_weight = 3.0\n",
        "not_toml": "[proposals\nn_landmarks = 10\n",
        "small": "[proposals]\nn_landmarks = 8\n",
    }
    out = {"root": root, "weights": weights, "images": images, "image": images / "place0.png",
           "corrupt": images / "corrupt.jpg"}
    for name, text in configs.items():
        (root / f"{name}.toml").write_text(text)
        out[name] = root / f"{name}.toml"
    return out


def in_process(capsys, monkeypatch, *args: str) -> tuple[int, str, str]:
    monkeypatch.setenv("LANDMARKS_BING_DIR", str(BING_DIR))
    try:
        rc = main([str(a) for a in args])
    except SystemExit as exc:  # argparse
        rc = exc.code
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


# ----------------------------------------------------------------------------------------------
# subprocesses: the real entry point


def test_k_zero_is_a_usage_error(files):
    r = run_cli("db", "query", str(files["root"] / "db.npz"), str(files["image"]), "-k", "0")
    assert_clean_failure(r.returncode, r.stderr, "-k")


def test_config_with_unknown_key_names_it(files):
    r = run_cli("describe", str(files["image"]), "--weights", str(files["weights"]),
                "--config", str(files["unknown_key"]))
    assert_clean_failure(r.returncode, r.stderr, "n_landmarkz", str(files["unknown_key"]))
    assert "n_landmarks" in r.stderr  # it lists what is accepted


@needs_bing
def test_missing_image_file_names_it(files):
    missing = files["root"] / "no-such-picture.jpg"
    r = run_cli("describe", str(missing), "--weights", str(files["weights"]))
    assert_clean_failure(r.returncode, r.stderr, str(missing))


@needs_bing
def test_db_add_skips_warns_counts_and_lists_a_corrupt_file(files, tmp_path: Path):
    db_path = tmp_path / "places.npz"
    r = run_cli("db", "add", str(db_path), str(files["images"]), "--weights", str(files["weights"]),
                "--config", str(files["small"]))
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    warnings = [line for line in r.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and str(files["corrupt"]) in warnings[0], r.stderr
    assert "added 3 images, skipped 1" in r.stdout
    assert f"skipped: {files['corrupt']}" in r.stdout
    cfg = RecognizerConfig.from_toml(files["small"])
    cfg.proposals.bing_dir = str(BING_DIR)
    rec = PlaceRecognizer(cfg, encoder=CalcEncoder.from_file(files["weights"]))
    db = PlaceDatabase.load(db_path, rec)
    assert sorted(db.keys) == ["place0.png", "place1.png", "place2.png"]


# ----------------------------------------------------------------------------------------------
# in-process: the same main(), many more cases for the price of one import


@pytest.mark.parametrize("args,mention", [
    (["db", "query", "DB", "IMG", "--method", "magic"], "--method"),
    (["db", "query", "DB", "IMG", "-k", "-3"], "-k"),
    (["db", "query", "DB", "IMG", "-k", "two"], "-k"),
    (["relocalise", "DB", "IMG"], "--threshold"),
    (["relocalise", "DB", "IMG", "--threshold", "high"], "--threshold"),
    (["db", "add", "DB"], "images"),
    (["db", "add", "DB", "IMG", "--key", "colour"], "--key"),
    (["teleport"], "teleport"),
    (["db", "query", "DB", "IMG", "--k", "3"], "unrecognized arguments: --k 3"),
])
def test_bad_arguments_are_usage_errors(capsys, monkeypatch, files, args, mention):
    args = [str(files["root"] / "db.npz") if a == "DB" else str(files["image"]) if a == "IMG" else a
            for a in args]
    rc, out, err = in_process(capsys, monkeypatch, *args)
    assert_clean_failure(rc, err, mention)


def test_an_unknown_option_comes_with_its_commands_usage(capsys, monkeypatch, files):
    rc, out, err = in_process(capsys, monkeypatch, "db", "query", "DB", "IMG", "--k", "3")
    assert rc == 2 and err.startswith("usage: python -m landmarks db query")
    assert "landmarks db query: error: unrecognized arguments: --k 3" in err


def test_a_misspelt_flag_gets_the_nearest_of_its_commands_flags(capsys, monkeypatch, files):
    rc, out, err = in_process(capsys, monkeypatch, "loops", "FRAMES", "--treshold", "3", "--exclude-recnt=4")
    assert rc == 2 and "(did you mean --threshold or --exclude-recent?)" in err
    rc, out, err = in_process(capsys, monkeypatch, "eval", "gardens_point", "--pairs", "day_left:day_right")
    assert rc == 2 and "unrecognized arguments: --pairs day_left:day_right (did you mean --pair?)" in err
    rc, out, err = in_process(capsys, monkeypatch, "loops", "FRAMES", "--zzz")   # nothing near: no guess
    assert rc == 2 and err.rstrip().endswith("unrecognized arguments: --zzz")
    # argparse stops at the required flag the misspelt one was meant to be
    rc, out, err = in_process(capsys, monkeypatch, "relocalise", "MAP", "IMG", "--treshold", "3")
    assert rc == 2 and "required: --threshold (did you mean --threshold?)" in err
    rc, out, err = in_process(capsys, monkeypatch, "relocalise", "MAP", "IMG", "--method", "fusion")
    assert rc == 2 and err.rstrip().endswith("required: --threshold")   # a right flag is no misspelling


@pytest.mark.parametrize("config,mentions", [
    ("wrong_type", ["n_landmarks", "'many'", "int"]),
    ("bad_value", ["fusion_weight"]),
    ("not_toml", ["not valid TOML"]),
])
def test_bad_config_files(capsys, monkeypatch, files, config, mentions):
    rc, out, err = in_process(capsys, monkeypatch, "describe", files["image"], "--weights", files["weights"],
                              "--config", files[config])
    assert_clean_failure(rc, err, str(files[config]), *mentions)


def test_missing_config_file(capsys, monkeypatch, files):
    missing = files["root"] / "nope.toml"
    rc, out, err = in_process(capsys, monkeypatch, "describe", files["image"], "--config", missing)
    assert_clean_failure(rc, err, str(missing))


def test_missing_weights_file(capsys, monkeypatch, files, tmp_path: Path):
    absent = tmp_path / "absent.pt"
    rc, out, err = in_process(capsys, monkeypatch, "describe", files["image"], "--weights", absent)
    assert_clean_failure(rc, err, str(absent))


def test_junk_weights_file_fails_cleanly(capsys, monkeypatch, files, tmp_path: Path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"certainly not a torch file")
    rc, out, err = in_process(capsys, monkeypatch, "describe", files["image"], "--weights", junk)
    assert rc == 2 and "Traceback" not in err
    assert err.startswith("error: ") and str(junk) in err.splitlines()[0]


def test_junk_weights_file_error_is_one_line(capsys, monkeypatch, files, tmp_path: Path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"certainly not a torch file")
    rc, out, err = in_process(capsys, monkeypatch, "describe", files["image"], "--weights", junk)
    assert_clean_failure(rc, err, str(junk))
    assert "weights_only" not in err


@needs_bing
def test_unwritable_database_path(capsys, monkeypatch, files, tmp_path: Path):
    blocker = tmp_path / "a-file"
    blocker.write_text("a file where a folder should be")
    target = blocker / "db.npz"
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", target, files["image"],
                              "--weights", files["weights"], "--config", files["small"])
    assert_clean_failure(rc, err, str(blocker))


def test_bad_bing_dir(capsys, monkeypatch, files, tmp_path: Path):
    rc, out, err = in_process(capsys, monkeypatch, "describe", files["image"], "--weights", files["weights"],
                              "--bing-dir", tmp_path)
    assert rc == 2 and "Traceback" not in err and str(tmp_path) in err and "lacks ObjNess" in err
    rc, out, err = in_process(capsys, monkeypatch, "describe", files["image"], "--weights", files["weights"],
                              "--bing-dir", tmp_path / "models" / "bing")
    assert_clean_failure(rc, err, f"{tmp_path / 'models' / 'bing'}", "no such folder")
    (tmp_path / "bing.toml").write_text("")   # a file where the folder should be: said as such
    rc, out, err = in_process(capsys, monkeypatch, "describe", files["image"], "--weights", files["weights"],
                              "--bing-dir", tmp_path / "bing.toml")
    assert_clean_failure(rc, err, f"{tmp_path / 'bing.toml'}", "a file, not a folder")


@needs_bing
def test_corrupt_bing_model_file(capsys, monkeypatch, files, tmp_path: Path):
    import shutil

    for f in BING_DIR.glob("ObjNessB2W8*.yml.gz"):
        shutil.copy(f, tmp_path)
    bad = tmp_path / "ObjNessB2W8MAXBGR.wS1.yml.gz"
    bad.write_bytes(b"\x1f\x8b garbage")
    rc, out, err = in_process(capsys, monkeypatch, "describe", files["image"], "--weights", files["weights"],
                              "--bing-dir", tmp_path)
    assert_clean_failure(rc, err, str(bad))


@needs_bing
def test_corrupt_image_for_describe_and_query(capsys, monkeypatch, files, tmp_path: Path):
    rc, out, err = in_process(capsys, monkeypatch, "describe", files["corrupt"], "--weights", files["weights"])
    assert_clean_failure(rc, err, str(files["corrupt"]))
    db_path = tmp_path / "db.npz"
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, files["image"],
                              "--weights", files["weights"], "--config", files["small"])
    assert rc == 0, err
    rc, out, err = in_process(capsys, monkeypatch, "db", "query", db_path, files["corrupt"],
                              "--weights", files["weights"], "--config", files["small"])
    assert_clean_failure(rc, err, str(files["corrupt"]))


@needs_bing
def test_missing_corrupt_and_foreign_databases(capsys, monkeypatch, files, tmp_path: Path):
    missing = tmp_path / "none.npz"
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04 truncated zip")
    foreign = tmp_path / "foreign.npz"  # made with other encoder weights
    rec = PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid")),
                          encoder=CalcEncoder.untrained(1))
    PlaceDatabase(rec).save(foreign)
    for db_path, mention in ((missing, "no such"), (junk, "corrupt"), (foreign, "weights")):
        for cmd in (["db", "query", db_path, files["image"]], ["db", "info", db_path],
                    ["relocalise", db_path, files["image"], "--threshold", "0.5"]):
            rc, out, err = in_process(capsys, monkeypatch, *cmd, "--weights", files["weights"])
            if db_path == foreign and cmd[1] == "info":   # info shows how it was built, and the difference
                import json

                info = json.loads(out)
                assert rc == 0 and info["weights_hash"] == "untrained-seed1", err
                assert info["differs_from_recogniser"].startswith("CALC weights untrained-seed1 in the map, ")
                continue
            assert_clean_failure(rc, err, str(db_path), mention)
    # db add onto a corrupt file refuses too, and leaves it alone
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", junk, files["image"], "--weights", files["weights"])
    assert_clean_failure(rc, err, str(junk))
    assert junk.read_bytes() == b"PK\x03\x04 truncated zip"


@needs_bing
@pytest.mark.parametrize("out_name", ["no-such-folder/match.png", "match.unknown-extension"])
def test_match_out_that_cannot_be_written(capsys, monkeypatch, files, tmp_path: Path, out_name: str):
    out_path = tmp_path / out_name
    rc, out, err = in_process(capsys, monkeypatch, "match", files["image"], files["image"], "--out", out_path,
                              "--weights", files["weights"], "--config", files["small"])
    assert_clean_failure(rc, err, str(out_path))


@needs_bing
def test_describe_prints_json_with_one_line_per_box(capsys, monkeypatch, files):
    import json

    rc, out, err = in_process(capsys, monkeypatch, "describe", files["image"], "--weights", files["weights"])
    got = json.loads(out)
    assert rc == 0 and got["n_landmarks"] == len(got["boxes"]) > 0
    assert all(len(b) == 4 and b[0] < b[2] and b[1] < b[3] for b in got["boxes"])
    assert len(out.splitlines()) < len(got["boxes"]) + 20       # not four lines a box


@needs_bing
def test_happy_path_query_info_relocalise(capsys, monkeypatch, files, tmp_path: Path):
    db_path = tmp_path / "db.npz"
    common = ["--weights", files["weights"], "--config", files["small"]]
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, files["images"], *common)
    assert rc == 0 and "added 3 images, skipped 1" in out
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, files["image"], *common)
    assert rc == 2 and "1 key(s) already in" in err and "--skip-existing" in err     # nothing added
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, files["image"], "--skip-existing", *common)
    assert rc == 0 and "added 0 images, skipped 0, 1 already in the map" in out and "skipped:" not in out
    rc, out, err = in_process(capsys, monkeypatch, "db", "query", db_path, files["image"], "-k", "2", *common)
    assert rc == 0 and out.splitlines()[0].split()[1] == "place0.png" and len(out.splitlines()) == 2
    rc, out, err = in_process(capsys, monkeypatch, "db", "info", db_path, *common)
    assert rc == 0 and '"n_images": 3' in out and '"storage": "float16"' in out and '"file_mib"' in out
    rc, out, err = in_process(capsys, monkeypatch, "relocalise", db_path, files["image"], "--threshold", "0.5",
                              *common)
    assert rc == 0 and out.startswith("place0.png") and "warning" not in err
    scorings = []   # a miss scores the query once, not again to report the best
    score_images = PlaceDatabase.score_images
    monkeypatch.setattr(PlaceDatabase, "score_images", lambda *a, **kw: scorings.append(1) or score_images(*a, **kw))
    rc, out, err = in_process(capsys, monkeypatch, "relocalise", db_path, files["image"], "--threshold", "99",
                              *common)
    assert rc == 1 and re.fullmatch(r"no match at threshold 99.0 \(best: place0.png, score [0-9.]+\)\n", out)
    assert len(scorings) == 1
    # fusion z-scores over 3 images never exceed sqrt(2): a threshold above it is said to be out of reach
    assert "over the 3 images this query is compared with, so none exceeds 1.414: threshold 99.0 cannot be reached" in err
    best = float(re.search(r"score ([0-9.]+)", out).group(1))
    rc, out, err = in_process(capsys, monkeypatch, "relocalise", db_path, files["image"], "--threshold", "0.5",
                              *common)
    assert rc == 0 and f"score {best:.4f}" in out and len(scorings) == 2   # the best the miss named
    empty = tmp_path / "empty.npz"
    cfg = RecognizerConfig.from_toml(files["small"])
    cfg.proposals.bing_dir = str(BING_DIR)
    PlaceDatabase(PlaceRecognizer(cfg, encoder=CalcEncoder.from_file(files["weights"]))).save(empty)
    rc, out, err = in_process(capsys, monkeypatch, "relocalise", empty, files["image"], "--threshold", "0.5", *common)
    assert rc == 1 and out == "no match at threshold 0.5 (the map is empty)\n"
    rc, out, err = in_process(capsys, monkeypatch, "db", "query", empty, files["image"], *common)
    assert rc == 0 and "database is empty" in out


def test_db_info_shows_how_a_map_was_built_whatever_the_recogniser(capsys, monkeypatch, files, tmp_path: Path):
    """db info refused maps made with other weights, centring or whitening (e.g. with
    configs/realtime.toml), though it is how one finds out how a map was built, and it showed
    the recogniser's weights hash as the map's."""
    import json

    built = tmp_path / "built.toml"   # grid proposals (no BING), uncentred (as the realtime preset)
    built.write_text('precision = "fp32"\n[proposals]\nsource = "grid"\nn_landmarks = 8\n[crops]\ncentre = false\n')
    as_built = ["--weights", files["weights"], "--config", built]
    npz, sharded = tmp_path / "map.npz", tmp_path / "sharded"
    assert in_process(capsys, monkeypatch, "db", "add", npz, files["images"], *as_built)[0] == 0
    assert in_process(capsys, monkeypatch, "db", "shard", npz, sharded, "--shard-size", 2, *as_built)[0] == 0
    with np.load(npz, allow_pickle=False) as z:
        map_hash = json.loads(str(z["header"]))["weights_hash"]
    default_hash = PlaceRecognizer().weights_hash
    assert map_hash != default_hash
    for path in (npz, sharded):
        rc, out, err = in_process(capsys, monkeypatch, "db", "info", path)   # the default recogniser
        assert rc == 0, err
        info = json.loads(out)
        assert info["n_images"] == 3 and info["weights_hash"] == map_hash and info["storage"] == "float16"
        assert info["describing_config"]["proposals.n_landmarks"] == 8
        assert info["describing_config"]["crops.centre"] is False
        assert info["landmark_dim"] == 1064 and info["landmarks_whitened"] is False   # uncentred: unwhitened
        assert info["keys_head"] == ["place0.png", "place1.png", "place2.png"]
        assert info["differs_from_recogniser"].split("; ")[:5] == [
            f"CALC weights {map_hash} in the map, {default_hash} now", "[crops] centre = false in the map, true now",
            "landmark whitening off in the map, on now",   # the bundled crop weights carry one
            "proposals.source = 'grid' in the map, 'bing' now",
            f"proposals.n_landmarks = 8 in the map, {ProposalConfig().n_landmarks} now"]
        rc, out, err = in_process(capsys, monkeypatch, "db", "info", path, *as_built)
        assert rc == 0 and json.loads(out)["differs_from_recogniser"] is None, err


def test_db_info_reads_the_header_and_verify_still_checks_every_array(capsys, monkeypatch, files, tmp_path: Path):
    import json

    built = tmp_path / "built.toml"
    built.write_text('precision = "fp32"\n[proposals]\nsource = "grid"\nn_landmarks = 8\n')
    as_built = ["--weights", files["weights"], "--config", built]
    npz, sharded = tmp_path / "map.npz", tmp_path / "sharded"
    assert in_process(capsys, monkeypatch, "db", "add", npz, files["images"], *as_built)[0] == 0
    assert in_process(capsys, monkeypatch, "db", "shard", npz, sharded, *as_built)[0] == 0
    with np.load(npz, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["holistic"][1, 5] = np.nan                 # damage that only reading the arrays finds
    with open(npz, "wb") as f:
        np.savez(f, **arrays)
    landmarks = sharded / "shards" / "00000" / "landmarks.npy"
    data = bytearray(landmarks.read_bytes())
    data[-100] ^= 0x10                                # a bit flip: same size, other SHA-256
    landmarks.write_bytes(bytes(data))
    for path, damage in ((npz, "holistic contain NaN"), (sharded, "landmarks.npy: its SHA-256 differs")):
        rc, out, err = in_process(capsys, monkeypatch, "db", "info", path, *as_built)
        assert rc == 0 and json.loads(out)["n_images"] == 3, err
        assert "--verify" in json.loads(out)["verified"]
        rc, out, err = in_process(capsys, monkeypatch, "db", "info", path, "--verify", *as_built)
        assert_clean_failure(rc, err, str(path), damage)


def test_a_map_of_another_encoder_precision_is_used_with_a_warning(capsys, monkeypatch, files, tmp_path: Path):
    grid = '[proposals]\nsource = "grid"\nn_landmarks = 8\n'
    for precision in ("fp32", "bf16"):
        (tmp_path / f"{precision}.toml").write_text(f'precision = "{precision}"\n' + grid)
    common = ["--weights", files["weights"]]
    npz = tmp_path / "map.npz"
    assert in_process(capsys, monkeypatch, "db", "add", npz, files["images"], "--config", tmp_path / "fp32.toml",
                      *common)[0] == 0
    rc, out, err = in_process(capsys, monkeypatch, "db", "query", npz, files["image"], "-k", 1,
                              "--config", tmp_path / "bf16.toml", *common)
    assert rc == 0 and out.split()[1] == "place0.png", err
    assert err.startswith(f"warning: {npz}: the map's descriptors were computed at encoder precision fp32, the "
                          f"recogniser computes at bf16 (precision = 'bf16')") and len(err.splitlines()) == 1, err
    rc, out, err = in_process(capsys, monkeypatch, "db", "query", npz, files["image"], "-k", 1,
                              "--config", tmp_path / "fp32.toml", *common)
    assert rc == 0 and err == ""


@needs_bing
def test_int8_storage_from_the_config(capsys, monkeypatch, files, tmp_path: Path):
    config = tmp_path / "int8.toml"
    config.write_text('[proposals]\nn_landmarks = 8\n[matching]\nstorage = "int8"\n')
    db_path = tmp_path / "db8.npz"
    common = ["--weights", files["weights"], "--config", config]
    # int8 codes are unsigned: centred landmarks (the default) are refused, naming the fix
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, files["images"], *common)
    assert rc == 2 and "centre = false" in err and not db_path.exists()
    config.write_text('[proposals]\nn_landmarks = 8\n[crops]\ncentre = false\n[matching]\nstorage = "int8"\n')
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, files["images"], *common)
    assert rc == 0 and "added 3 images" in out
    rc, out, err = in_process(capsys, monkeypatch, "db", "info", db_path, *common)
    assert rc == 0 and '"storage": "int8"' in out
    # the file keeps its storage even when read with a float16 config (uncentred, as the file is)
    float16 = tmp_path / "float16.toml"
    float16.write_text('[proposals]\nn_landmarks = 8\n[crops]\ncentre = false\n')
    rc, out, err = in_process(capsys, monkeypatch, "db", "query", db_path, files["image"], "-k", "1",
                              "--weights", files["weights"], "--config", float16)
    assert rc == 0 and out.split()[1] == "place0.png"
    # a recogniser that centres its landmarks cannot query uncentred ones
    rc, out, err = in_process(capsys, monkeypatch, "db", "query", db_path, files["image"], "-k", "1",
                              "--weights", files["weights"], "--config", files["small"])
    assert rc == 2 and "centre = false" in err


@needs_bing
def test_db_add_keys_images_of_several_folders_by_folder(capsys, monkeypatch, files, tmp_path: Path):
    """0.jpg of two folders must not collide (it used to skip the second silently)."""
    import shutil

    for folder in ("night", "day"):
        (tmp_path / folder).mkdir()
        shutil.copy(files["image"], tmp_path / folder / "0.png")
    db_path = tmp_path / "db.npz"
    common = ["--weights", files["weights"], "--config", files["small"]]
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, tmp_path / "night", tmp_path / "day", *common)
    assert rc == 0 and "added 2 images" in out
    rc, out, err = in_process(capsys, monkeypatch, "db", "info", db_path, *common)
    assert '"night/0.png"' in out and '"day/0.png"' in out
    # adding one of the folders again keys it the way the map does: found, not added twice
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, tmp_path / "night", *common)
    assert rc == 2 and "already in" in err and "'night/0.png'" in err
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, tmp_path / "night", "--skip-existing", *common)
    assert rc == 0
    rc, out, err = in_process(capsys, monkeypatch, "db", "info", db_path, *common)
    assert '"n_images": 2' in out
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", tmp_path / "other.npz", tmp_path / "night",
                              tmp_path / "day", "--key", "name", *common)
    assert rc == 2 and "'0.png'" in err and "--key path" in err and not (tmp_path / "other.npz").exists()
    # one file named twice, the second time through a link with its name: no key style helps, none is suggested
    (tmp_path / "alias").mkdir()
    (tmp_path / "alias" / "0.png").symlink_to(tmp_path / "night" / "0.png")
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", tmp_path / "other.npz", tmp_path / "night" / "0.png",
                              tmp_path / "alias" / "0.png", "--key", "name", *common)
    assert_clean_failure(rc, err, f"the image {tmp_path / 'alias' / '0.png'} is given twice (as "
                                  f"{tmp_path / 'night' / '0.png'} too); name each image once")
    assert "--key" not in err and not (tmp_path / "other.npz").exists()
    shutil.rmtree(tmp_path / "alias")
    # files listed one by one from one folder keep their plain names, as from the folder itself
    shutil.copy(files["image"], tmp_path / "night" / "1.png")
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", tmp_path / "list.npz", tmp_path / "night" / "0.png",
                              tmp_path / "night" / "1.png", *common)
    assert rc == 0
    rc, out, err = in_process(capsys, monkeypatch, "db", "info", tmp_path / "list.npz", *common)
    assert '"0.png"' in out and '"1.png"' in out


def test_a_link_loop_among_the_images_is_skipped_by_name(capsys, monkeypatch, files, tmp_path: Path):
    """Listed (so later frames keep their places), then refused when read, like any bad file:
    not a traceback from resolving it while keying the images."""
    folder = tmp_path / "frames"
    folder.mkdir()
    shutil.copy(files["image"], folder / "1.png")
    (folder / "2.png").symlink_to(folder / "3.png")
    (folder / "3.png").symlink_to(folder / "2.png")
    common = ["--weights", files["weights"], "--config", files["small"]]
    for key in ("auto", "path"):
        rc, out, err = in_process(capsys, monkeypatch, "db", "add", tmp_path / f"{key}.npz", folder, "--key", key,
                                  *common)
        assert rc == 0 and "added 1 image, skipped 2" in out and "Traceback" not in err, err
        assert f"{folder / '2.png'}: cannot read file (Too many levels of symbolic links)" in err
    queries = tmp_path / "queries"
    queries.mkdir()
    for i in (1, 2, 3):
        shutil.copy(files["image"], queries / f"{i}.png")
    rc, out, err = in_process(capsys, monkeypatch, "eval", "folders", "--database", folder, "--queries", queries,
                              "--tolerance", "0", "--methods", "pixels", "--no-cache", "--out", tmp_path / "results")
    assert rc == 0 and "skipped 2" in out and "Traceback" not in err, err


@needs_bing
def test_interrupted_db_add_saves_what_was_described(capsys, monkeypatch, files, tmp_path: Path):
    from landmarks.recognizer import PlaceRecognizer

    real = PlaceRecognizer.describe_many
    calls = []

    def interrupt_on_third(self, items, on_error=None):   # files: corrupt.jpg (skipped), place0, place1, ...
        calls.append(items)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(self, items, on_error=on_error)

    monkeypatch.setattr(PlaceRecognizer, "describe_many", interrupt_on_third)
    db_path = tmp_path / "db.npz"
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, files["images"],
                              "--weights", files["weights"], "--config", files["small"])
    assert rc == 130 and "interrupted: saved the 1 image(s) described so far" in err
    assert "(2 not added; rerun with --skip-existing to add them)" in err   # 4 images: place0 added,
    # corrupt.jpg skipped, two never reached
    monkeypatch.setattr(PlaceRecognizer, "describe_many", real)
    rc, out, err = in_process(capsys, monkeypatch, "db", "info", db_path, "--weights", files["weights"],
                              "--config", files["small"])
    assert '"n_images": 1' in out


@pytest.fixture
def default_sigterm():
    """SIGTERM at its default action for the test, whatever an earlier test (Ray, say) left in
    this process: main() handles SIGTERM only then. The handler found is put back after."""
    import signal

    before = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    yield
    signal.signal(signal.SIGTERM, before)


def test_sigterm_stops_db_add_as_ctrl_c_does_and_db_build_says_how_to_resume(capsys, monkeypatch, files,
                                                                              tmp_path: Path, default_sigterm):
    """A container or service stop sends SIGTERM: db add keeps what it described (exit 143, the
    shell's code for it), db build says how to go on, and the handler is put back afterwards."""
    import signal

    from landmarks.recognizer import PlaceRecognizer

    real = PlaceRecognizer.describe_many
    calls = []

    def terminate_on_third(self, items, on_error=None):   # as above: place0 described, then the stop
        calls.append(items)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(self, items, on_error=on_error)

    monkeypatch.setattr(PlaceRecognizer, "describe_many", terminate_on_third)
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL   # default_sigterm's doing
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", tmp_path / "db.npz", files["images"],
                              "--weights", files["weights"], "--config", files["small"])
    assert rc == 143 and "interrupted: saved the 1 image(s) described so far" in err, err
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    import landmarks.build as build

    real_chunk, chunks = build.describe_chunk, []

    def terminate_on_second_chunk(recognizer, chunk):
        chunks.append(chunk)
        if len(chunks) == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return real_chunk(recognizer, chunk)

    monkeypatch.setattr(build, "describe_chunk", terminate_on_second_chunk)
    rc, out, err = in_process(capsys, monkeypatch, "db", "build", tmp_path / "built", files["images"],
                              "--weights", files["weights"], "--config", files["small"], "--shard-size", 1)
    assert rc == 143 and "the same command with --resume continues the build" in err, err
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    # an application that runs main() with a SIGTERM handler of its own keeps it, during and after
    def own(signum, frame):
        own.called = True

    own.called = False
    monkeypatch.setattr(build, "describe_chunk", real_chunk)
    during = []
    monkeypatch.setattr(PlaceRecognizer, "describe_many",
                        lambda self, items, on_error=None: during.append(signal.getsignal(signal.SIGTERM))
                        or real(self, items, on_error=on_error))
    signal.signal(signal.SIGTERM, own)
    try:
        rc, out, err = in_process(capsys, monkeypatch, "db", "add", tmp_path / "app.npz", files["images"],
                                  "--weights", files["weights"], "--config", files["small"])
        assert rc == 0 and during and all(h is own for h in during) and signal.getsignal(signal.SIGTERM) is own
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)   # default_sigterm puts back what the process had


def test_non_utf8_file_names_print_under_a_strict_utf8_stdout(tmp_path: Path):
    import os
    import subprocess
    import sys

    bad = os.path.join(os.fsencode(tmp_path), b"caf\xe9.jpg")      # Latin-1 bytes, not UTF-8
    with open(bad, "wb") as f:
        f.write(b"not an image")
    r = subprocess.run([sys.executable, "-m", "landmarks", "describe", bad], capture_output=True,
                       env={**os.environ, "PYTHONIOENCODING": "utf-8:strict"}, timeout=120)
    err = r.stderr.decode("utf-8", "replace")
    assert r.returncode == 2 and "Traceback" not in err and "caf\\udce9.jpg" in err


@pytest.mark.parametrize("existing, n_folders, mode", [
    ([], 1, "name"), ([], 2, "folder"),                       # a new map: by how many folders
    (["0.jpg", "1.jpg"], 2, "name"),                          # the map's style wins
    (["night/0.jpg"], 1, "folder"), (["/data/night/0.jpg"], 1, "path"), (["a\\b\\c.jpg"], 1, "path"),
    (["/0.jpg"], 1, "path"), (["C:\\0.jpg"], 1, "path"),        # absolute, though only one slash
    (["/data/night/0.jpg", "rel/night/1.jpg"], 1, "path"),    # path keys made before they were absolute
    (["0.jpg", "night/0.jpg"], 1, None), (["night/0.jpg", "/data/night/0.jpg"], 2, None),   # mixed: --key must say
])
def test_auto_keys_follow_the_map(existing, n_folders, mode):
    from landmarks.cli import auto_key_mode

    assert auto_key_mode(existing, n_folders) == mode


@needs_bing
def test_db_add_skips_and_lists_a_truncated_jpeg_with_skip_existing_too(capsys, monkeypatch, files, tmp_path: Path):
    frame = SHARED / "data" / "GardensPoint" / "day_left" / "Image000.jpg"
    if not frame.is_file():
        pytest.skip(f"no Gardens Point frame at {frame}")
    folder = tmp_path / "frames"
    folder.mkdir()
    data = frame.read_bytes()
    (folder / "a.jpg").write_bytes(data)
    (folder / "b.jpg").write_bytes(data[: len(data) // 2])
    real = cv2.imdecode

    def opencv4_imdecode(buf, flags):   # as OpenCV 4 does, a cut-off JPEG decodes (libjpeg only warns)
        image = real(buf, flags)
        return real(np.append(buf, np.array([0xFF, 0xD9], np.uint8)), flags) if image is None else image

    monkeypatch.setattr(cv2, "imdecode", opencv4_imdecode)
    db_path = tmp_path / "map.npz"
    common = ["--weights", files["weights"], "--config", files["small"]]
    for extra, said, status in (([], "added 1 image, skipped 1; 1 in", 0),   # nothing new went in: 2
                                (["--skip-existing"], "added 0 images, skipped 1, 1 already in the map; 1 in", 2)):
        rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, folder, *extra, *common)
        assert rc == status and said in out and f"skipped: {folder / 'b.jpg'}" in out, (out, err)
        assert f"warning: skipped {folder / 'b.jpg'}: truncated or damaged JPEG" in err


def _keys_of(capsys, monkeypatch, db_path, common) -> list[str]:
    import json

    rc, out, err = in_process(capsys, monkeypatch, "db", "info", db_path, *common)
    assert rc == 0, err
    return json.loads(out)["keys_head"]


@needs_bing
def test_path_keys_are_absolute_and_found_from_another_working_folder(capsys, monkeypatch, files, tmp_path: Path):
    """--key path used to store the path as typed: from another folder --skip-existing stored the images again."""
    import shutil

    day = tmp_path / "a" / "day"
    day.mkdir(parents=True)
    for i in range(3):
        shutil.copy(files["images"] / f"place{i}.png", day / f"{i}.png")
    db_path = tmp_path / "map.npz"
    common = ["--weights", files["weights"], "--config", files["small"]]
    monkeypatch.chdir(tmp_path)
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, "a/day/0.png", "a/day/../day/1.png",
                              "--key", "path", *common)
    assert rc == 0 and "added 2 images" in out, err
    assert _keys_of(capsys, monkeypatch, db_path, common) == [str(day.resolve() / "0.png"), str(day.resolve() / "1.png")]
    monkeypatch.chdir(tmp_path / "a")
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, "day/0.png", "day/1.png", "day/2.png",
                              "--skip-existing", *common)
    assert rc == 0 and "added 1 image, skipped 0, 2 already in the map; 3 in" in out, (out, err)
    assert _keys_of(capsys, monkeypatch, db_path, common)[2] == str(day.resolve() / "2.png")
    # the file's path counts whatever --key says: the same file is not stored again under its name
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, "day", "--key", "name", *common)
    assert rc == 2 and "3 key(s) already in" in err and repr(str(day.resolve() / "0.png")) in err
    # and it is said as the same files, not as other images that share their names
    assert "--skip-existing adds only the others" in err and "share those names" not in err


@needs_bing
def test_path_keys_of_maps_made_before_are_still_found(capsys, monkeypatch, files, tmp_path: Path):
    """A map whose path keys are relative (as db add wrote them before): from the same folder they are found."""
    import shutil

    cfg = RecognizerConfig.from_toml(files["small"])
    cfg.proposals.bing_dir = str(BING_DIR)
    rec = PlaceRecognizer(cfg, encoder=CalcEncoder.from_file(files["weights"]))
    (tmp_path / "a" / "day").mkdir(parents=True)
    for i in range(2):
        shutil.copy(files["images"] / f"place{i}.png", tmp_path / "a" / "day" / f"{i}.png")
    old = PlaceDatabase(rec)
    old.add("a/day/0.png", rec.describe(str(tmp_path / "a" / "day" / "0.png")))
    db_path = tmp_path / "old.npz"
    old.save(db_path)
    common = ["--weights", files["weights"], "--config", files["small"]]
    monkeypatch.chdir(tmp_path)
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, "a/day/0.png", "a/day/1.png",
                              "--skip-existing", *common)
    assert rc == 0 and "added 1 image, skipped 0, 1 already in the map; 2 in" in out, (out, err)
    assert _keys_of(capsys, monkeypatch, db_path, common) == ["a/day/0.png", str((tmp_path / "a" / "day" / "1.png").resolve())]


@needs_bing
def test_skip_existing_on_a_map_with_mixed_key_styles_asks_for_key(capsys, monkeypatch, files, tmp_path: Path):
    """A map keyed by name and by folder/name: --key auto fell back to path keys and stored the images again."""
    import shutil

    for folder in ("day", "night"):
        (tmp_path / folder).mkdir()
        for i in range(2):
            shutil.copy(files["images"] / f"place{i}.png", tmp_path / folder / f"{i}.png")
    db_path = tmp_path / "mixed.npz"
    common = ["--weights", files["weights"], "--config", files["small"]]
    assert in_process(capsys, monkeypatch, "db", "add", db_path, tmp_path / "day", *common)[0] == 0
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, tmp_path / "night", "--key", "folder", *common)
    assert rc == 0 and "added 2 images" in out, err
    before = db_path.read_bytes()
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, tmp_path / "night", "--skip-existing", *common)
    assert_clean_failure(rc, err, str(db_path), "several styles", "--key folder")
    assert db_path.read_bytes() == before
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, tmp_path / "night", "--skip-existing",
                              "--key", "folder", *common)
    assert rc == 0 and "added 0 images, skipped 0, 2 already in the map; 4 in" in out, (out, err)


@needs_bing
def test_same_file_names_in_another_folder_are_told_to_use_key_folder(capsys, monkeypatch, files, tmp_path: Path):
    """Other images with the names of stored ones: --skip-existing (the old advice) would add none of them."""
    import shutil

    for folder, first in (("day", 0), ("night", 1)):
        (tmp_path / folder).mkdir()
        for i in range(2):   # night/0.png is day/1.png's picture: other images under the same names
            shutil.copy(files["images"] / f"place{first + i}.png", tmp_path / folder / f"{i}.png")
    db_path = tmp_path / "day.npz"
    common = ["--weights", files["weights"], "--config", files["small"]]
    assert in_process(capsys, monkeypatch, "db", "add", db_path, tmp_path / "day", *common)[0] == 0
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", db_path, tmp_path / "night", *common)
    assert_clean_failure(rc, err, "2 key(s) already in", "file names", "--key folder")
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", tmp_path / "f.npz", tmp_path / "day", "--key", "folder",
                              *common)
    assert rc == 0, err
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", tmp_path / "f.npz", tmp_path / "day", *common)
    assert_clean_failure(rc, err, "2 key(s) already in", "folder/file names", "--key path")


@pytest.mark.parametrize("flag, value", [("--threshold", "nan"), ("--threshold", "inf"), ("--threshold", "-inf"),
                                         ("--threshold", "1e999")])
def test_relocalise_refuses_a_non_finite_threshold_before_any_work(capsys, monkeypatch, files, flag, value):
    """It used to load the map, describe the image, then end in a traceback with exit 1 (the 'no match' code)."""
    import landmarks.cli as cli

    monkeypatch.setattr(cli, "_recognizer", lambda args: pytest.fail("a recogniser was made"))
    rc, out, err = in_process(capsys, monkeypatch, "relocalise", files["root"] / "no-such-map.npz", files["image"],
                              f"{flag}={value}")
    assert_clean_failure(rc, err, "argument --threshold", "finite", repr(value))


@pytest.mark.parametrize("score, threshold, shown", [
    (3.124559, 3.1246, "3.12456"),          # the review's miss: "score 3.1246" at "threshold 3.1246"
    (3.1246, 3.1246, "3.1246"), (0.9, 99.0, "0.9000"), (1.0, 1.0, "1.0000"),
    (3.12455, 3.124549, "3.1246"),          # a hit may round up, never down below the threshold
    (0.50004, 0.50005, "0.5000"), (0.49996, 0.49995, "0.5000"), (0.50005, 0.50005, "0.50005"),
    (3.124599999999, 3.1246, "3.124599999999"),
])
def test_relocalise_prints_scores_that_compare_with_the_threshold_as_they_do(score, threshold, shown):
    from landmarks.cli import score_against

    assert score_against(score, threshold) == shown
    assert (float(shown) >= threshold) == (score >= threshold)


@needs_bing
def test_relocalise_near_the_threshold_does_not_print_a_miss_as_a_hit(capsys, monkeypatch, files, tmp_path: Path):
    db_path = tmp_path / "db.npz"
    common = ["--weights", files["weights"], "--config", files["small"]]
    assert in_process(capsys, monkeypatch, "db", "add", db_path, files["images"], *common)[0] == 0
    cfg = RecognizerConfig.from_toml(files["small"])
    cfg.proposals.bing_dir = str(BING_DIR)
    rec = PlaceRecognizer(cfg, encoder=CalcEncoder.from_file(files["weights"]))
    best = PlaceDatabase.load(db_path, rec).query(str(files["image"]), k=1)[0].score
    rounded = float(f"{best:.4f}")
    if rounded == best:
        pytest.skip(f"the best score {best!r} has 4 decimals")
    threshold = (best + rounded) / 2   # strictly between: 4 decimals compare with it the wrong way
    rc, out, err = in_process(capsys, monkeypatch, "relocalise", db_path, files["image"], "--threshold",
                              repr(threshold), *common)
    printed = float(re.search(r"score (\S+?)[)\s]", out).group(1))
    assert rc == (0 if best >= threshold else 1), (out, err)
    assert (printed >= threshold) == (best >= threshold), (best, threshold, out)


def test_k_zero_comes_with_db_querys_usage(capsys, monkeypatch, files):
    rc, out, err = in_process(capsys, monkeypatch, "db", "query", "DB", "IMG", "-k", "0")
    assert rc == 2 and err.startswith("usage: python -m landmarks db query")
    assert "landmarks db query: error: argument -k: must be >= 1, got 0" in err


@needs_bing
def test_keys_with_line_breaks_print_escaped_on_one_line(capsys, monkeypatch, files, tmp_path: Path):
    import json
    import shutil

    folder = tmp_path / "odd"
    folder.mkdir()
    shutil.copy(files["image"], folder / "new\nline.png")
    shutil.copy(files["images"] / "place1.png", folder / "tab\tand space.png")
    shutil.copy(files["images"] / "place2.png", folder / "plain café.png")
    db_path = tmp_path / "odd.npz"
    common = ["--weights", files["weights"], "--config", files["small"]]
    assert in_process(capsys, monkeypatch, "db", "add", db_path, folder, *common)[0] == 0
    rc, out, err = in_process(capsys, monkeypatch, "db", "query", db_path, folder / "new\nline.png", "-k", "3", *common)
    assert rc == 0 and len(out.splitlines()) == 3, out
    first = out.splitlines()[0].split("  ")
    assert first[1] == '"new\\nline.png"' and json.loads(first[1]) == "new\nline.png"
    assert any(line.split("  ")[1] == '"tab\\tand space.png"' for line in out.splitlines())
    assert any(line.split("  ")[1] == "plain café.png" for line in out.splitlines())   # printable: as it is
    rc, out, err = in_process(capsys, monkeypatch, "relocalise", db_path, folder / "new\nline.png",
                              "--threshold", "-1000", *common)
    assert rc == 0 and out.count("\n") == 1 and out.startswith('"new\\nline.png"  score ')
    rc, out, err = in_process(capsys, monkeypatch, "relocalise", db_path, folder / "new\nline.png",
                              "--threshold", "1000", *common)
    assert rc == 1 and out.count("\n") == 1 and '(best: "new\\nline.png", score ' in out


@needs_bing
def test_db_add_and_build_of_nothing_make_no_map_and_leave_a_map_untouched(capsys, monkeypatch, files,
                                                                           tmp_path: Path):
    """Every input skipped: db add wrote an empty map (exit 0), db build said "built" a map that did not exist."""
    common = ["--weights", files["weights"], "--config", files["small"]]
    for command, target, extra in (("add", tmp_path / "new.npz", []), ("add", tmp_path / "new_sharded", ["--sharded"]),
                                   ("build", tmp_path / "built", [])):
        rc, out, err = in_process(capsys, monkeypatch, "db", command, target, files["corrupt"], *extra, *common)
        assert rc == 2 and not target.exists(), (command, out, err)
        assert f"error: no map was {'built' if command == 'build' else 'made'} at {target}: none of the 1 image(s)" in err
        assert f"  skipped: {files['corrupt']}" in out and "added" not in out and "built" not in out
        assert [line for line in err.splitlines() if not line.startswith("warning: skipped")] == [err.splitlines()[-1]]
    # an existing map that gains nothing is not rewritten (same file, same time); that is an error
    # when an image failed (exit 2), not when every image was already there
    for name, extra in (("map.npz", []), ("map_sharded", ["--sharded"])):
        target = tmp_path / name
        assert in_process(capsys, monkeypatch, "db", "add", target, files["image"], *extra, *common)[0] == 0
        touched = target / "manifest.json" if target.is_dir() else target
        before = touched.stat()
        for images, flags, status in (([files["corrupt"]], [], 2), ([files["image"]], ["--skip-existing"], 0)):
            rc, out, err = in_process(capsys, monkeypatch, "db", "add", target, *images, *flags, *common)
            assert rc == status and "added 0 images" in out and f"; 1 in {target}" in out, (out, err)
            assert ("could be added" in err) == (status == 2), err
            after = touched.stat()
            assert (after.st_ino, after.st_mtime_ns, after.st_size) == (before.st_ino, before.st_mtime_ns, before.st_size)


@needs_bing
def test_match_out_with_a_very_wide_image_writes_a_jpeg_of_sane_width(capsys, monkeypatch, files, tmp_path: Path):
    """A 2000 x 3 image made a 360 x 240640 picture: 'cannot write ... (does its folder exist?)' for a .jpg."""
    wide = tmp_path / "thin.png"
    rng = np.random.default_rng(1)
    cv2.imwrite(str(wide), rng.integers(0, 256, (3, 2000, 3), dtype=np.uint8))
    out_path = tmp_path / "match.jpg"
    rc, out, err = in_process(capsys, monkeypatch, "match", files["image"], wide, "--out", out_path,
                              "--weights", files["weights"], "--config", files["small"])
    assert rc == 0 and f"wrote {out_path}" in out, err
    assert cv2.imread(str(out_path)).shape == (360, 480 + 1080, 3)   # 160 x 120 -> 480 wide; 2000 x 3 -> 1080


@needs_bing
def test_match_out_that_opencv_fails_to_write_says_why(capsys, monkeypatch, files, tmp_path: Path):
    monkeypatch.setattr(cv2, "imencode", lambda *a, **kw: (False, None))   # as for a picture too large for the format
    out_path = tmp_path / "match.jpg"
    rc, out, err = in_process(capsys, monkeypatch, "match", files["image"], files["image"], "--out", out_path,
                              "--weights", files["weights"], "--config", files["small"])
    assert_clean_failure(rc, err, f"cannot write {out_path}: OpenCV could not encode or store the 960 x 360 picture")
    assert not out_path.exists() and not list(tmp_path.glob("*.tmp*"))
    for name, said in (("no-such-folder/match.png", f"its folder {tmp_path / 'no-such-folder'} does not exist"),
                       ("match.unknown-extension", "OpenCV cannot write .unknown-extension pictures")):
        rc, out, err = in_process(capsys, monkeypatch, "match", files["image"], files["image"], "--out",
                                  tmp_path / name, "--weights", files["weights"], "--config", files["small"])
        assert_clean_failure(rc, err, f"cannot write {tmp_path / name}: {said}")


def test_a_reader_that_goes_away_ends_the_command_quietly(tmp_path, grid_fifty):
    """`describe IMG | head -1`: the pipe closes before the output is written."""
    import subprocess
    import sys

    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.random.default_rng(0).integers(0, 255, (120, 160), np.uint8))
    # grid proposals: no BING needed
    proc = subprocess.Popen([sys.executable, "-m", "landmarks", "describe", str(image), "--config",
                             str(grid_fifty)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            cwd=Path(__file__).resolve().parents[2])
    proc.stdout.close()                       # the reader is gone before anything is written
    err = proc.stderr.read().decode()
    assert proc.wait() == 141, err
    assert "Broken pipe" not in err and "Traceback" not in err and "Exception ignored" not in err, err


@needs_bing
def test_a_failed_match_out_keeps_the_picture_there_before(capsys, monkeypatch, files, tmp_path: Path):
    """OpenCV wrote straight onto --out: a full disk left no picture, or half of one. Now it is
    written as a map is saved: through a symlink to its target, keeping the file's permissions."""
    import errno

    import landmarks.database as database

    out_path = tmp_path / "match.png"
    out_path.write_bytes(b"the previous picture")

    def full_disk(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(database.os, "fsync", full_disk)
    args = ["match", files["image"], files["image"], "--weights", files["weights"], "--config", files["small"]]
    rc, out, err = in_process(capsys, monkeypatch, *args, "--out", out_path)
    assert_clean_failure(rc, err, f"cannot write {out_path}: No space left on device")
    assert out_path.read_bytes() == b"the previous picture" and sorted(tmp_path.iterdir()) == [out_path]
    monkeypatch.undo()
    out_path.chmod(0o600)
    link = tmp_path / "latest.png"
    link.symlink_to(out_path.name)
    rc, out, err = in_process(capsys, monkeypatch, *args, "--out", link)
    assert rc == 0 and link.is_symlink() and cv2.imread(str(out_path)) is not None, err
    assert out_path.stat().st_mode & 0o777 == 0o600


def test_a_match_out_folder_in_the_way_is_refused_before_describing(capsys, monkeypatch, files, tmp_path: Path):
    import landmarks.recognizer as recognizer

    monkeypatch.setattr(recognizer.PlaceRecognizer, "describe", lambda *a, **k: pytest.fail("described"))
    (tmp_path / "match.png").mkdir()
    rc, out, err = in_process(capsys, monkeypatch, "match", files["image"], files["image"], "--out",
                              tmp_path / "match.png", "--weights", files["weights"])
    assert_clean_failure(rc, err, f"cannot write {tmp_path / 'match.png'}: a folder is in the way")
    (tmp_path / "pictures").mkdir()   # a folder without an extension: the folder is the reason, not the name
    rc, out, err = in_process(capsys, monkeypatch, "match", files["image"], files["image"], "--out",
                              tmp_path / "pictures", "--weights", files["weights"])
    assert_clean_failure(rc, err, f"cannot write {tmp_path / 'pictures'}: a folder is in the way")


def test_match_out_never_replaces_an_input_image(capsys, monkeypatch, files, tmp_path: Path):
    import landmarks.recognizer as recognizer

    monkeypatch.setattr(recognizer.PlaceRecognizer, "describe", lambda *a, **k: pytest.fail("described"))
    photo = tmp_path / "photo.jpg"
    shutil.copy(files["image"], photo)
    before = photo.read_bytes()
    link = tmp_path / "link.jpg"
    link.symlink_to(photo)
    for out in (photo, link, tmp_path / "." / "photo.jpg"):   # the same file by another name too
        rc, _, err = in_process(capsys, monkeypatch, "match", files["image"], photo, "--out", out,
                                "--weights", files["weights"])
        assert_clean_failure(rc, err, f"--out {out}: is the input image {photo}; the picture would replace it")
    rc, _, err = in_process(capsys, monkeypatch, "match", files["image"], photo, "--out", f"{tmp_path}/pic.jpg/",
                            "--weights", files["weights"])
    assert_clean_failure(rc, err, "pic.jpg/: names a folder; give the picture's file")
    assert photo.read_bytes() == before and not (tmp_path / "pic.jpg").exists()


@pytest.mark.parametrize("args, mention", [
    (["db", "add", "{root}/m.npz", "{image}", "--shard-size", "3"], "--shard-size applies to sharded maps"),
    (["db", "build", "{root}/b", "{image}", "--workers", "7"], "--workers applies to --engine ray"),
    (["db", "build", "{root}/b", "{image}", "--address", "10.0.0.1:1234"], "--address applies to --engine ray"),
    (["describe", "{image}", "--weights", ""], "--weights: an empty path"),
    (["describe", "{image}", "--bing-dir", " "], "--bing-dir: an empty path"),
    (["describe", "{image}", "--config", ""], "--config: an empty path"),   # not "the defaults"
    (["match", "{image}", "{image}", "--out", ""], "--out: an empty path"),  # not "no picture"
])
def test_options_that_cannot_apply_are_refused_not_ignored(capsys, monkeypatch, files, tmp_path, args, mention):
    args = [a.format(root=tmp_path, image=files["image"]) for a in args]
    rc, out, err = in_process(capsys, monkeypatch, *args, *(["--weights", files["weights"]] if
                                                            "--weights" not in args else []))
    assert_clean_failure(rc, err, mention)
    assert [p for p in tmp_path.iterdir() if p.suffix != ".lock"] == []     # no map made


def test_a_loop_of_symbolic_links_as_the_map_is_one_line(capsys, monkeypatch, files, tmp_path: Path):
    loop = tmp_path / "loop.npz"
    loop.symlink_to(loop.name)
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", loop, files["image"], "--weights", files["weights"])
    assert_clean_failure(rc, err, f"{loop}: a loop of symbolic links")


def test_a_match_is_printed_in_words():
    from landmarks import Match
    from landmarks.cli import match_text

    assert match_text(Match("k", 2.1, "fusion", 22, 7, 0.31)) == "fusion, 22 mutual landmark matches, 7 consistent"
    assert match_text(Match("k", 0.2, "landmarks", 1)) == "landmarks, 1 mutual landmark match"   # not verified
    assert match_text(Match("k", 0.4, "holistic", 0)) == "holistic"
