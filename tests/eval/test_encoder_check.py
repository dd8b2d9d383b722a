"""The real-data validation protocol for CALC decisions (eval.encoder_check, calc_core evaluate)."""
import json

import numpy as np
import pytest

from calc_core import CalcEncoder
from eval.encoder_check import (DEFAULT_DEV_DATA, Descriptor, HolisticSet, calc_descriptor, dev_data_root,
                                evaluate_descriptor, hog_descriptor_rows, load_real_sets, pixels_descriptor,
                                real_set_check)
from shared_data import SHARED

DEV_DATA = SHARED / "data"


def _set(n=4, seed=0):
    rng = np.random.default_rng(seed)
    images = [rng.integers(0, 256, (60, 80)).astype(np.uint8) for _ in range(n)]
    return HolisticSet("toy", "toy", images, [im.copy() for im in images], np.eye(n, dtype=bool))


def test_metrics_of_a_perfect_and_of_a_shifted_descriptor_by_hand():
    s = _set()
    ident = np.eye(4, dtype=np.float32)
    perfect = Descriptor("perfect", lambda s: (ident, ident))
    m = evaluate_descriptor(perfect, s)
    assert m == {"recall_at_1": 1.0, "auc": pytest.approx(1.0), "recall_at_100p": 1.0}
    # every query's best match is the next database image: nothing right
    shifted = Descriptor("shifted", lambda s: (ident, np.roll(ident, 1, axis=1)))
    assert evaluate_descriptor(shifted, s)["recall_at_1"] == 0.0


def test_identical_images_are_found_by_every_baseline_and_encoder():
    s = _set(5)
    for d in (calc_descriptor("untrained", CalcEncoder.untrained(0, precision="fp32")),
              hog_descriptor_rows(True), hog_descriptor_rows(False), pixels_descriptor()):
        assert evaluate_descriptor(d, s)["recall_at_1"] == 1.0, d.name


def test_prepared_images_are_computed_once_per_preprocessing():
    s = _set(2)
    a = s.prepared(True)
    assert s.prepared(True) is a and s.prepared(False) is not a
    assert a[0].shape == (2, 120, 160) and a[0].dtype == np.uint8


@pytest.fixture
def no_shared_data(monkeypatch, tmp_path):
    """A user's machine: no ../shared beside the checkout, no data settings, an empty cache
    (tmp_path/xdg). Returns the development-data root that does not exist."""
    import eval.datasets as ds
    import eval.encoder_check as ec

    for var in (ec.ENV_DEV_DATA, ds.ENV_DATA_ROOT, ds.ENV_GP_MINI, ds.ENV_NO_DOWNLOAD):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(ds, "REPO_ROOT", tmp_path / "checkout")
    monkeypatch.setattr(ec, "DEFAULT_DEV_DATA", tmp_path / "no-shared" / "data")
    return tmp_path / "no-shared" / "data"


def missing_set_lines(root, points_elsewhere="pass --data-root DIR, the folder that holds it"):
    return [f"real set {key} left out: no {folder}/ under {root} ({points_elsewhere})"
            for key, folder in (("gp_viewpoint", "GardensPoint"), ("gp_day_night", "GardensPoint"),
                                ("gp_both", "GardensPoint"), ("nordland_sw20", "nordland_sw20"),
                                ("gp_mini", "gardens_point_mini"))]


def test_the_real_sets_are_looked_for_where_the_option_then_the_variables_say(tmp_path, monkeypatch):
    monkeypatch.delenv("LANDMARKS_DEV_DATA", raising=False)
    monkeypatch.delenv("LANDMARKS_DATA_ROOT", raising=False)
    assert dev_data_root() == DEFAULT_DEV_DATA
    monkeypatch.setenv("LANDMARKS_DATA_ROOT", str(tmp_path / "data"))   # what the README exports
    assert dev_data_root() == tmp_path / "data"
    monkeypatch.setenv("LANDMARKS_DEV_DATA", str(tmp_path / "dev"))
    assert dev_data_root() == tmp_path / "dev"
    assert dev_data_root(tmp_path / "named") == tmp_path / "named"


def test_missing_sets_are_reported_and_left_out(tmp_path, no_shared_data):
    said = []
    assert load_real_sets(tmp_path, report=said.append) == []
    assert said == missing_set_lines(tmp_path)
    said.clear()
    assert real_set_check(tmp_path, report=said.append) is None      # what training is told
    assert said == missing_set_lines(tmp_path, "set real_data_root in the training config")
    with pytest.raises(ValueError, match="unknown real set"):
        load_real_sets(tmp_path, keys=("gp_everything",))


def test_a_set_that_is_there_but_incomplete_says_what_is_missing(tmp_path, no_shared_data):
    (tmp_path / "gardens_point_mini" / "night").mkdir(parents=True)   # day/ missing
    said = []
    assert load_real_sets(tmp_path, keys=("gp_mini",), report=said.append) == []
    assert len(said) == 1 and said[0].startswith("real set gp_mini left out: ")
    assert f"no gardens_point_mini/ under {tmp_path}" not in said[0] and "day" in said[0]


def fake_mini_mirror(mirror, monkeypatch):
    """A local stand-in for the VPR tutorial's sample folders (query/ = day, ref/ = night): ten
    small photos each, night a darker copy of day, with GP_MINI_FILES set to their checksums and
    GP_MINI_URL to this folder, so the real download code runs without the network."""
    import hashlib

    import cv2

    import eval.datasets as ds

    rng = np.random.default_rng(0)
    checksums = {}
    for i in range(10):
        day = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
        for ours, image in (("day", day), ("night", day // 3)):
            path = mirror / ds.GP_MINI_SOURCE_FOLDER[ours] / f"{i}.jpg"
            path.parent.mkdir(parents=True, exist_ok=True)
            assert cv2.imwrite(str(path), image)
            checksums[f"{ours}/{i}.jpg"] = hashlib.sha256(path.read_bytes()).hexdigest()
    monkeypatch.setattr(ds, "GP_MINI_FILES", checksums)
    monkeypatch.setattr(ds, "GP_MINI_URL", mirror.as_uri() + "/{folder}/{name}")
    return mirror


def test_evaluate_without_shared_data_fetches_the_mini_set_once_into_the_cache(tmp_path, no_shared_data,
                                                                               monkeypatch, capsys):
    import shutil

    from calc_core.__main__ import main

    mirror = fake_mini_mirror(tmp_path / "mirror", monkeypatch)
    config = tmp_path / "train.toml"
    config.write_text(f'data_dir = "{tmp_path / "no_photos"}"\n')
    out = tmp_path / "table.json"
    evaluate = ["evaluate", "--config", str(config), "--json", str(out)]
    assert main(evaluate) == 0
    lines = capsys.readouterr().out.splitlines()
    cache = tmp_path / "xdg" / "landmarks" / "gardens_point_mini"
    assert [line for line in lines if "left out" in line] == missing_set_lines(no_shared_data)[:4] + [
        f"synthetic check left out: training image folder not found: {tmp_path / 'no_photos'} "
        f"(set data_dir in {config} or pass --config FILE)"]
    assert f"real set gp_mini: not under {no_shared_data}, using {cache}" in lines
    assert sorted(p.name for p in (cache / "night").iterdir()) == [f"{i}.jpg" for i in range(10)]
    assert json.loads(out.read_text())["sets"] == {"gp_mini": {"title": "gardens_point_mini night -> day (10 pairs)",
                                                               "queries": 10, "database": 10}}
    shutil.rmtree(mirror)                                # offline now: the cached copy serves
    assert main(evaluate + ["--no-download"]) == 0
    assert json.loads(out.read_text())["sets"].keys() == {"gp_mini"}
    capsys.readouterr()


def test_evaluate_with_no_download_and_no_sets_says_what_to_do(tmp_path, no_shared_data, monkeypatch, capsys):
    from calc_core.__main__ import main

    fake_mini_mirror(tmp_path / "mirror", monkeypatch)   # there, but not to be fetched
    config = tmp_path / "train.toml"
    config.write_text(f'data_dir = "{tmp_path / "no_photos"}"\n')
    assert main(["evaluate", "--config", str(config), "--no-download"]) == 2
    captured = capsys.readouterr()
    assert [line for line in captured.out.splitlines() if "left out" in line][:5] == missing_set_lines(no_shared_data)
    assert captured.err == ("error: no evaluation set found: pass --data-root (the folder holding GardensPoint/, "
                            "nordland_sw20/, gardens_point_mini/), or drop --no-download to fetch gardens_point_mini\n")
    assert not (tmp_path / "xdg").exists()               # nothing fetched, no folder made


def test_evaluate_offline_says_so_in_one_line(tmp_path, no_shared_data, monkeypatch, capsys):
    import eval.datasets as ds
    from calc_core.__main__ import main

    monkeypatch.setattr(ds, "GP_MINI_URL", "http://127.0.0.1:9/{folder}/{name}")   # nothing listens
    config = tmp_path / "train.toml"
    config.write_text(f'data_dir = "{tmp_path / "no_photos"}"\n')
    assert main(["evaluate", "--config", str(config)]) == 2
    mini_line = [line for line in capsys.readouterr().out.splitlines() if line.startswith("real set gp_mini")]
    assert len(mini_line) == 1 and "left out: could not fetch gardens_point_mini (day/0.jpg of its 20 images)" in mini_line[0]
    assert mini_line[0].endswith("are you offline?) (pass --data-root DIR, the folder that holds it)")
    assert not (tmp_path / "xdg" / "landmarks" / "gardens_point_mini").exists()


@pytest.mark.parametrize("command", [["train"], ["whiten", "w.pt", "--out", "o.pt"]])
def test_commands_that_need_training_photos_name_the_option(tmp_path, capsys, command):
    from calc_core.__main__ import main

    config = tmp_path / "train.toml"
    config.write_text(f'data_dir = "{tmp_path / "no_photos"}"\n')
    assert main([*command, "--config", str(config)]) == 2
    assert capsys.readouterr().err == (f"error: training photos not found: no folder {tmp_path / 'no_photos'} "
                                       f"(set data_dir in {config} or pass --config FILE)\n")


@pytest.mark.skipif(not (DEV_DATA / "GardensPoint").is_dir() or not (DEV_DATA / "nordland_sw20").is_dir(),
                    reason=f"real development sets not found under {DEV_DATA}")
def test_the_real_sets_have_their_published_sizes():
    sets = {s.key: s for s in load_real_sets(DEV_DATA, keys=("gp_day_night", "nordland_sw20", "gp_mini"))}
    assert (sets["gp_day_night"].n_queries, len(sets["gp_day_night"].database)) == (200, 200)
    # +-2 frames: 5 true places per query away from the ends
    assert sets["gp_day_night"].ground_truth[100].sum() == 5
    assert (sets["nordland_sw20"].n_queries, len(sets["nordland_sw20"].database)) == (20, 54)
    assert sets["nordland_sw20"].ground_truth.sum() == 20
    assert sets["gp_mini"].n_queries == 10


def test_evaluate_command_writes_one_table_with_every_baseline(tmp_path, mini_dir, capsys):
    from calc_core.__main__ import main

    (tmp_path / "gardens_point_mini").symlink_to(mini_dir)
    out = tmp_path / "table.json"
    config = tmp_path / "train.toml"
    config.write_text(f'data_dir = "{tmp_path / "no_photos"}"\n')
    assert main(["evaluate", "--data-root", str(tmp_path), "--config", str(config), "--markdown",
                 "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "synthetic check left out" in text and "real set gp_viewpoint left out" in text
    assert "| descriptor | gp_mini (10 q) |" in text
    table = json.loads(out.read_text())
    assert table["sets"] == {"gp_mini": {"title": "gardens_point_mini night -> day (10 pairs)", "queries": 10,
                                         "database": 10}}
    names = list(table["results"])
    # both shipped files, the whole-image one (what the recogniser's holistic descriptor uses) first
    assert names[0].endswith("calc_holistic.pt") and names[1].endswith("calc_encoder.pt")
    # the untrained baseline is compared with the shipped file's preprocessing and holistic power
    assert "untrained (seed 0, equalize=True, holistic power 0.5)" in names
    assert {"HOG 3648-D (equalize=True)", "HOG 3648-D (equalize=False)"} <= set(names)
    assert any(n.startswith("raw pixels") for n in names)
    # every row after the first, query by query against it: the R@1 difference is what the queries
    # only one of the two gets right add up to
    assert f"R@1 query by query against {names[0]}" in text
    first = table["results"][names[0]]["gp_mini"]
    assert "paired_recall_at_1" not in first
    for name in names[1:]:
        row = table["results"][name]["gp_mini"]
        c = row["paired_recall_at_1"]
        assert c["only_this"] - c["only_other"] == round((row["recall_at_1"] - first["recall_at_1"]) * 10)
        assert 0 < c["p_value"] <= 1


def test_evaluate_command_names_a_bad_weights_file(tmp_path, capsys):
    from calc_core.__main__ import main

    bad = tmp_path / "w.pt"
    bad.write_bytes(b"not torch")
    (tmp_path / "data").mkdir()
    assert main(["evaluate", str(bad), "--data-root", str(tmp_path / "data")]) == 2
    assert "error:" in capsys.readouterr().err


def test_reading_and_describing_go_through_the_progress_bar(tmp_path, no_shared_data, monkeypatch):
    import cv2

    import eval.encoder_check as ec

    for folder in ("night", "day"):
        for i in range(2):
            (tmp_path / "gardens_point_mini" / folder).mkdir(parents=True, exist_ok=True)
            assert cv2.imwrite(str(tmp_path / "gardens_point_mini" / folder / f"{i}.jpg"),
                               np.full((24, 32), 40 * i + 60, np.uint8))
    labels = []
    monkeypatch.setattr(ec, "progress", lambda items, label, **kw: labels.append(label) or iter(items))
    (mini,) = load_real_sets(tmp_path, keys=("gp_mini",), report=lambda m: None)
    assert len(mini.database) == len(mini.queries) == 2
    hog_descriptor_rows(False).describe(mini)
    assert labels == ["reading gp_mini", "HOG of gp_mini", "HOG of gp_mini"]


def test_the_synthetic_check_takes_the_photos_training_held_out(tmp_path):
    """data_subsets limits the check, as it limits training: evaluate's synthetic column is the
    check the training log shows."""
    from dataclasses import replace

    import cv2
    import numpy as np

    from calc_core.data import split_images
    from calc_core.train import TrainConfig
    from eval.encoder_report import _synthetic_set

    rng = np.random.default_rng(0)
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        for k in range(10):
            cv2.imwrite(str(tmp_path / sub / f"{k}.png"), rng.integers(0, 256, (120, 160), dtype=np.uint8))
    cfg = replace(TrainConfig(), data_dir=str(tmp_path), held_out_fraction=0.3, data_subsets=("a",))
    held_a = split_images(tmp_path, 0.3, ("a",))[1]
    assert 0 < len(_synthetic_set(cfg, "x.toml").queries) == len(held_a) < len(split_images(tmp_path, 0.3)[1])
