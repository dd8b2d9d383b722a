"""Tests for eval.datasets. Nothing here touches the internet: the Gardens Point URLs are pointed
at a closed local port (or a local file:// archive) for every test."""
from __future__ import annotations

import os
import shutil
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

import eval.datasets as ds
from eval.datasets import (
    Dataset,
    csv_ground_truth,
    data_root,
    folders,
    gardens_point,
    gardens_point_mini,
    tolerance_ground_truth,
)
from landmarks.download import DownloadError
from zip_headers import ENCRYPTED_FLAG, WINZIP_AES_METHOD, set_zip_field

_SHARED = Path(__file__).resolve().parents[2].parent / "shared"  # ../shared beside the repo
REAL_GP_MINI = _SHARED / "data" / "gardens_point_mini"
UNREACHABLE = "http://127.0.0.1:9/GardensPoint_Walking.zip"


@pytest.fixture(autouse=True)
def isolated_environment(monkeypatch, tmp_path):
    """No test may see the user's data settings or reach the real download servers."""
    for var in (ds.ENV_DATA_ROOT, ds.ENV_GP_MINI, ds.ENV_NO_DOWNLOAD):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg-cache"))
    monkeypatch.setattr(ds, "GP_SOURCES", (("GardensPoint_Walking.zip", UNREACHABLE, None),))


def write_image(path: Path, value: int = 128) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full((8, 8, 3), value, dtype=np.uint8))
    return path


def make_gp_layout(base: Path, count: int, counts: dict[str, int] | None = None) -> Path:
    """A fake Gardens Point tree: base/{day_left,day_right,night_right}/ImageNNN.jpg."""
    for traversal in ds.GP_TRAVERSALS:
        for i in range((counts or {}).get(traversal, count)):
            write_image(base / traversal / f"Image{i:03d}.jpg", value=i)
    return base


# ----------------------------------------------------------------------------------------------
# pure helpers


def test_tolerance_ground_truth_by_hand():
    expected = np.array([[1, 1, 0, 0],
                         [1, 1, 1, 0],
                         [0, 1, 1, 1]], dtype=bool)
    got = tolerance_ground_truth(3, 4, 1)
    assert got.dtype == bool
    np.testing.assert_array_equal(got, expected)


def test_tolerance_zero_is_the_identity():
    np.testing.assert_array_equal(tolerance_ground_truth(3, 3, 0), np.eye(3, dtype=bool))


def test_negative_tolerance_is_rejected():
    with pytest.raises(ValueError, match="tolerance"):
        tolerance_ground_truth(2, 2, -1)


def test_dataset_checks_ground_truth_shape():
    with pytest.raises(ValueError, match="shape"):
        Dataset(name="x", database=[Path("a")], queries=[Path("b"), Path("c")],
                ground_truth=np.zeros((1, 1), bool), pair=None, tolerance=None)


# ----------------------------------------------------------------------------------------------
# CSV ground truth

QUERIES = ["q1.jpg", "q2.jpg", "q3.jpg"]
DATABASE = ["d1.jpg", "d2.jpg"]


def write_csv(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "gt.csv"
    path.write_text(text)
    return path


def test_a_missing_or_folder_ground_truth_is_one_line_naming_it(tmp_path: Path):
    with pytest.raises(ValueError, match="nope.csv: no such file"):
        csv_ground_truth(tmp_path / "nope.csv", QUERIES, DATABASE)
    with pytest.raises(ValueError, match="a folder, not a CSV file"):
        csv_ground_truth(tmp_path, QUERIES, DATABASE)


def test_a_ground_truth_from_a_pipe_is_read(tmp_path: Path):
    """--ground-truth <(make_csv): a named pipe is not a regular file, and still a CSV to read."""
    import os
    import threading

    fifo = tmp_path / "gt.fifo"
    os.mkfifo(fifo)
    writer = threading.Thread(target=lambda: fifo.write_text("q1.jpg,d2.jpg\n"))
    writer.start()
    got = csv_ground_truth(fifo, QUERIES, DATABASE)
    writer.join()
    assert got.sum() == 1 and got[QUERIES.index("q1.jpg"), DATABASE.index("d2.jpg")]


def test_csv_ground_truth_plain_rows(tmp_path: Path):
    path = write_csv(tmp_path, "q1.jpg,d2.jpg\nq3.jpg,d1.jpg\n")
    expected = np.array([[0, 1], [0, 0], [1, 0]], dtype=bool)
    np.testing.assert_array_equal(csv_ground_truth(path, QUERIES, DATABASE), expected)


def test_csv_ground_truth_with_header_blank_lines_and_spaces(tmp_path: Path):
    path = write_csv(tmp_path, "query,database\n\n q2.jpg , d1.jpg \n")
    expected = np.array([[0, 0], [1, 0], [0, 0]], dtype=bool)
    np.testing.assert_array_equal(csv_ground_truth(path, QUERIES, DATABASE), expected)


def test_csv_ground_truth_several_matches_per_query(tmp_path: Path):
    path = write_csv(tmp_path, "q1.jpg,d1.jpg\nq1.jpg,d2.jpg\n")
    gt = csv_ground_truth(path, [Path("/x") / q for q in QUERIES], DATABASE)  # paths work too
    np.testing.assert_array_equal(gt[0], [True, True])
    assert not gt[1:].any()


def test_csv_unknown_filename_names_file_and_line(tmp_path: Path):
    path = write_csv(tmp_path, "query,database\nq1.jpg,d1.jpg\nq9.jpg,d1.jpg\n")
    with pytest.raises(ValueError, match=r"gt\.csv, line 3: unknown query filename 'q9\.jpg'"):
        csv_ground_truth(path, QUERIES, DATABASE)


def test_csv_unknown_database_filename(tmp_path: Path):
    path = write_csv(tmp_path, "q1.jpg,d7.jpg\n")
    with pytest.raises(ValueError, match="line 1: unknown database filename 'd7.jpg'"):
        csv_ground_truth(path, QUERIES, DATABASE)


@pytest.mark.parametrize("bad_row", ["q1.jpg", "q1.jpg,d1.jpg,d2.jpg", ",d1.jpg"])
def test_csv_malformed_row_names_line(tmp_path: Path, bad_row: str):
    path = write_csv(tmp_path, f"q1.jpg,d1.jpg\n{bad_row}\n")
    with pytest.raises(ValueError, match="line 2: expected 'query_filename,database_filename'"):
        csv_ground_truth(path, QUERIES, DATABASE)


def test_csv_empty_database_cell_declares_a_query_without_a_match(tmp_path: Path):
    path = write_csv(tmp_path, "query,database\nq1.jpg,d2.jpg\nq2.jpg,\n")
    np.testing.assert_array_equal(csv_ground_truth(path, QUERIES, DATABASE), [[0, 1], [0, 0], [0, 0]])
    contradiction = write_csv(tmp_path, "q2.jpg,\nq2.jpg,d1.jpg\n")
    with pytest.raises(ValueError, match="line 1: query 'q2.jpg' is declared without a match"):
        csv_ground_truth(contradiction, QUERIES, DATABASE)
    unknown = write_csv(tmp_path, "q9.jpg,\n")
    with pytest.raises(ValueError, match="unknown query filename 'q9.jpg'"):
        csv_ground_truth(unknown, QUERIES, DATABASE)


@pytest.mark.parametrize("content, message", [
    (b"", "no 'query_filename,database_filename' rows"),
    (b"query,database\n\n", "no 'query_filename,database_filename' rows"),
    (b"q1.jpg,\nq2.jpg,\n", "no query has a true match"),
    (b"\xff\xfeq\x001\x00", "not a readable CSV"),                           # UTF-16
    (b"q1.jpg,d1.jpg\n\"q2.jpg,d1.jpg\n" + b"q3.jpg,d2.jpg\n" * 12000, "not a readable CSV"),
], ids=["empty", "header only", "all unmatched", "utf-16", "unbalanced quote"])
def test_a_csv_that_cannot_give_a_ground_truth_is_one_line_naming_it(tmp_path: Path, content: bytes, message: str):
    """Empty, header-only, all-unmatched, not UTF-8, or an unbalanced quote that swallows the rest
    of the file (past csv's field limit): a ValueError naming the file, never a csv.Error."""
    path = tmp_path / "gt.csv"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=message) as info:
        csv_ground_truth(path, QUERIES, DATABASE)
    assert str(path) in str(info.value)


def test_folders_appends_unmatched_queries_without_a_match(tmp_path: Path):
    for i in range(3):
        write_image(tmp_path / "db" / f"{i}.png", value=10 * i)
        write_image(tmp_path / "q" / f"{i}.png", value=10 * i)
    write_image(tmp_path / "other" / "7.png")
    dataset = folders(tmp_path / "db", tmp_path / "q", tolerance=0, unmatched_dir=tmp_path / "other")
    assert [p.name for p in dataset.queries] == ["0.png", "1.png", "2.png", "7.png"]
    np.testing.assert_array_equal(dataset.ground_truth, np.r_[np.eye(3, dtype=bool), np.zeros((1, 3), bool)])
    np.testing.assert_array_equal(dataset.query_runs, [0, 0, 0, 1])   # two streams for sequences
    assert folders(tmp_path / "db", tmp_path / "q", tolerance=0).query_runs is None
    write_image(tmp_path / "other" / "1.png")          # a name the queries already use
    with pytest.raises(ValueError, match=r"other: file names also among the queries .*1\.png"):
        folders(tmp_path / "db", tmp_path / "q", tolerance=0, unmatched_dir=tmp_path / "other")


def test_nordland_sw20_with_its_unmatched_queries():
    root = ds.REPO_ROOT.parent / "shared" / "data" / "nordland_sw20"
    if not (root / "query_unmatched").is_dir():
        pytest.skip(f"nordland_sw20 not found at {root}")
    closed, open_set = ds.nordland_sw20(root), ds.nordland_sw20(root, unmatched=True)
    assert (len(closed.queries), len(open_set.queries), len(open_set.database)) == (20, 30, 54)
    assert open_set.ground_truth[:20].sum() == 20 and not open_set.ground_truth[20:].any()


def test_csv_header_only_allowed_first(tmp_path: Path):
    path = write_csv(tmp_path, "q1.jpg,d1.jpg\nquery,database\n")
    with pytest.raises(ValueError, match="line 2"):
        csv_ground_truth(path, QUERIES, DATABASE)


# ----------------------------------------------------------------------------------------------
# folders()


def test_folders_with_tolerance(tmp_path: Path):
    for i in range(4):
        write_image(tmp_path / "db" / f"{i}.png", value=10 * i)
    for i in range(3):
        write_image(tmp_path / "q" / f"{i}.png", value=10 * i)
    dataset = folders(tmp_path / "db", tmp_path / "q", tolerance=1)
    assert [p.name for p in dataset.database] == ["0.png", "1.png", "2.png", "3.png"]
    assert [p.name for p in dataset.queries] == ["0.png", "1.png", "2.png"]
    np.testing.assert_array_equal(dataset.ground_truth, tolerance_ground_truth(3, 4, 1))
    assert dataset.tolerance == 1 and dataset.pair == "db:q"


def test_folders_with_csv(tmp_path: Path):
    write_image(tmp_path / "db" / "a.jpg")
    write_image(tmp_path / "db" / "b.jpg")
    write_image(tmp_path / "q" / "x.jpg")
    csv_path = write_csv(tmp_path, "query,database\nx.jpg,b.jpg\n")
    dataset = folders(tmp_path / "db", tmp_path / "q", ground_truth_csv=csv_path, name="mine")
    assert dataset.name == "mine" and dataset.tolerance is None
    np.testing.assert_array_equal(dataset.ground_truth, [[False, True]])


def test_ground_truth_notes_say_what_makes_metrics_mean_little(tmp_path: Path):
    from eval.datasets import ground_truth_notes

    for name in ("a.jpg", "b.jpg", "c.jpg"):
        write_image(tmp_path / "db" / name)
    for name in ("x.jpg", "y.jpg", "z.jpg"):
        write_image(tmp_path / "q" / name)
    declared = folders(tmp_path / "db", tmp_path / "q",
                       ground_truth_csv=write_csv(tmp_path, "x.jpg,b.jpg\ny.jpg,\nz.jpg,c.jpg\n"))
    assert ground_truth_notes(declared) == [] and ground_truth_notes(declared, 3) == []
    forgotten = folders(tmp_path / "db", tmp_path / "q", ground_truth_csv=write_csv(tmp_path, "x.jpg,b.jpg\n"))
    assert ground_truth_notes(forgotten) == [
        f"{tmp_path / 'gt.csv'}: 2 of the 3 queries have no row (y.jpg, z.jpg); they count as queries without a "
        f"true match, as a row with an empty database cell declares one"]
    assert forgotten.ground_truth[1:].sum() == 0   # counted as said
    read, write = os.pipe()   # a CSV from a pipe (--ground-truth <(grep ...)) is read once, so once is enough
    os.write(write, b"x.jpg,b.jpg\n")
    os.close(write)
    piped = folders(tmp_path / "db", tmp_path / "q", ground_truth_csv=f"/dev/fd/{read}")
    os.close(read)
    np.testing.assert_array_equal(piped.ground_truth, forgotten.ground_truth)
    assert "2 of the 3 queries have no row" in ground_truth_notes(piped)[0]
    wide = folders(tmp_path / "db", tmp_path / "q", tolerance=2)   # query 1 is within 2 of every one of 3 images
    assert ground_truth_notes(wide, 4) == [
        "3 of the 3 queries count every database image as a true match (tolerance 2, 3 database images): "
        "every metric of theirs is 1",
        "sequence length 4 is longer than the 3 queries of the longest run: no path has more than 3 frames"]
    assert ground_truth_notes(folders(tmp_path / "db", tmp_path / "q", tolerance=0), 3) == []


@pytest.mark.parametrize("kwargs", [{}, {"tolerance": 1, "ground_truth_csv": "gt.csv"}])
def test_folders_needs_exactly_one_ground_truth_source(tmp_path: Path, kwargs):
    with pytest.raises(ValueError, match="exactly one"):
        folders(tmp_path, tmp_path, **kwargs)


def test_folders_refuses_the_database_folder_as_the_queries(tmp_path: Path):
    write_image(tmp_path / "db" / "0.png")
    with pytest.raises(ValueError, match="the queries are the database folder"):   # trivially 1.0 otherwise
        folders(tmp_path / "db", tmp_path / "db" / ".", tolerance=0)


def test_folders_rejects_empty_folder(tmp_path: Path):
    (tmp_path / "db").mkdir()
    write_image(tmp_path / "q" / "0.jpg")
    with pytest.raises(ValueError, match=r"holds no images \([^)]*\)$"):
        folders(tmp_path / "db", tmp_path / "q", tolerance=0)
    write_image(tmp_path / "db" / "night" / "0.jpg")     # images one level down are not found
    with pytest.raises(ValueError, match="holds no images .*; its subfolders are not searched"):
        folders(tmp_path / "db", tmp_path / "q", tolerance=0)


# ----------------------------------------------------------------------------------------------
# data_root


def test_data_root_precedence(monkeypatch, tmp_path: Path):
    assert data_root(tmp_path / "explicit") == tmp_path / "explicit"
    assert data_root() == tmp_path / "xdg-cache" / "landmarks"
    monkeypatch.setenv(ds.ENV_DATA_ROOT, str(tmp_path / "from-env"))
    assert data_root() == tmp_path / "from-env"
    assert data_root(tmp_path / "explicit") == tmp_path / "explicit"


def test_data_root_defaults_to_home_cache(monkeypatch, tmp_path: Path):
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert data_root() == tmp_path / "home" / ".cache" / "landmarks"


# ----------------------------------------------------------------------------------------------
# gardens_point_mini


@pytest.mark.skipif(not REAL_GP_MINI.is_dir(),
                    reason=f"the bundled gardens_point_mini data is not at {REAL_GP_MINI}")
def test_gardens_point_mini_real_data():
    dataset = gardens_point_mini()  # found through the repository's sibling shared/ folder
    assert dataset.name == "gardens_point_mini"
    assert dataset.tolerance == 0
    assert [p.name for p in dataset.database] == [f"{i}.jpg" for i in range(10)]
    assert all(p.parent.name == "night" for p in dataset.database)
    assert all(p.parent.name == "day" for p in dataset.queries)
    np.testing.assert_array_equal(dataset.ground_truth, np.eye(10, dtype=bool))


def make_mini(root: Path, count: int = 3) -> Path:
    for i in range(count):
        write_image(root / "night" / f"{i}.jpg")
        write_image(root / "day" / f"{i}.jpg")
    return root


def test_gardens_point_mini_from_argument_env_and_data_root(monkeypatch, tmp_path: Path):
    explicit = make_mini(tmp_path / "explicit", 2)
    assert len(gardens_point_mini(explicit).queries) == 2
    monkeypatch.setenv(ds.ENV_GP_MINI, str(make_mini(tmp_path / "env", 3)))
    assert len(gardens_point_mini().queries) == 3
    monkeypatch.delenv(ds.ENV_GP_MINI)
    monkeypatch.setenv(ds.ENV_DATA_ROOT, str(tmp_path / "root"))
    make_mini(tmp_path / "root" / "gardens_point_mini", 4)
    assert len(gardens_point_mini().queries) == 4


def test_gardens_point_mini_missing_lists_where_it_looked(monkeypatch, tmp_path: Path):
    monkeypatch.setattr(ds, "REPO_ROOT", tmp_path / "repo")
    with pytest.raises(FileNotFoundError) as info:
        gardens_point_mini(download=False)
    message = str(info.value)
    assert str(tmp_path / "xdg-cache" / "landmarks" / "gardens_point_mini") in message
    assert str(tmp_path / "shared" / "data" / "gardens_point_mini") in message
    assert ds.ENV_GP_MINI in message


# ----------------------------------------------------------------------------------------------
# gardens_point


def test_gardens_point_from_local_layout(tmp_path: Path):
    make_gp_layout(tmp_path / "root" / "GardensPoint", count=5)
    dataset = gardens_point(tmp_path / "root", download=False)
    assert dataset.name == "gardens_point"
    assert dataset.pair == "day_left:night_right" and dataset.tolerance == 2
    assert all(p.parent.name == "day_left" for p in dataset.database)
    assert all(p.parent.name == "night_right" for p in dataset.queries)
    assert [p.name for p in dataset.queries] == [f"Image{i:03d}.jpg" for i in range(5)]
    np.testing.assert_array_equal(dataset.ground_truth, tolerance_ground_truth(5, 5, 2))


def test_gardens_point_folders_directly_under_root_and_other_pair(tmp_path: Path):
    make_gp_layout(tmp_path / "root", count=3)
    dataset = gardens_point(tmp_path / "root", pair="night_right:day_right", tolerance=0,
                            download=False)
    assert all(p.parent.name == "night_right" for p in dataset.database)
    assert all(p.parent.name == "day_right" for p in dataset.queries)
    np.testing.assert_array_equal(dataset.ground_truth, np.eye(3, dtype=bool))


def test_gardens_point_nested_archive_folder(tmp_path: Path):
    make_gp_layout(tmp_path / "root" / "GardensPoint" / "GardensPointWalking", count=2)
    assert len(gardens_point(tmp_path / "root", download=False).database) == 2


def test_gardens_point_is_found_three_levels_deep_past_decoys(tmp_path: Path):
    root = tmp_path / "root"
    make_gp_layout(root / "__MACOSX" / "GardensPoint", 1)       # an archive's resource forks: skipped
    make_gp_layout(root / ".trash", 1)                           # hidden: skipped
    write_image(root / "a" / "day_left" / "Image000.jpg")        # a decoy with one traversal, shallower
    real = make_gp_layout(root / "b" / "c" / "d", 2)
    assert ds.find_gardens_point_dir(root) == real
    assert len(gardens_point(root, download=False).database) == 2
    # beyond the search depth only the decoy is seen, and reported as incomplete, not downloaded over
    assert ds.find_gardens_point_dir(root, max_depth=2) == root / "a"
    make_gp_layout(tmp_path / "deep" / "1" / "2" / "3" / "4" / "5", 1)
    assert ds.find_gardens_point_dir(tmp_path / "deep") is None
    assert ds.find_gardens_point_dir(tmp_path / "absent") is None


def test_a_zip_nesting_the_traversals_three_levels_deep_is_extracted(tmp_path: Path, monkeypatch):
    root = tmp_path / "root"
    placed = make_gp_zip(root / ds.GP_ARCHIVE_NAME, 2, tmp_path, top="outer/inner/GardensPoint_Walking")
    with zipfile.ZipFile(placed, "a") as zf:                     # macOS's resource forks, shallower
        for traversal in ds.GP_TRAVERSALS:
            zf.writestr(f"__MACOSX/{traversal}/._Image000.jpg", b"resource fork")
    monkeypatch.setattr(ds, "GP_IMAGES_PER_TRAVERSAL", 2)
    assert len(gardens_point(root, download=False).queries) == 2
    assert sorted(p.name for p in (root / "GardensPoint" / "day_left").iterdir()) == ["Image000.jpg", "Image001.jpg"]
    assert placed.is_file()


def test_gardens_point_unequal_traversals_is_an_error(tmp_path: Path):
    make_gp_layout(tmp_path / "root", count=3, counts={"night_right": 2})
    with pytest.raises(ValueError, match="equally many"):
        gardens_point(tmp_path / "root", download=False)


@pytest.mark.parametrize("pair", ["day_left", "day_left:night_left", "a:b:c", "DAY_LEFT:day_right"])
def test_bad_pair_lists_accepted_values(tmp_path: Path, pair: str):
    with pytest.raises(ValueError) as info:
        gardens_point(tmp_path, pair=pair, download=False)
    for name in ds.GP_TRAVERSALS:
        assert name in str(info.value)
    if pair == "day_left:night_left":
        assert "'night_left' is not one of its traversals" in str(info.value)


def assert_clear_offline_message(message: str, root: Path):
    assert str(root / "GardensPoint") in message
    assert "--data-root" in message and ds.ENV_DATA_ROOT in message
    # the flags that name a local copy, not a second set that would need a download as well
    assert "--bing-dir" in message and "gardens_point_mini" not in message


def test_absent_with_download_false_gives_one_clear_message(tmp_path: Path):
    root = tmp_path / "empty-root"
    with pytest.raises(FileNotFoundError) as info:
        gardens_point(root, download=False)
    assert_clear_offline_message(str(info.value), root)
    assert "could not fetch" not in str(info.value) and "downloading is off" in str(info.value)
    assert info.value.__cause__ is None and info.value.__context__ is None  # no chained noise
    assert not root.exists()  # nothing created when nothing can be fetched


def test_env_var_vetoes_download(monkeypatch, tmp_path: Path):
    def fail(*args, **kwargs):
        raise AssertionError("must not download")
    monkeypatch.setattr(ds, "download", fail)
    monkeypatch.setenv(ds.ENV_NO_DOWNLOAD, "1")
    with pytest.raises(FileNotFoundError, match=ds.ENV_NO_DOWNLOAD):
        gardens_point(tmp_path / "root")


def test_offline_download_failure_gives_one_clear_message(tmp_path: Path):
    root = tmp_path / "root"
    with pytest.raises(DownloadError) as info:
        gardens_point(root)  # GP_SOURCES point at a closed local port
    message = str(info.value)
    assert_clear_offline_message(message, root)
    assert UNREACHABLE in message and "offline" in message
    # the urllib traceback is summarised, not chained
    assert info.value.__cause__ is None and (info.value.__context__ is None or info.value.__suppress_context__)
    assert not (root / ds.GP_ARCHIVE_NAME).exists()


def test_offline_is_said_once_for_several_mirrors(monkeypatch, tmp_path: Path):
    monkeypatch.setattr(ds, "GP_SOURCES", (("GardensPointWalking.zip", UNREACHABLE, None),
                                           ("GardensPoint_Walking.zip", UNREACHABLE.replace(":9", ":7"), None)))
    with pytest.raises(DownloadError) as info:
        gardens_point(tmp_path / "root")
    assert str(info.value).count("are you offline?") == 1


def make_gp_zip(path: Path, count: int, scratch: Path, top: str = "GardensPoint_Walking") -> Path:
    layout = make_gp_layout(scratch / "layout-src", count)
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w") as zf:
        for image in sorted(layout.rglob("*.jpg")):
            zf.write(image, f"{top}/{image.relative_to(layout)}")
    return path


def test_download_extract_and_verify(monkeypatch, tmp_path: Path):
    archive = make_gp_zip(tmp_path / "src" / "gp.zip", 3, tmp_path)
    monkeypatch.setattr(ds, "GP_SOURCES", (("GardensPointWalking.zip", UNREACHABLE, None),
                                           ("GardensPoint_Walking.zip", archive.as_uri(), None)))
    monkeypatch.setattr(ds, "GP_IMAGES_PER_TRAVERSAL", 3)
    root = tmp_path / "root"
    dataset = gardens_point(root)
    assert (root / "GardensPoint" / "day_left" / "Image000.jpg").is_file()
    assert dataset.database[0].is_relative_to(root / "GardensPoint")
    assert len(dataset.queries) == 3
    assert sorted(p.name for p in root.iterdir()) == ["GardensPoint"]  # archive and staging gone
    monkeypatch.setattr(ds, "GP_SOURCES", (("GardensPoint_Walking.zip", UNREACHABLE, None),))
    assert len(gardens_point(root, download=False).database) == 3  # second run: offline


def test_downloaded_archive_with_wrong_layout_is_rejected_and_deleted(monkeypatch, tmp_path: Path):
    archive = make_gp_zip(tmp_path / "src" / "gp.zip", 2, tmp_path)
    monkeypatch.setattr(ds, "GP_SOURCES", (("GardensPoint_Walking.zip", archive.as_uri(), None),))  # 2, not 200
    root = tmp_path / "root"
    with pytest.raises(DownloadError, match="expected 200 images per traversal"):
        gardens_point(root)
    assert list(root.iterdir()) == []


def test_hand_placed_archive_is_used_without_network(tmp_path: Path, monkeypatch):
    root = tmp_path / "root"
    root.mkdir()
    make_gp_zip(root / ds.GP_ARCHIVE_NAME, 2, tmp_path, top="GardensPoint")
    monkeypatch.setattr(ds, "GP_IMAGES_PER_TRAVERSAL", 2)
    dataset = gardens_point(root, download=False)
    assert len(dataset.database) == 2
    assert (root / ds.GP_ARCHIVE_NAME).is_file()          # the user's zip is never deleted


def test_zenodo_named_archive_placed_by_hand_is_checked_and_kept(tmp_path: Path, monkeypatch):
    """Zenodo's file name is accepted; its published MD5 is checked; a bad one is named and kept."""
    import hashlib

    root = tmp_path / "root"
    root.mkdir()
    placed = make_gp_zip(root / "GardensPointWalking.zip", 2, tmp_path, top="GardensPoint_Walking")
    monkeypatch.setattr(ds, "GP_IMAGES_PER_TRAVERSAL", 2)
    with pytest.raises(DownloadError, match=r"(?s)does not have the published checksum.*replace it"):
        gardens_point(root, download=False)
    assert placed.is_file()
    md5 = hashlib.md5(placed.read_bytes()).hexdigest()
    monkeypatch.setitem(ds.GP_ARCHIVE_CHECKSUMS, "GardensPointWalking.zip", f"md5:{md5}")   # as if it were Zenodo's
    assert len(gardens_point(root, download=False).queries) == 2
    assert placed.is_file()


def test_a_bad_hand_placed_archive_is_kept_and_named(tmp_path: Path, monkeypatch):
    root = tmp_path / "root"
    root.mkdir()
    placed = make_gp_zip(root / ds.GP_ARCHIVE_NAME, 2, tmp_path)      # 2 per traversal, 200 expected
    with pytest.raises(DownloadError, match=r"(?s)expected 200 images.*you placed .* was kept"):
        gardens_point(root, download=False)
    assert placed.is_file()


FIRST_IMAGE = "GardensPoint_Walking/day_left/Image000.jpg"   # a member of make_gp_zip's archives


def _put_a_folder_under_a_file(archive: Path) -> None:
    with zipfile.ZipFile(archive, "a") as zf:
        zf.writestr(f"{FIRST_IMAGE}/x.txt", b"needs Image000.jpg to be a folder")


ZIP_SPOILERS = {   # ways a zip fails safe_extract's checks, before anything is written
    "encrypted": lambda archive: set_zip_field(archive, FIRST_IMAGE, "flags", ENCRYPTED_FLAG),
    "method 99": lambda archive: set_zip_field(archive, FIRST_IMAGE, "method", WINZIP_AES_METHOD),
    "file and folder": _put_a_folder_under_a_file,
}
REFUSED_FIRST_IMAGE = r"(?s)refusing to extract: member 'GardensPoint_Walking/day_left/Image000\.jpg'"


@pytest.mark.parametrize("spoil", ZIP_SPOILERS)
def test_a_hand_placed_zip_that_cannot_be_extracted_is_kept_and_named(tmp_path: Path, monkeypatch, spoil):
    root = tmp_path / "root"
    placed = make_gp_zip(root / ds.GP_ARCHIVE_NAME, 2, tmp_path)
    ZIP_SPOILERS[spoil](placed)
    as_placed = placed.read_bytes()
    monkeypatch.setattr(ds, "GP_IMAGES_PER_TRAVERSAL", 2)
    with pytest.raises(DownloadError, match=REFUSED_FIRST_IMAGE + r".*you placed at .*GardensPoint_Walking\.zip was kept"):
        gardens_point(root, download=False)
    assert placed.read_bytes() == as_placed
    assert [p.name for p in root.iterdir()] == [ds.GP_ARCHIVE_NAME]   # no GardensPoint/, no staging folder


@pytest.mark.parametrize("spoil", ZIP_SPOILERS)
def test_a_downloaded_zip_that_cannot_be_extracted_is_deleted_and_fetched_again(tmp_path: Path, monkeypatch,
                                                                                spoil):
    bad = make_gp_zip(tmp_path / "mirror" / "bad.zip", 2, tmp_path)
    ZIP_SPOILERS[spoil](bad)
    monkeypatch.setattr(ds, "GP_IMAGES_PER_TRAVERSAL", 2)
    monkeypatch.setattr(ds, "GP_SOURCES", (("GardensPoint_Walking.zip", bad.as_uri(), None),))
    root = tmp_path / "root"
    with pytest.raises(DownloadError, match=REFUSED_FIRST_IMAGE + r".*the downloaded archive was deleted"):
        gardens_point(root)
    assert list(root.iterdir()) == []
    good = make_gp_zip(tmp_path / "mirror" / "good.zip", 2, tmp_path)
    monkeypatch.setattr(ds, "GP_SOURCES", (("GardensPoint_Walking.zip", good.as_uri(), None),))
    assert len(gardens_point(root).queries) == 2               # the next run fetches it again
    assert [p.name for p in root.iterdir()] == ["GardensPoint"]


def _mini_source(tmp_path: Path) -> Path:
    """The VPR tutorial's layout (query/ = day, ref/ = night) from the real files, as a file:// mirror."""
    real = ds.REPO_ROOT.parent / "shared" / "data" / "gardens_point_mini"
    if not (real / "day").is_dir():
        pytest.skip(f"gardens_point_mini not found at {real}")
    src = tmp_path / "mirror"
    for ours, theirs in ds.GP_MINI_SOURCE_FOLDER.items():
        shutil.copytree(real / ours, src / theirs)
    return src


def test_gardens_point_mini_is_downloaded_with_checksums_when_found_nowhere(monkeypatch, tmp_path: Path):
    src = _mini_source(tmp_path)
    monkeypatch.setattr(ds, "REPO_ROOT", tmp_path / "no-repo" / "here")   # no ../shared candidate
    monkeypatch.delenv(ds.ENV_GP_MINI, raising=False)
    monkeypatch.delenv(ds.ENV_NO_DOWNLOAD, raising=False)
    monkeypatch.setenv(ds.ENV_DATA_ROOT, str(tmp_path / "root"))
    monkeypatch.setattr(ds, "GP_MINI_URL", src.as_uri() + "/{folder}/{name}")
    dataset = gardens_point_mini()
    assert len(dataset.queries) == len(dataset.database) == 10
    assert dataset.queries[0] == tmp_path / "root" / "gardens_point_mini" / "day" / "0.jpg"
    # a tampered mirror file is refused and leaves nothing behind
    shutil.rmtree(tmp_path / "root")
    (src / "ref" / "3.jpg").write_bytes(b"not the image")
    with pytest.raises(DownloadError, match=r"(?s)night/3\.jpg.*--mini-dir") as err:
        gardens_point_mini()
    assert "checksum" in str(err.value).lower() or "sha256" in str(err.value).lower()
    assert not (tmp_path / "root" / "gardens_point_mini").exists()        # no half set left
    assert not (tmp_path / "root").exists()     # nor a staging folder, nor the folder it made
    monkeypatch.setenv(ds.ENV_NO_DOWNLOAD, "1")
    with pytest.raises(FileNotFoundError, match=r"downloading is off \(\$LANDMARKS_NO_DOWNLOAD=1\)"):
        gardens_point_mini()


def test_eval_and_ablate_take_the_mini_set_from_data_root_and_download_it_there(monkeypatch, tmp_path: Path):
    """`landmarks eval gardens_point_mini --data-root DIR` and `eval.ablate --dataset
    gardens_point_mini --data-root DIR` download into DIR/gardens_point_mini, then find it there."""
    from eval.ablate import build_parser as ablate_parser
    from eval.run import build_dataset
    from landmarks.cli import build_parser as cli_parser

    src = _mini_source(tmp_path)
    monkeypatch.setattr(ds, "REPO_ROOT", tmp_path / "no-repo" / "here")   # no ../shared candidate
    monkeypatch.setattr(ds, "GP_MINI_URL", src.as_uri() + "/{folder}/{name}")
    monkeypatch.setenv(ds.ENV_DATA_ROOT, str(tmp_path / "env-root"))     # --data-root wins over it
    root = tmp_path / "flag-root"
    first = build_dataset(cli_parser().parse_args(["eval", "gardens_point_mini", "--data-root", str(root)]))
    assert first.queries[0] == root / "gardens_point_mini" / "day" / "0.jpg"
    assert not (tmp_path / "env-root").exists() and not (tmp_path / "xdg-cache").exists()
    monkeypatch.setattr(ds, "GP_MINI_URL", "http://127.0.0.1:9/{folder}/{name}")   # offline from now on
    ablate = ablate_parser().parse_args(["grid.toml", "--dataset", "gardens_point_mini", "--out", "o",
                                         "--data-root", str(root), "--no-download"])
    assert build_dataset(ablate).queries == first.queries


def test_gardens_point_mini_offline_says_where_the_whole_set_goes(monkeypatch, tmp_path: Path):
    """One line that names the folder for all 20 images (not the one that failed), and every way
    to point elsewhere, for the CLI and for Python; the BING folder too, needed right after."""
    monkeypatch.delenv(ds.ENV_GP_MINI, raising=False)
    monkeypatch.setattr(ds, "GP_MINI_URL", "http://127.0.0.1:9/{folder}/{name}")   # nothing listens
    monkeypatch.setattr(ds, "gp_mini_candidates", lambda root, data_root: [tmp_path / "root" / "gardens_point_mini"])
    with pytest.raises(DownloadError) as info:
        gardens_point_mini(data_root=tmp_path / "root")
    message = str(info.value)
    assert "\n" not in message and message.count("are you offline?") == 1
    assert f"put it by hand at {tmp_path / 'root' / 'gardens_point_mini'}; it holds day/ and night/" in message
    for way in ("--mini-dir DIR (Python: root=DIR)", ds.ENV_GP_MINI, "--data-root DIR (Python: data_root=DIR)",
                "--bing-dir"):
        assert way in message
    assert not (tmp_path / "root").exists()   # a failed fetch leaves no folder behind


def test_gardens_point_mini_is_looked_for_in_the_documented_order(monkeypatch, tmp_path: Path):
    """--mini-dir, $LANDMARKS_GP_MINI, <data root> (--data-root, $LANDMARKS_DATA_ROOT, the user
    cache), then ../shared/data beside the repository."""
    monkeypatch.setattr(ds, "REPO_ROOT", tmp_path / "repo")
    make_mini(tmp_path / "shared" / "data" / "gardens_point_mini", 1)
    assert len(gardens_point_mini(download=False).queries) == 1
    make_mini(tmp_path / "xdg-cache" / "landmarks" / "gardens_point_mini", 2)
    assert len(gardens_point_mini(download=False).queries) == 2
    monkeypatch.setenv(ds.ENV_DATA_ROOT, str(make_mini(tmp_path / "env-root" / "gardens_point_mini", 3).parent))
    assert len(gardens_point_mini(download=False).queries) == 3
    flag_root = make_mini(tmp_path / "flag-root" / "gardens_point_mini", 4).parent
    assert len(gardens_point_mini(download=False, data_root=flag_root).queries) == 4
    assert len(gardens_point_mini(download=False, data_root=tmp_path / "empty").queries) == 1   # then ../shared
    monkeypatch.setenv(ds.ENV_GP_MINI, str(make_mini(tmp_path / "env-mini", 5)))
    assert len(gardens_point_mini(data_root=flag_root).queries) == 5
    assert len(gardens_point_mini(make_mini(tmp_path / "mini-dir", 6), data_root=flag_root).queries) == 6


def test_a_mini_set_found_outside_the_named_data_root_says_where_in_one_line(monkeypatch, tmp_path: Path, capsys):
    """`landmarks eval gardens_point_mini --data-root DIR` with no DIR/gardens_point_mini/ runs on
    ../shared's copy: one line on stderr says so, instead of results that look like DIR's."""
    from eval.run import build_dataset
    from landmarks.cli import build_parser

    monkeypatch.setattr(ds, "REPO_ROOT", tmp_path / "repo")
    shared = make_mini(tmp_path / "shared" / "data" / "gardens_point_mini", 1)
    build_dataset(build_parser().parse_args(["eval", "gardens_point_mini", "--data-root", str(tmp_path / "empty")]))
    err = capsys.readouterr().err
    assert err == (f"gardens_point_mini: not under --data-root {tmp_path / 'empty'}; using the one found at "
                   f"{shared}\n")
    flag_root = make_mini(tmp_path / "flag-root" / "gardens_point_mini", 2).parent
    build_dataset(build_parser().parse_args(["eval", "gardens_point_mini", "--data-root", str(flag_root)]))
    build_dataset(build_parser().parse_args(["eval", "gardens_point_mini"]))   # no data root named: nothing to say
    assert capsys.readouterr().err == ""


MINI_OFFLINE = ("gardens_point_mini not found in {root}/gardens_point_mini or {repo}/shared/data/gardens_point_mini "
                "and downloading is off ({cause}): put it by hand at {root}/gardens_point_mini; it holds day/ and "
                "night/, each with 0.jpg..9.jpg; or pass --mini-dir DIR (Python: root=DIR) or set $LANDMARKS_GP_MINI "
                "for such a folder elsewhere, or --data-root DIR (Python: data_root=DIR) for a data root holding "
                "gardens_point_mini/; with no BING model files in the user cache, --bing-dir names the folder of "
                "ObjNessB2W8*.yml.gz too")


@pytest.mark.parametrize("flag, env, cause", [(True, None, "--no-download"),
                                              (False, "1", "$LANDMARKS_NO_DOWNLOAD=1"),
                                              (True, "yes", "--no-download and $LANDMARKS_NO_DOWNLOAD=yes")])
def test_gardens_point_mini_offline_is_one_line_naming_what_forbade_the_download(monkeypatch, tmp_path: Path,
                                                                                 flag, env, cause):
    monkeypatch.setattr(ds, "REPO_ROOT", tmp_path / "repo")
    if env:
        monkeypatch.setenv(ds.ENV_NO_DOWNLOAD, env)
    with pytest.raises(FileNotFoundError) as info:
        gardens_point_mini(download=not flag, data_root=tmp_path / "root")
    assert str(info.value) == MINI_OFFLINE.format(root=tmp_path / "root", repo=tmp_path, cause=cause)
    assert not (tmp_path / "root").exists()


def test_eval_gardens_point_mini_with_no_download_is_one_error_line(monkeypatch, tmp_path: Path, capsys):
    from landmarks.cli import main

    monkeypatch.setattr(ds, "REPO_ROOT", tmp_path / "repo")
    assert main(["eval", "gardens_point_mini", "--no-download", "--data-root", str(tmp_path / "root")]) == 2
    assert capsys.readouterr().err == "error: " + MINI_OFFLINE.format(root=tmp_path / "root", repo=tmp_path,
                                                                      cause="--no-download") + "\n"


def test_a_named_mini_folder_that_is_not_one_is_one_line(monkeypatch, tmp_path: Path):
    with pytest.raises(FileNotFoundError) as info:
        gardens_point_mini(tmp_path / "nowhere")
    assert str(info.value) == (f"gardens_point_mini not found at {tmp_path / 'nowhere'}: that folder must hold "
                               "night/ and day/ image folders (0.jpg..9.jpg)")
    monkeypatch.setenv(ds.ENV_GP_MINI, str(tmp_path / "elsewhere"))
    with pytest.raises(FileNotFoundError, match=r"^gardens_point_mini not found at \S+elsewhere \(\$LANDMARKS_GP_MINI\): "):
        gardens_point_mini()


def test_eval_says_once_that_it_uses_the_copy_beside_the_checkout(tmp_path: Path, monkeypatch, capsys):
    """`eval gardens_point` loads its three pairs from one folder: the note came three times."""
    import argparse

    from eval import run

    monkeypatch.setattr(ds, "GP_IMAGES_PER_TRAVERSAL", 2)
    monkeypatch.setattr(ds, "REPO_ROOT", tmp_path / "repo")
    monkeypatch.setattr(run, "_said", set())
    make_gp_layout(tmp_path / "shared" / "data" / "GardensPoint", 2)
    monkeypatch.delenv(ds.ENV_DATA_ROOT, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    args = argparse.Namespace(dataset="gardens_point", data_root=None, pair=None, tolerance=None, no_download=True,
                              mini_dir=None, database=None, queries=None, ground_truth=None, unmatched_queries=None)
    for pair in ("day_left:day_right", "day_right:night_right", "day_left:night_right"):
        assert len(run.build_dataset(args, pair).queries) == 2
    assert capsys.readouterr().err.count("using the copy beside the checkout") == 1


def test_gardens_point_beside_the_checkout_is_used_only_when_no_data_root_is_named(tmp_path: Path, monkeypatch):
    # a development checkout beside ../shared (as gardens_point_mini is found): the quick start's
    # `eval gardens_point` then runs offline; a named data root or $LANDMARKS_DATA_ROOT never falls back
    monkeypatch.setattr(ds, "GP_IMAGES_PER_TRAVERSAL", 2)
    monkeypatch.setattr(ds, "REPO_ROOT", tmp_path / "repo")
    make_gp_layout(tmp_path / "shared" / "data" / "GardensPoint", 2)
    monkeypatch.delenv(ds.ENV_DATA_ROOT, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))   # the default data root: empty
    said = []
    dataset = gardens_point(download=False, log=said.append)
    assert dataset.database[0].parent == tmp_path / "shared" / "data" / "GardensPoint" / "day_left"
    assert len(said) == 1 and "using the copy beside the checkout" in said[0]
    with pytest.raises(FileNotFoundError, match="not under"):
        gardens_point(tmp_path / "named", download=False)
    monkeypatch.setenv(ds.ENV_DATA_ROOT, str(tmp_path / "from-env"))
    with pytest.raises(FileNotFoundError, match="not under"):
        gardens_point(download=False)
