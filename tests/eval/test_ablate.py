"""Ablation runner: file parsing and validation, grid expansion, result reuse, one tiny real run."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from calc_core.config import ConfigError
from eval import ablate
from eval.ablate import Ablation, expand_grid, load_ablation, parse_ablation

REPO = Path(__file__).resolve().parents[2]


def write(tmp_path: Path, text: str, name: str = "abl.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_parse_and_expand_in_row_major_order(tmp_path):
    path = write(tmp_path, """
description = "two knobs"
methods = ["landmarks", "fusion"]
[base]
matching.shortlist = 0
[base.proposals]
source = "grid"
[grid]
"proposals.n_landmarks" = [10, 20]
crops.aspect = ["stretch", "expand"]
""", name="knobs.toml")
    ab = load_ablation(path)
    assert ab.name == "knobs"  # default: the file's stem
    assert ab.description == "two knobs"
    assert ab.methods == ["landmarks", "fusion"]
    assert ab.base == {"matching.shortlist": 0, "proposals.source": "grid"}
    assert ab.params == ["proposals.n_landmarks", "crops.aspect"]  # file order; bare dotted keys too
    assert ab.points() == [
        {"proposals.n_landmarks": 10, "crops.aspect": "stretch"},
        {"proposals.n_landmarks": 10, "crops.aspect": "expand"},
        {"proposals.n_landmarks": 20, "crops.aspect": "stretch"},
        {"proposals.n_landmarks": 20, "crops.aspect": "expand"},
    ]
    cfg = ab.config(ab.points()[3], weights="w.pt")
    assert (cfg.proposals.n_landmarks, cfg.crops.aspect, cfg.proposals.source) == (20, "expand", "grid")
    assert cfg.matching.shortlist == 0 and cfg.weights == "w.pt"
    assert cfg.matching.cross_check is True  # untouched options keep their defaults


def test_expand_grid_three_keys_and_empty():
    grid = {"a": [1, 2], "b": [True, False], "c": ["x"]}
    assert [tuple(p.values()) for p in expand_grid(grid)] == [
        (1, True, "x"), (1, False, "x"), (2, True, "x"), (2, False, "x")]
    assert expand_grid({}) == [{}]  # no grid: a single point (base only)
    ab = parse_ablation({"base": {"matching": {"shortlist": 0}}}, "x.toml", "solo")
    assert ab.points() == [{}] and ab.methods == ["landmarks"] and ab.name == "solo"


def test_weights_grid_wins_over_command_line():
    ab = parse_ablation({"grid": {"weights": ["a.pt", "b.pt"]}}, "w.toml")
    assert [c.weights for c in ab.configs(weights="cli.pt")] == ["a.pt", "b.pt"]
    ab = parse_ablation({"base": {"weights": "base.pt"}}, "w.toml")
    assert ab.configs(weights="cli.pt")[0].weights == "cli.pt"
    assert ab.configs()[0].weights == "base.pt"


@pytest.mark.parametrize("text, expected", [
    ('[grid]\n"proposals.n_landmark" = [10]', ["proposals.n_landmark", "n_landmarks"]),
    ('[grid]\n"match.cross_check" = [true]', ["match.cross_check", "matching"]),
    ('[base]\nmatching.shape_terms = false', ["[base]", "matching.shape_terms"]),
    ('[grid]\n"proposals.n_landmarks" = ["many"]', ["proposals.n_landmarks", "'many'", "int"]),
    ('[grid]\n"proposals.n_landmarks" = [0]', ["proposals.n_landmarks", "[1, 10000]"]),
    ('[grid]\n"crops.aspect" = ["squash"]', ["crops.aspect", "'squash'", "'stretch'"]),
    ('[grid]\n"matching.cross_check" = true', ["matching.cross_check", "list"]),
    ('[grid]\n"matching.cross_check" = []', ["matching.cross_check", "non-empty"]),
    ('[grid]\n"matching.cross_check" = [true, true]', ["matching.cross_check", "twice"]),
    ('[grid]\n"matching.fusion_weight" = [1, 1.0]', ["matching.fusion_weight", "twice"]),   # one number
    ('[grid]\n"proposals" = [1]', ["'proposals' is a section"]),
    ('[grid]\n"matching.method" = ["fusion"]', ["matching.method", "methods"]),
    ('methods = ["landmark"]', ["methods", "'landmark'"]),
    ('grid_ = 1', ["unknown key", "grid_"]),
    ('[base]\nproposals.seed = 1\n[grid]\n"proposals.seed" = [1, 2]', ["proposals.seed", "both"]),
    ('name = "a/b"', ["'name'"]),
    # 10 x 10 x 11 = 1,100 points, counted before any is built (10^7 once ran out of memory)
    ('[grid]\n"proposals.seed" = [%s]\n"proposals.n_landmarks" = [%s]\n"matching.fusion_weight" = [%s]'
     % (", ".join(map(str, range(10))), ", ".join(map(str, range(10, 20))), ", ".join(str(i / 10) for i in range(11))),
     ["1,100 points", "at most 1,000"]),
])
def test_bad_files_name_file_and_option(tmp_path, text, expected):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_ablation(path)
    msg = str(info.value)
    assert str(path) in msg
    for part in expected:
        assert part in msg, msg


def test_command_line_error_exits_2_without_traceback(tmp_path, capsys):
    path = write(tmp_path, '[grid]\n"proposals.n_landmark" = [10, 25]')
    rc = ablate.main([str(path), "--dataset", "gardens_point_mini", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "proposals.n_landmark" in err and str(path) in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()
    rc = ablate.main([str(tmp_path / "missing.toml"), "--dataset", "gardens_point_mini", "--out", str(tmp_path)])
    assert rc == 2 and "not found" in capsys.readouterr().err
    for flag in ("--out", "--weights", "--cache-dir"):   # an unset variable: not the current folder or the default
        argv = [str(path), "--dataset", "gardens_point_mini", "--out", str(tmp_path / "out"), flag, ""]
        assert ablate.main(argv) == 2 and f"error: {flag}: an empty path" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_shipped_ablations_parse_and_are_exhaustive():
    files = sorted((REPO / "configs" / "ablations").glob("*.toml"))
    names = {f.stem for f in files}
    assert {"n_landmarks", "cross_check", "shape_term", "proposals", "crops", "method", "shortlist"} <= names
    for f in files:
        ab = load_ablation(f)
        assert ab.name == f.stem
        shortlists = [c.matching.shortlist for c in ab.configs()]
        if ab.name == "shortlist":     # the one that varies it, against exhaustive (0) as its baseline
            assert shortlists[0] == 0 and shortlists == sorted(set(shortlists)) and len(shortlists) > 2
        elif ab.name == "fusion_moments":   # what fusion's z-scores cost the default two-stage query
            assert shortlists == [0, 0, 100, 100]
        elif ab.name == "shortlist_mean":   # K 100 against 500, crossed with the fusion rule
            assert shortlists == [100, 100, 500, 500]
        elif ab.name in ("fusion_confidence", "fusion_confidence_mean", "match_baseline_two_stage"):   # two-stage, as the default
            assert set(shortlists) == {100}
        else:
            assert set(shortlists) == {0}


def test_result_reuse_keys():
    from landmarks.config import RecognizerConfig

    def key(method, **matching):
        return ablate._result_key(method, RecognizerConfig.from_dict({"matching": matching}), "h")

    assert key("holistic", cross_check=True) == key("holistic", cross_check=False)
    assert key("hog", shape_term=True) == key("hog", shape_term=False)
    assert key("landmarks", fusion_weight=0.25) == key("landmarks", fusion_weight=0.75)
    assert key("fusion", fusion_weight=0.25) != key("fusion", fusion_weight=0.75)
    assert key("landmarks", cross_check=True) != key("landmarks", cross_check=False)
    cfg = RecognizerConfig.from_dict({"proposals": {"n_landmarks": 10}})
    assert ablate._result_key("landmarks", cfg, "h") != key("landmarks")
    assert ablate._result_key("holistic", cfg, "h") == key("holistic")
    assert ablate._result_key("holistic", cfg, "other") != key("holistic")
    unverified = RecognizerConfig.from_dict({"verification": {"enabled": False}})
    for method in ("landmarks", "fusion"):
        assert ablate._result_key(method, unverified, "h") != key(method)
    assert ablate._result_key("holistic", unverified, "h") == key("holistic")


@pytest.fixture
def untrained_weights(tmp_path) -> Path:
    import torch

    from calc_core import CalcEncoder
    from calc_core.encoder import pack_weights

    path = tmp_path / "untrained.pt"
    torch.save(pack_weights(CalcEncoder.untrained(0).net, True, {}), path)
    return path


def test_end_to_end_on_gardens_point_mini(tmp_path, mini_dir, untrained_weights, capsys):
    """Two points differing only in a matching option: the images are described once."""
    path = write(tmp_path, """
name = "tiny"
description = "cross-check, grid boxes"
methods = ["landmarks", "holistic"]
[base]
proposals.source = "grid"
proposals.n_landmarks = 6
matching.shortlist = 0
[grid]
"matching.cross_check" = [true, false]
""")
    small = tmp_path / "mini4"  # four of the ten places keep the test short on a busy machine
    for split in ("night", "day"):
        (small / split).mkdir(parents=True)
        for f in sorted((mini_dir / split).iterdir(), key=lambda f: f.name)[:4]:
            (small / split / f.name).symlink_to(f.resolve())
    out, cache = tmp_path / "out", tmp_path / "cache"
    rc = ablate.main([str(path), "--dataset", "gardens_point_mini", "--mini-dir", str(small),
                      "--weights", str(untrained_weights), "--out", str(out), "--cache-dir", str(cache)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "cross_check" in captured.out and "holistic*" in captured.out
    assert "R@1 query by query against the first point" in captured.out

    with (out / "tiny.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["point", "matching.cross_check", "method", "auc", "recall_at_100p", "recall_at_1",
                             "recall_at_5", "recall_at_10", "extract_ms_per_image", "query_ms",
                             "holistic_fallback_rate", "reused"]
    assert [(r["point"], r["matching.cross_check"], r["method"], r["reused"]) for r in rows] == [
        ("0", "true", "landmarks", "false"), ("0", "true", "holistic", "false"),
        ("1", "false", "landmarks", "false"), ("1", "false", "holistic", "true")]
    for r in rows:
        for k in ("auc", "recall_at_100p", "recall_at_1", "recall_at_5", "recall_at_10"):
            assert 0.0 <= float(r[k]) <= 1.0
        assert float(r["recall_at_1"]) <= float(r["recall_at_5"]) <= float(r["recall_at_10"])
    assert rows[1]["auc"] == rows[3]["auc"]
    assert (out / "tiny.png").stat().st_size > 5000
    meta = json.loads((out / "tiny.json").read_text())
    assert meta["n_queries"] == 4 and meta["n_database"] == 4 and len(meta["rows"]) == 4
    assert meta["rows"][2]["config"]["matching"]["cross_check"] is False
    # one cached file per split for landmarks and for holistic: the second point described nothing
    assert len(list(cache.glob("*.npz"))) == 4


def test_landmarks_and_fusion_share_one_cache_file(tmp_path, capsys):
    """A grid point that evaluates only fusion finds the descriptions an earlier point's
    landmarks method wrote (the ablation runner relies on it across evaluate() calls)."""
    from types import SimpleNamespace

    import numpy as np

    from eval.run import describe_cached
    from landmarks.config import RecognizerConfig

    encoder = SimpleNamespace(precision="fp32")
    recognizer = SimpleNamespace(config=RecognizerConfig(), weights_hash="h+g", encoder=encoder, holistic_encoder=encoder,
                                 whitens_landmarks=True)
    image = tmp_path / "0.png"
    image.write_bytes(b"x")
    calls = []

    def method(name):
        def describe(images):
            calls.append(name)
            return np.ones((len(images), 3), np.float32)
        return SimpleNamespace(name=name, describe=describe)

    first, _, _ = describe_cached(method("landmarks"), recognizer, [None], [image], "d", "queries", tmp_path, {})
    again, _, _ = describe_cached(method("fusion"), recognizer, [None], [image], "d", "queries", tmp_path, {})
    assert calls == ["landmarks"] and np.array_equal(first, again)
    # the minutes a large set takes the first time are announced, once, on stderr; a cache hit is silent
    assert capsys.readouterr().err == "d queries: describing 1 image (landmarks); cached for later runs\n"


def test_relative_paths_in_an_ablation_file_are_read_from_its_folder(tmp_path, monkeypatch):
    from eval.ablate import load_ablation

    folder = tmp_path / "grids"
    folder.mkdir()
    (folder / "w.toml").write_text('[base]\n"proposals.bing_dir" = "bing"\n'
                                   '[grid]\nweights = ["a.pt", "/abs/b.pt"]\n')
    monkeypatch.chdir(tmp_path.parent)
    ab = load_ablation(f"{tmp_path.name}/grids/w.toml")
    assert [c.weights for c in ab.configs()] == [str(folder / "a.pt"), "/abs/b.pt"]
    assert ab.configs()[0].proposals.bing_dir == str(folder / "bing")
    # --weights and --bing-dir from the command line stay relative to the current folder
    (folder / "n.toml").write_text('[grid]\n"proposals.n_landmarks" = [10, 20]\n')
    cfg = load_ablation(folder / "n.toml").config({"proposals.n_landmarks": 10}, weights="cli.pt", bing_dir="b")
    assert (cfg.weights, cfg.proposals.bing_dir) == ("cli.pt", "b")


def tiny_folders(root: Path, unmatched: int = 0) -> list[str]:
    """db/ and q/ with three distinct images each (query i is database i), and ``unmatched``
    more queries in other/ whose places are not in the database; the dataset arguments."""
    import cv2
    import numpy as np

    for sub in ("db", "q", "other"):
        (root / sub).mkdir(parents=True)
    for i in range(3 + unmatched):
        image = np.zeros((48, 64, 3), np.uint8)
        image[:, 12 * i:12 * i + 12] = 255
        if i < 3:
            cv2.imwrite(str(root / "db" / f"{i}.png"), image)
        cv2.imwrite(str(root / ("q" if i < 3 else "other") / f"{i}.png"), image)
    args = ["--dataset", "folders", "--database", str(root / "db"), "--queries", str(root / "q"), "--tolerance", "0"]
    return args + (["--unmatched-queries", str(root / "other")] if unmatched else [])


PIXELS = 'methods = ["pixels"]\n[base]\nproposals.source = "grid"\n'


def test_bad_weights_and_an_unmakeable_out_are_found_before_the_first_point(tmp_path, capsys):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not weights" * 100)
    args = tiny_folders(tmp_path / "data")
    shipped = REPO / "calc_core" / "weights" / "calc_encoder.pt"
    bad = write(tmp_path, f'methods = ["pixels"]\n[grid]\nweights = ["{shipped}", "{garbage}"]\n', name="w.toml")
    rc = ablate.main([str(bad), *args, "--out", str(tmp_path / "out"), "--no-cache"])
    err = capsys.readouterr().err
    assert rc == 2 and str(garbage) in err and "[1/2]" not in err and "Traceback" not in err
    (tmp_path / "a_file").write_text("x")
    seeds = write(tmp_path, PIXELS + '[grid]\n"proposals.seed" = [0, 1]\n')
    rc = ablate.main([str(seeds), *args, "--out", str(tmp_path / "a_file" / "sub"), "--no-cache"])
    err = capsys.readouterr().err
    assert rc == 2 and "--out" in err and "[1/2]" not in err and "Traceback" not in err


def test_an_interrupted_ablation_writes_the_points_that_finished(tmp_path, monkeypatch, capsys):
    path = write(tmp_path, PIXELS + '[grid]\n"proposals.seed" = [0, 1, 2]\n', name="seeds.toml")
    real, calls = ablate.evaluate, []

    def evaluate_then_ctrl_c(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(ablate, "evaluate", evaluate_then_ctrl_c)
    # pixels cannot depend on the seed: reuse would skip evaluate, so each point must differ for it
    monkeypatch.setattr(ablate, "_result_key", lambda method, cfg, h: f"{method}:{cfg.proposals.seed}")
    out = tmp_path / "out"
    rc = ablate.main([str(path), *tiny_folders(tmp_path / "data"), "--out", str(out), "--no-cache"])
    captured = capsys.readouterr()
    assert rc == 130 and "interrupted after 1 of 3 points" in captured.err and "Traceback" not in captured.err
    with (out / "seeds.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["point"], r["proposals.seed"], r["recall_at_1"]) for r in rows] == [("0", "0", "1")]
    assert json.loads((out / "seeds.json").read_text())["interrupted"] == "after 1 of 3 points"


def test_unmatched_queries_are_reported_in_the_table_csv_and_json(tmp_path, capsys):
    path = write(tmp_path, PIXELS, name="open.toml")
    out = tmp_path / "out"
    rc = ablate.main([str(path), *tiny_folders(tmp_path / "data", unmatched=2), "--out", str(out), "--no-cache"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    # each matched query finds its own image, so the relocaliser recalls all three; the table,
    # the CSV and the JSON agree on how many of the two unmatched ones it accepted
    assert "open set: 2 queries without a true match" in captured.out
    with (out / "open.csv").open() as f:
        row = next(csv.DictReader(f))
    meta = json.loads((out / "open.json").read_text())["rows"][0]["open_set"]
    assert meta["n_unmatched"] == 2 and int(row["unmatched_accepted"]) == meta["unmatched_accepted"]
    assert float(row["open_set_recall"]) == pytest.approx(meta["recall"]) and meta["recall"] == 1.0


def test_each_point_is_compared_with_the_first_query_by_query(tmp_path):
    """R@1 differences of a few queries are often chance: the table and the JSON count the
    queries each point wins and loses against the first point of the same method."""
    metrics = {k: 0.5 for k in ablate.METRICS} | {"extract_ms_per_image": 1.0, "query_ms": 1.0}
    ab = parse_ablation({"methods": ["landmarks", "fusion"], "grid": {"matching.cross_check": [True, False]}})
    rows = [ablate.Row(0, {"matching.cross_check": True}, "landmarks", metrics, correct_at_1=(True, True, False, False)),
            ablate.Row(0, {"matching.cross_check": True}, "fusion", metrics, correct_at_1=(True, True, True, True)),
            ablate.Row(1, {"matching.cross_check": False}, "landmarks", metrics, correct_at_1=(False, True, True, True)),
            ablate.Row(1, {"matching.cross_check": False}, "fusion", metrics, correct_at_1=(False, False, False, False))]
    table = ablate.format_table(ab, rows).splitlines()
    at = next(i for i, line in enumerate(table) if line.startswith("R@1 query by query against the first point"))
    assert "cross_check=true" in table[at]
    assert table[at + 2].split() == ["false", "landmarks", "2", "1", "1"]
    assert table[at + 3].split() == ["false", "fusion", "0", "4", "0.12"]      # 2 * 0.5^4
    assert len(table) == at + 4                                                  # point 0 is not compared with itself
    dataset = type("D", (), {"name": "d", "pair": "a:b", "tolerance": 0})()
    ablate.write_json(tmp_path / "a.json", ab, rows, dataset, {}, {})
    written = json.loads((tmp_path / "a.json").read_text())["rows"]
    assert "paired_recall_at_1_vs_first_point" not in written[0]
    assert written[3]["paired_recall_at_1_vs_first_point"] == {"only_this": 0, "only_other": 4, "p_value": 0.125}


def test_ground_truth_warnings_are_printed_as_eval_prints_them(tmp_path, capsys):
    """A tolerance as long as the map makes every database image a true match: R@1 is then 1
    whatever the descriptor, and the ablation says so before its first point, as `eval` does."""
    path = write(tmp_path, PIXELS, name="wide.toml")
    args = tiny_folders(tmp_path / "data")
    args[args.index("--tolerance") + 1] = "2"
    rc = ablate.main([str(path), *args, "--out", str(tmp_path / "out"), "--no-cache"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "warning: 3 of the 3 queries count every database image as a true match" in err
