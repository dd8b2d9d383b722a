"""The real-data validation protocol for CALC decisions (eval.encoder_check, calc_core evaluate)."""
import json

import numpy as np
import pytest

from calc_core import CalcEncoder
from eval.encoder_check import (REAL_SET_KEYS, Descriptor, HolisticSet, calc_descriptor, evaluate_descriptor,
                                hog_descriptor_rows, load_real_sets, pixels_descriptor)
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


def test_missing_sets_are_reported_and_left_out(tmp_path):
    said = []
    assert load_real_sets(tmp_path, report=said.append) == []
    assert len(said) == len(REAL_SET_KEYS) and all("left out" in m for m in said)
    with pytest.raises(ValueError, match="unknown real set"):
        load_real_sets(tmp_path, keys=("gp_everything",))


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
    assert names[0].endswith("calc_encoder.pt") and any(n.startswith("untrained") for n in names)
    assert {"HOG 3648-D (equalize=True)", "HOG 3648-D (equalize=False)"} <= set(names)
    assert any(n.startswith("raw pixels") for n in names)


def test_evaluate_command_names_a_bad_weights_file(tmp_path, capsys):
    from calc_core.__main__ import main

    bad = tmp_path / "w.pt"
    bad.write_bytes(b"not torch")
    (tmp_path / "data").mkdir()
    assert main(["evaluate", str(bad), "--data-root", str(tmp_path / "data")]) == 2
    assert "error:" in capsys.readouterr().err
