"""`python -m landmarks eval` end to end on real images (gardens_point_mini) and on user folders."""
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from calc_core import CalcEncoder
from calc_core.encoder import BUNDLED_WEIGHTS, pack_weights
from eval.run import parse_methods
from landmarks.cli import main
from landmarks.config import RecognizerConfig

METRIC_KEYS = {"auc", "recall_at_100p", "recall_at_1", "recall_at_5", "recall_at_10", "extract_ms_per_image",
               "query_ms", "threshold_at_100p"}


@pytest.fixture(scope="module")
def untrained_weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("w") / "untrained.pt"
    torch.save(pack_weights(CalcEncoder.untrained(0).net, True, {}), path)
    return path


@pytest.mark.skipif(not BUNDLED_WEIGHTS.exists(), reason="bundled weights not built yet")
def test_eval_gardens_point_mini_writes_results_and_plots(mini_dir, bing_dir, tmp_path, capsys, fifty_landmarks):
    out = tmp_path / "out"
    few = fifty_landmarks
    rc = main(["eval", "gardens_point_mini", "--mini-dir", str(mini_dir), "--bing-dir", str(bing_dir),
               "--out", str(out), "--cache-dir", str(tmp_path / "cache"), "--config", str(few)])
    assert rc == 0
    table = capsys.readouterr().out
    assert "landmarks" in table and "bow" in table and "tolerance 0" in table
    res = json.loads((out / "results.json").read_text())
    assert res["dataset"] == "gardens_point_mini" and res["n_queries"] == 10 and res["n_database"] == 10
    assert res["tolerance"] == 0 and res["skipped_files"] == [] and isinstance(res["config"], dict)
    assert set(res["methods"]) == {"fusion", "landmarks", "holistic", "hog", "pixels", "bow"}
    for m in res["methods"].values():
        assert METRIC_KEYS <= set(m)
        assert 0 <= m["auc"] <= 1 and 0 <= m["recall_at_1"] <= m["recall_at_5"] <= m["recall_at_10"] <= 1
        assert m["recall_at_10"] == 1.0  # 10 database images: the true match is always in the top 10
    for png in ("pr_curves.png", "matches.png"):
        img = cv2.imread(str(out / png))
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
    with np.load(out / "scores.npz", allow_pickle=False) as z:
        assert z["ground_truth"].shape == (10, 10) and z["ground_truth"].dtype == bool
        assert np.array_equal(z["ground_truth"], np.eye(10, dtype=bool))
        assert z["landmarks"].shape == (10, 10) and list(z["query_files"])[:2] == ["0.jpg", "1.jpg"]
        # the stored matrix reproduces the reported recall@1
        gt = z["ground_truth"]
        r1 = gt[np.arange(10), z["holistic"].argmax(1)].mean()
        assert r1 == pytest.approx(res["methods"]["holistic"]["recall_at_1"])
        # and the paired count: the queries holistic gets right and fusion misses, and the reverse
        right = {m: gt[np.arange(10), z[m].argmax(1)] for m in ("fusion", "holistic")}
        paired = res["methods"]["holistic"]["paired_recall_at_1"]
        assert paired["against"] == "fusion"
        assert (paired["only_this"], paired["only_other"]) == (int((right["holistic"] & ~right["fusion"]).sum()),
                                                               int((right["fusion"] & ~right["holistic"]).sum()))
    # a second run reads the descriptor cache and gives the same numbers, however the BING files
    # are found (where they lie and whether downloads are allowed do not change a description)
    rc = main(["eval", "gardens_point_mini", "--mini-dir", str(mini_dir), "--bing-dir", str(bing_dir) + "/",
               "--no-download", "--methods", "landmarks,holistic", "--out", str(tmp_path / "again"),
               "--cache-dir", str(tmp_path / "cache"), "--config", str(few)])
    again = json.loads((tmp_path / "again" / "results.json").read_text())
    assert rc == 0 and again["methods"]["landmarks"]["auc"] == res["methods"]["landmarks"]["auc"]
    assert again["methods"]["landmarks"]["extract_ms_from_cache"] is True
    assert "* descriptors of the database, the queries or both from the cache" in capsys.readouterr().out
    # spatial verification's check of the unverified best matches, filled by the real scoring
    v = res["methods"]["landmarks"]["verification"]
    assert v["right_best"] + v["wrong_best"] == 10 and 0 <= v["right_lost"] <= v["right_rejected"] <= v["right_best"]
    assert 0 <= v["wrong_kept_share"] <= 1


def test_eval_with_sequences_and_unmatched_queries(mini_dir, tmp_path, untrained_weights, capsys):
    """--sequence-length changes the scores (and says so); --unmatched-queries adds queries with
    no true match and the open-set table."""
    db, q, other = tmp_path / "db", tmp_path / "q", tmp_path / "other"
    for d in (db, q, other):
        d.mkdir()
    for i in range(6):
        shutil.copy(mini_dir / "night" / f"{i}.jpg", db / f"{i}.jpg")
        shutil.copy(mini_dir / "day" / f"{i}.jpg", q / f"{i}.jpg")
    for i in range(6, 8):
        shutil.copy(mini_dir / "day" / f"{i}.jpg", other / f"u{i}.jpg")
    common = ["eval", "folders", "--database", str(db), "--queries", str(q), "--tolerance", "0",
              "--methods", "holistic,pixels", "--weights", str(untrained_weights), "--no-cache"]
    assert main(common + ["--out", str(tmp_path / "one")]) == 0
    assert main(common + ["--sequence-length", "3", "--out", str(tmp_path / "seq")]) == 0
    assert main(common + ["--sequence-length", "3", "--sequence-score", "mean", "--out", str(tmp_path / "mean")]) == 0
    printed = capsys.readouterr().out
    assert "sequence length 3 (stouffer)" in printed and "sequence length 3 (mean)" in printed
    assert "precision counts" not in printed   # said only where some queries have no true match
    one, seq, mean = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("one", "seq", "mean"))
    assert seq["sequence_length"] == 3 and one["sequence_length"] == 1
    assert seq["sequence_score"] == "stouffer" and mean["sequence_score"] == "mean"
    with np.load(tmp_path / "one" / "scores.npz") as a, np.load(tmp_path / "seq" / "scores.npz") as b, \
            np.load(tmp_path / "mean" / "scores.npz") as c:
        from landmarks.sequence import sequence_scores
        np.testing.assert_allclose(b["pixels"], sequence_scores(a["pixels"], 3))
        np.testing.assert_allclose(c["pixels"], sequence_scores(a["pixels"], 3, path_score="mean"))
        assert not np.allclose(b["pixels"], c["pixels"])
    assert main(common + ["--unmatched-queries", str(other), "--out", str(tmp_path / "open")]) == 0
    printed = capsys.readouterr().out
    assert "open set: 2 queries without a true match" in printed
    assert "queries 8 (2 without a true match)  database" in printed     # the table's metrics include them
    assert "precision counts each of the 2 queries without one that is accepted as a false match" in printed
    res = json.loads((tmp_path / "open" / "results.json").read_text())
    assert res["n_queries"] == 8 and res["methods"]["pixels"]["open_set"]["n_unmatched"] == 2
    # with sequences the unmatched queries are a run of their own: no path starts among the matched
    assert main(common + ["--unmatched-queries", str(other), "--sequence-length", "3",
                          "--out", str(tmp_path / "open_seq")]) == 0
    with np.load(tmp_path / "open" / "scores.npz") as a, np.load(tmp_path / "open_seq" / "scores.npz") as b:
        np.testing.assert_allclose(b["pixels"][:6], sequence_scores(a["pixels"][:6], 3))
        np.testing.assert_allclose(b["pixels"][6:], sequence_scores(a["pixels"][6:], 3))
    assert main(["eval", "gardens_point_mini", "--unmatched-queries", str(other)]) == 2
    assert "--unmatched-queries is for eval folders" in capsys.readouterr().err
    assert main(common + ["--sequence-length", "9"]) == 0   # a path cannot be longer than the queries: said
    assert ("warning: sequence length 9 is longer than the 6 queries of the longest run: no path has more than "
            "6 frames") in capsys.readouterr().err


def test_eval_folders_with_csv_ground_truth_skips_bad_files(mini_dir, tmp_path, untrained_weights, capsys):
    db, q = tmp_path / "db", tmp_path / "q"
    db.mkdir(), q.mkdir()
    for i in range(4):
        shutil.copy(mini_dir / "night" / f"{i}.jpg", db / f"place{i}.jpg")
        shutil.copy(mini_dir / "day" / f"{i}.jpg", q / f"frame{i}.jpg")
    (q / "frame9.jpg").write_bytes(b"not a jpeg")
    csv = tmp_path / "gt.csv"
    csv.write_text("query,database\n" + "".join(f"frame{i}.jpg,place{i}.jpg\n" for i in range(4)) +
                   "frame9.jpg,place0.jpg\n")
    rc = main(["eval", "folders", "--database", str(db), "--queries", str(q), "--ground-truth", str(csv),
               "--methods", "holistic,pixels", "--weights", str(untrained_weights), "--out", str(tmp_path / "o"),
               "--no-cache"])
    captured = capsys.readouterr()
    assert rc == 0 and "frame9.jpg" in captured.err
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert res["n_queries"] == 4 and len(res["skipped_files"]) == 1 and res["skipped_files"][0].endswith("frame9.jpg")
    assert res["tolerance"] is None


def test_an_unreadable_database_image_makes_its_query_a_miss(tmp_path, capsys):
    """Place 1's database image is damaged: query 1 still has a place in the map, so recall is
    over 3 queries (not 2) and no query is reported as being without a true match."""
    db, q = tmp_path / "db", tmp_path / "q"
    db.mkdir(), q.mkdir()
    for i in range(3):   # distinct flat images: pixels matches each query to its own place
        image = np.zeros((48, 64, 3), np.uint8)
        image[:, 20 * i:20 * i + 20] = 255
        cv2.imwrite(str(db / f"{i}.png"), image)
        cv2.imwrite(str(q / f"{i}.png"), image)
    (db / "1.png").write_bytes((db / "1.png").read_bytes()[:40])
    rc = main(["eval", "folders", "--database", str(db), "--queries", str(q), "--tolerance", "0",
               "--methods", "pixels", "--no-cache", "--out", str(tmp_path / "o")])
    captured = capsys.readouterr()
    assert rc == 0 and "true matches of 1 queries could not be read (1.png)" in captured.err
    assert "without a true match" not in captured.out and "misses" in captured.out
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert res["methods"]["pixels"]["recall_at_1"] == pytest.approx(2 / 3)
    assert res["unanswerable_queries"] == ["1.png"] and "open_set" not in res["methods"]["pixels"]
    with np.load(tmp_path / "o" / "scores.npz") as saved:
        assert saved["has_match"].tolist() == [True, True, True] and saved["ground_truth"].shape == (3, 2)


def test_eval_argument_errors_exit_2(tmp_path, capsys):
    assert main(["eval", "folders", "--database", str(tmp_path)]) == 2
    assert "--queries" in capsys.readouterr().err
    assert main(["eval", "gardens_point_mini", "--methods", "landmarks,sift"]) == 2
    assert "sift" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["eval", "imagenet"])
    assert e.value.code == 2
    for flag in ("--weights", "--bing-dir", "--out", "--cache-dir"):   # not "the default", not "here"
        assert main(["eval", "gardens_point_mini", "--mini-dir", str(tmp_path), flag, ""]) == 2
        assert f"error: {flag}: an empty path" in capsys.readouterr().err


def test_parse_methods():
    assert parse_methods("holistic, landmarks,holistic") == ["holistic", "landmarks"]
    with pytest.raises(ValueError, match="accepted"):
        parse_methods("")


def test_verification_check_by_hand():
    """Two right and two wrong unverified best matches; verification moves one right one to a
    wrong image and one to another right one (within tolerance), and one wrong one away."""
    from eval.methods import LandmarkMethod

    method = LandmarkMethod.__new__(LandmarkMethod)
    gt = np.array([[1, 1, 0], [1, 0, 0], [0, 0, 1], [0, 0, 1]], bool)
    # (query, unverified best, its mutual matches, kept, verified best)
    method.checked = [(0, 0, 10, 8, 1), (1, 0, 10, 4, 2), (2, 0, 5, 1, 2), (3, 1, 4, 2, 1)]
    got = method.verification_check(gt)
    assert (got["right_best"], got["right_rejected"], got["right_lost"]) == (2, 2, 1)
    assert (got["wrong_best"], got["wrong_rejected"]) == (2, 1)
    assert got["right_kept_share"] == pytest.approx((0.8 + 0.4) / 2)
    assert got["wrong_kept_share"] == pytest.approx((0.2 + 0.5) / 2)


def test_eval_gardens_point_runs_the_three_pairs_in_one_table(tmp_path, capsys):
    """Without --pair: viewpoint, day/night and both, one results.json each and a summary; with
    --pair only that one. Six real frames per traversal keep it quick."""
    from shared_data import SHARED

    source = SHARED / "data" / "GardensPoint"
    if not (source / "night_right").is_dir():
        pytest.skip(f"Gardens Point not found at {source}")
    root = tmp_path / "data"
    for traversal in ("day_left", "day_right", "night_right"):
        (root / "GardensPoint" / traversal).mkdir(parents=True)
        for i in range(6):
            shutil.copy(source / traversal / f"Image{i:03d}.jpg", root / "GardensPoint" / traversal)
    out = tmp_path / "out"
    args = ["eval", "gardens_point", "--data-root", str(root), "--no-download", "--methods", "holistic,pixels",
            "--cache-dir", str(tmp_path / "cache")]
    assert main(args + ["--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "summary: recall@1 / PR-AUC / R@100P, 6 queries per pair" in printed
    for pair in ("day_left_to_day_right", "day_right_to_night_right", "day_left_to_night_right"):
        res = json.loads((out / pair / "results.json").read_text())
        assert res["pair"] == pair.replace("_to_", ":") and set(res["methods"]) == {"holistic", "pixels"}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pairs"]["day_right:night_right"]["change"] == "day/night"
    assert main(args + ["--pair", "day_right:night_right"]) == 0
    printed = capsys.readouterr().out
    assert "pair day_right:night_right" in printed and "summary" not in printed


def test_eval_with_no_readable_database_image_is_an_error(tmp_path, capsys):
    db, q = tmp_path / "db", tmp_path / "q"
    db.mkdir(), q.mkdir()
    for i in range(2):
        (db / f"{i}.jpg").write_bytes(b"not a jpeg")
        cv2.imwrite(str(q / f"{i}.jpg"), np.full((32, 32, 3), 40 * i, np.uint8))
    rc = main(["eval", "folders", "--database", str(db), "--queries", str(q), "--tolerance", "0",
               "--methods", "pixels", "--no-cache"])
    assert rc == 2 and "none of the 2 database images" in capsys.readouterr().err


def test_a_damaged_but_readable_cache_entry_is_recomputed(tmp_path, capsys):
    from eval.run import describe_cached
    from eval.baselines import PixelsMethod

    images = [np.full((32, 32), 10 * i, np.uint8) for i in range(3)]
    paths = []
    for i, im in enumerate(images):
        paths.append(tmp_path / f"{i}.png")
        cv2.imwrite(str(paths[-1]), im)
    method = PixelsMethod()
    first, _, _ = describe_cached(method, None, images, paths, "d", "queries", tmp_path / "cache", {})
    entry = next((tmp_path / "cache").glob("*.npz"))
    np.savez(entry, kind=np.array("array"), desc=np.zeros((1, 5)), extract_ms=np.array(1.0))   # wrong shape
    again, _, _ = describe_cached(method, None, images, paths, "d", "queries", tmp_path / "cache", {})
    np.testing.assert_array_equal(again, first)


def test_the_cache_follows_file_contents_not_size_and_time(tmp_path):
    """A copy that keeps size and modification time (cp -p, an unpacked archive) but holds
    another picture is described again, not served from the cache."""
    import os

    from eval.baselines import PixelsMethod
    from eval.run import describe_cached

    a, b = (np.random.default_rng(seed).integers(0, 256, (32, 32), dtype=np.uint8) for seed in (0, 1))
    path = tmp_path / "0.bmp"                       # BMP: the same size whatever the picture
    cv2.imwrite(str(path), a)
    first, _, _ = describe_cached(PixelsMethod(), None, [a], [path], "d", "queries", tmp_path / "cache", {})
    stat = path.stat()
    cv2.imwrite(str(path), b)
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert path.stat().st_size == stat.st_size and path.stat().st_mtime_ns == stat.st_mtime_ns
    again, _, cached = describe_cached(PixelsMethod(), None, [b], [path], "d", "queries", tmp_path / "cache", {})
    assert not cached and not np.array_equal(again, first)
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 2


def test_a_cache_folder_that_cannot_be_written_warns_and_the_run_goes_on(tmp_path, capsys):
    db, q = tmp_path / "db", tmp_path / "q"
    db.mkdir(), q.mkdir()
    for i in range(2):
        for folder in (db, q):
            cv2.imwrite(str(folder / f"{i}.png"), np.full((32, 32, 3), 100 * i, np.uint8))
    args = ["eval", "folders", "--database", str(db), "--queries", str(q), "--tolerance", "0", "--methods", "pixels"]
    assert main(args + ["--cache-dir", "/proc/no-such-cache"]) == 0
    captured = capsys.readouterr()
    assert "--cache-dir /proc/no-such-cache: cannot write there" in captured.err and "pixels" in captured.out
    # --out inside an image folder: the pictures written there would become images of the next run
    assert main(args + ["--no-cache", "--out", str(db / "results")]) == 2
    assert f"inside the image folder {db}" in capsys.readouterr().err and not (db / "results").exists()


def test_options_the_dataset_does_not_read_are_refused(tmp_path, capsys):
    assert main(["eval", "gardens_point_mini", "--tolerance", "3", "--methods", "pixels"]) == 2
    assert "--tolerance is for eval gardens_point / folders, not gardens_point_mini" in capsys.readouterr().err
    assert main(["eval", "folders", "--database", str(tmp_path), "--queries", str(tmp_path), "--tolerance", "0",
                 "--pair", "day_left:day_right"]) == 2
    assert "--pair is for eval gardens_point, not folders" in capsys.readouterr().err
    assert main(["eval", "gardens_point", "--pair", "day_left:day_left", "--no-download"]) == 2
    assert "must be different traversals" in capsys.readouterr().err


def test_the_default_cache_is_in_the_user_cache_not_in_the_data_root(mini_dir, tmp_path, monkeypatch):
    """A data root may be a shared or read-only dataset folder: descriptors are cached elsewhere."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    data = tmp_path / "data"
    data.mkdir()
    assert main(["eval", "gardens_point_mini", "--mini-dir", str(mini_dir), "--data-root", str(data),
                 "--methods", "pixels"]) == 0
    assert list((tmp_path / "xdg" / "landmarks" / "descriptor_cache").glob("*pixels*.npz"))
    assert not any(data.iterdir())


def test_out_data_root_or_cache_pointing_at_a_file_say_so(tmp_path, capsys):
    f = tmp_path / "a-file"
    f.write_text("x")
    assert main(["eval", "gardens_point", "--data-root", str(f), "--no-download", "--methods", "pixels"]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert main(["eval", "gardens_point_mini", "--methods", "pixels", "--out", str(f)]) == 2
    assert f"--out {f}: is a file, not a folder" in capsys.readouterr().err


def test_a_named_data_root_that_does_not_exist_is_noted_before_any_download(tmp_path, capsys, monkeypatch):
    typo = tmp_path / "dtaa"
    assert main(["eval", "gardens_point", "--data-root", str(typo), "--no-download", "--methods", "pixels"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"note: data root {typo} (--data-root) does not exist (a typo?)") and not typo.exists()
    monkeypatch.setenv("LANDMARKS_DATA_ROOT", str(typo))
    assert main(["eval", "gardens_point", "--no-download", "--methods", "pixels"]) == 2
    assert f"note: data root {typo} ($LANDMARKS_DATA_ROOT) does not exist" in capsys.readouterr().err
    monkeypatch.delenv("LANDMARKS_DATA_ROOT")
    (tmp_path / "data").mkdir()
    assert main(["eval", "gardens_point", "--data-root", str(tmp_path / "data"), "--no-download",
                 "--methods", "pixels"]) == 2
    assert "note: data root" not in capsys.readouterr().err


def test_open_set_table_leaves_precision_blank_without_a_threshold():
    from eval.run import format_table

    metrics = {"auc": 0.5, "recall_at_100p": 0.0, "recall_at_1": 0.5, "recall_at_5": 1.0, "recall_at_10": 1.0,
               "extract_ms_per_image": 1.0, "query_ms": 1.0}
    res = {"dataset": "d", "pair": "a:b", "tolerance": None, "n_queries": 4, "n_database": 4, "skipped_files": [],
           "methods": {
               "holistic": {**metrics, "open_set": {"n_unmatched": 2, "threshold": None, "unmatched_accepted": 0,
                                                     "precision": None, "recall": 0.0}},
               "pixels": {**metrics, "open_set": {"n_unmatched": 2, "threshold": 0.75, "unmatched_accepted": 1,
                                                   "precision": 0.5, "recall": 0.25}}}}
    rows = {line.split()[0]: line.split() for line in format_table(res).splitlines() if line.startswith(("holistic ", "pixels "))
            and "of" in line.split()}
    assert rows["holistic"][1:] == ["none", "0", "of", "2", "-", "0.000"]
    assert rows["pixels"][1:] == ["0.7500", "1", "of", "2", "0.500", "0.250"]


def test_the_cache_key_follows_what_changes_a_description_and_nothing_else(tmp_path):
    from eval.methods import make_method
    from eval.run import _describe_key
    from landmarks.config import RecognizerConfig
    from landmarks.recognizer import PlaceRecognizer

    def key(method="landmarks", encoder=None, **sections):
        cfg = RecognizerConfig.from_dict(sections)
        rec = PlaceRecognizer(cfg, encoder=encoder or CalcEncoder.untrained(0, precision=cfg.precision))
        return _describe_key(make_method(method, rec), rec)

    base = key()
    assert key(proposals={"bing_dir": str(tmp_path), "allow_download": False}) == base   # where BING lies
    assert key(matching={"shortlist": 7}) == base                                          # scoring only
    for changed in ({"proposals": {"n_landmarks": 10}}, {"crops": {"centre": False}}):
        assert key(**changed) != base, changed
    # whitening by its effect: the bundled crop weights carry one, untrained ones none
    shipped = CalcEncoder.pretrained(precision="bf16")
    assert key(encoder=shipped, crops={"whiten": False}) != key(encoder=shipped)
    assert key(crops={"whiten": False}) == base
    for method in ("landmarks", "holistic"):   # fp32 and bf16 forwards differ slightly
        assert key(method, precision="fp32") != key(method, precision="bf16")


def test_a_folder_is_described_once_whichever_side_of_a_pair_it_is(mini_dir, tmp_path, untrained_weights, capsys):
    """The headline's day_right is one pair's queries and another's database: one cache entry."""
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for d, side in ((a, "night"), (b, "day"), (c, "night")):
        d.mkdir()
        for i in range(4):
            shutil.copy(mini_dir / side / f"{i}.jpg", d / f"{i}.jpg")
    (c / "0.jpg").unlink()   # other files than a: its own entry
    common = ["eval", "folders", "--tolerance", "0", "--methods", "holistic", "--weights", str(untrained_weights),
              "--cache-dir", str(tmp_path / "cache")]
    assert main(common + ["--database", str(a), "--queries", str(b)]) == 0
    first = capsys.readouterr().err
    assert first.count("describing 4 images") == 2
    assert main(common + ["--database", str(b), "--queries", str(c), "--tolerance", "1"]) == 0
    second = capsys.readouterr().err
    assert "describing 4 images" not in second and second.count("describing 3 images") == 1   # b from the cache
    # BoW vectors are not kept: the log does not promise it
    assert main(["eval", "folders", "--tolerance", "0", "--methods", "bow", "--cache-dir", str(tmp_path / "cache"),
                 "--database", str(a), "--queries", str(b)]) == 0
    bow = capsys.readouterr().err
    assert bow.count("describing 4 images (bow)") == 2 and "cached for later runs" not in bow


def test_sequences_neither_join_frames_across_a_skipped_query_nor_lose_a_database_frame():
    """Frame 2 of each side unreadable: the database keeps frame 2's place (paths keep their
    velocity over it), and the queries after the gap start a run of their own."""
    from eval.run import sequence_scores_over_gaps
    from landmarks.sequence import sequence_scores

    rng = np.random.default_rng(0)
    full = rng.normal(size=(6, 6)) + 3 * np.eye(6)              # query i is database i
    keep = np.array([0, 1, 3, 4, 5])
    got = sequence_scores_over_gaps(full[np.ix_(keep, keep)], keep, keep, 6, None, 3, None, "stouffer")
    # by hand: database column 2 as filler (NaN); queries 0-1 one run, 3-5 another
    padded = full.copy()
    padded[:, 2] = np.nan
    want = np.concatenate([sequence_scores(padded[[0, 1]], 3), sequence_scores(padded[[3, 4, 5]], 3)])[:, keep]
    np.testing.assert_allclose(got, want)
    # the frames after the gap: query 3's path does not reach back into queries 0-1
    assert not np.allclose(got[2], sequence_scores(padded[keep], 3)[2, keep])
    # nothing skipped: the plain sequence scores
    every = np.arange(6)
    np.testing.assert_allclose(sequence_scores_over_gaps(full, every, every, 6, None, 3, None, "stouffer"),
                               sequence_scores(full, 3))


def test_an_interrupted_write_leaves_the_old_results_whole(tmp_path):
    from eval.run import write_or_remove

    results = tmp_path / "results.json"
    results.write_text('{"old": true}')

    def half_then_ctrl_c(path):
        path.write_text('{"new": tr')
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_or_remove(results, half_then_ctrl_c)
    assert results.read_text() == '{"old": true}' and sorted(tmp_path.iterdir()) == [results]
    write_or_remove(results, lambda p: p.write_text('{"new": true}'))
    assert results.read_text() == '{"new": true}' and sorted(tmp_path.iterdir()) == [results]


def test_a_killed_runs_temp_file_in_the_cache_is_removed_a_day_later(tmp_path):
    import os
    import time

    from eval.run import usable_cache_dir

    old, fresh, entry = (tmp_path / name for name in ("a.123.tmp.npz", "b.456.tmp.npz", "day_left-x.npz"))
    for f in (old, fresh, entry):
        f.write_bytes(b"x")
    day_ago = time.time() - 25 * 3600
    os.utime(old, (day_ago, day_ago))
    os.utime(entry, (day_ago, day_ago))          # an entry is kept however old
    assert usable_cache_dir(str(tmp_path)) == str(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.456.tmp.npz", "day_left-x.npz"]


def test_the_table_compares_every_method_with_the_first_query_by_query():
    """Two methods with the same R@1 can still disagree on many queries: the table says how many."""
    from eval.run import MethodResult, format_table, results_json
    from eval.metrics import evaluate_scores

    gt = np.eye(8, dtype=bool)
    first = np.eye(8)
    first[6:, :] = np.roll(np.eye(8), 1, axis=1)[6:, :]          # right on queries 0-5
    second = np.roll(np.eye(8), 1, axis=1)
    second[:4, :] = np.eye(8)[:4, :]                              # right on queries 0-3 only
    third = first.copy()                                         # the same queries as the first
    results = [MethodResult(n, s, evaluate_scores(s, gt), 1.0, 1.0, {}, False)
               for n, s in (("fusion", first), ("holistic", second), ("pixels", third))]
    dataset = SimpleNamespace(name="d", pair="a:b", tolerance=0)
    run = {"db": SimpleNamespace(images=[0] * 8), "queries": SimpleNamespace(images=[0] * 8), "skipped": [],
           "ground_truth": gt, "has_match": gt.any(axis=1), "results": results}
    recognizer = SimpleNamespace(config=RecognizerConfig(), weights_hash="w")
    res = results_json(dataset, recognizer, run)
    assert "paired_recall_at_1" not in res["methods"]["fusion"]
    assert res["methods"]["holistic"]["paired_recall_at_1"] == {"against": "fusion", "only_this": 0, "only_other": 2,
                                                                "p_value": 0.5}
    assert res["methods"]["pixels"]["paired_recall_at_1"]["only_other"] == 0
    table = format_table(res)
    assert "R@1 query by query against fusion" in table
    assert "holistic 0 / 2 (p 0.5), pixels 0 / 0 (p 1)" in table
