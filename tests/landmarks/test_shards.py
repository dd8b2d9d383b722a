"""Sharded maps (landmarks/shards.py): equal results to the in-memory map, growth by shards,
integrity checks, and a query under a memory limit far below the map's landmark data."""
import json
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from landmarks.config import CropConfig, MatchConfig, ProposalConfig, RecognizerConfig
from landmarks.database import DatabaseError, MapWriteError, PlaceDatabase
from landmarks.recognizer import ImageDescription, PlaceRecognizer
from landmarks.shards import ShardedMap, is_sharded_map, write_sharded
from test_cli import in_process


def _config(**matching):
    return RecognizerConfig(precision="fp32", proposals=ProposalConfig(source="grid", n_landmarks=12),
                            matching=MatchConfig(**matching))


@pytest.fixture(scope="module")
def rec():
    return PlaceRecognizer(_config(shortlist=8))


# landmark descriptors as the default recogniser makes them: centred and whitened to 128 values
DIM = 128


def test_the_default_recogniser_makes_landmarks_of_dim_values(rec):
    assert rec.landmark_dim == DIM


def _desc(rng, n=12, width=12, dim=DIM):
    lm = rng.standard_normal((n, dim)).astype(np.float32)
    lm /= np.linalg.norm(lm, axis=1, keepdims=True)
    hol = rng.random(1064).astype(np.float32)
    hol /= np.linalg.norm(hol)
    x0, y0 = rng.uniform(0, 500, n), rng.uniform(0, 300, n)
    boxes = np.stack([x0, y0, x0 + rng.uniform(16, 128, n), y0 + rng.uniform(16, 128, n)], 1).astype(np.float32)
    return ImageDescription(boxes=boxes, landmarks=lm, holistic=hol, image_size=(640, 480))


def _maps(rec, tmp_path, n=60, shard_size=16, seed=0):
    rng = np.random.default_rng(seed)
    db = PlaceDatabase(rec)
    for i in range(n):   # some images with too few landmarks: the fallback path is compared too
        db.add(f"img{i:03d}", _desc(rng, n=int(rng.integers(0, 13))))
    write_sharded(db, tmp_path / "map", shard_size=shard_size)
    return db, ShardedMap.open(tmp_path / "map", rec), rng


@pytest.mark.parametrize("method", ["landmarks", "holistic", "fusion"])
@pytest.mark.parametrize("shortlist", [0, 8])
def test_sharded_map_scores_equal_the_in_memory_map(tmp_path, method, shortlist):
    rec = PlaceRecognizer(_config(shortlist=shortlist))
    db, sharded, rng = _maps(rec, tmp_path)
    assert len(sharded) == 60 and sharded.keys == db.keys and len(sharded.shards) == 4   # 16+16+16+12
    for _ in range(4):
        q = _desc(rng)
        a, b = db.score_images(q, method), sharded.score_images(q, method)
        np.testing.assert_array_equal(a.scores, b.scores)
        np.testing.assert_array_equal(a.inliers, b.inliers)
        assert db.query(q, k=5, method=method) == sharded.query(q, k=5, method=method)


def test_stored_descriptions_come_back_from_the_shards(rec, tmp_path):
    db, sharded, _ = _maps(rec, tmp_path)
    for key in ("img000", "img017", "img059"):
        a, b = db.description(key), sharded.description(key)
        np.testing.assert_array_equal(a.landmarks, b.landmarks)
        np.testing.assert_array_equal(a.boxes, b.boxes)
        np.testing.assert_array_equal(a.holistic, b.holistic)
        assert a.image_size == b.image_size


def test_append_adds_shards_and_a_reopened_map_sees_them(rec, tmp_path):
    db, sharded, rng = _maps(rec, tmp_path)
    new = [(f"new{i}", _desc(rng)) for i in range(20)]
    assert sharded.append(new, shard_size=16) == 20
    for key, d in new:
        db.add(key, d)
    reopened = ShardedMap.open(tmp_path / "map", rec)
    assert [s["name"] for s in reopened.shards] == ["00000", "00001", "00002", "00003", "00004", "00005"]
    q = _desc(rng)
    for m in (sharded, reopened):
        np.testing.assert_array_equal(m.score_images(q).scores, db.score_images(q).scores)
    with pytest.raises(DatabaseError, match="already in the map"):
        reopened.append([("new3", _desc(rng))])
    with pytest.raises(DatabaseError, match="grows by whole shards"):
        reopened.add("x", _desc(rng))


def test_a_killed_append_leaves_the_previous_map(rec, tmp_path, monkeypatch):
    _, sharded, rng = _maps(rec, tmp_path)
    import landmarks.shards as shards

    def crash(*a, **k):
        raise KeyboardInterrupt   # as if the process died after the shard files, before the manifest

    monkeypatch.setattr(shards.json, "dump", crash)
    with pytest.raises(KeyboardInterrupt):
        sharded.append([(f"new{i}", _desc(rng)) for i in range(5)])
    monkeypatch.undo()
    again = ShardedMap.open(tmp_path / "map", rec)
    assert len(again) == 60 and "new0" not in again
    again.append([("new0", _desc(rng))])     # the orphan shard folder is cleared, the name reused
    assert sorted(p.name for p in (tmp_path / "map" / "shards").iterdir()) == \
        ["00000", "00001", "00002", "00003", "00004"]


def test_damaged_shards_are_refused_naming_the_file(rec, tmp_path):
    _maps(rec, tmp_path)
    shard = tmp_path / "map" / "shards" / "00001"
    holistic = shard / "holistic.npy"
    data = bytearray(holistic.read_bytes())
    data[-3] ^= 0xFF                      # same size, other content: only the hash sees it
    holistic.write_bytes(bytes(data))
    with pytest.raises(DatabaseError, match=r"00001/holistic.npy: its SHA-256 differs"):
        ShardedMap.open(tmp_path / "map", rec)


def test_a_file_where_the_shards_folder_should_be_is_a_missing_shard(rec, tmp_path):
    _maps(rec, tmp_path)
    shards = tmp_path / "map" / "shards"
    shutil.rmtree(shards)
    shards.write_text("not a folder")
    with pytest.raises(DatabaseError, match=r"shards/00000/.*: missing \(the map's manifest lists it\)"):
        ShardedMap.open(tmp_path / "map", rec)


def test_truncated_or_flipped_landmark_data_is_caught(rec, tmp_path):
    _, _, rng = _maps(rec, tmp_path)
    lm = tmp_path / "map" / "shards" / "00002" / "landmarks.npy"
    data = bytearray(lm.read_bytes())
    lm.write_bytes(bytes(data[:-10]))
    with pytest.raises(DatabaseError, match=r"00002/landmarks.npy: .*manifest says"):
        ShardedMap.open(tmp_path / "map", rec)
    nan16 = np.array([np.nan], np.float16).tobytes()
    data[-200:-198] = nan16               # a NaN the quick open does not read, the query does
    lm.write_bytes(bytes(data))
    opened = ShardedMap.open(tmp_path / "map", PlaceRecognizer(_config(shortlist=0)))   # reads every row
    with pytest.raises(DatabaseError, match=r"00002/landmarks.npy: landmarks contain NaN"):
        opened.score_images(_desc(rng), "landmarks")
    with pytest.raises(DatabaseError, match=r"00002/landmarks.npy: its SHA-256 differs"):
        opened.verify_data()


def test_opening_checks_the_manifest_and_the_recogniser(rec, tmp_path):
    _maps(rec, tmp_path)
    folder = tmp_path / "map"
    other = PlaceRecognizer(RecognizerConfig(precision="fp32", proposals=ProposalConfig(source="grid", n_landmarks=30)))
    with pytest.raises(DatabaseError, match="other describing options"):
        ShardedMap.open(folder, other)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["version"] = 99
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatabaseError, match="version 99"):
        ShardedMap.open(folder, rec)
    (folder / "manifest.json").write_text("{not json")
    with pytest.raises(DatabaseError, match="not a readable manifest"):
        ShardedMap.open(folder, rec)
    with pytest.raises(DatabaseError, match="not a sharded map"):
        ShardedMap.open(tmp_path, rec)
    assert is_sharded_map(folder) and not is_sharded_map(tmp_path)


def _rec_with(n_landmarks, **config):
    return PlaceRecognizer(RecognizerConfig(precision="fp32", proposals=ProposalConfig(source="grid",
                                                                                       n_landmarks=n_landmarks),
                                            matching=MatchConfig(shortlist=8), **config))


def test_sharding_a_map_opened_with_other_options_keeps_the_maps_options(rec, tmp_path):
    """db shard --allow-config-change wrote the recogniser's options (and width) into the new
    manifest: a map of 12-landmark images said 30, was 30 wide, and refused its own config."""
    rng = np.random.default_rng(31)
    db = PlaceDatabase(rec)
    for i in range(5):
        db.add(f"img{i}", _desc(rng, n=12))
    db.save(tmp_path / "m.npz")
    wide = _rec_with(30)
    write_sharded(PlaceDatabase.load(tmp_path / "m.npz", wide, allow_config_change=True), tmp_path / "sh")
    manifest = json.loads((tmp_path / "sh" / "manifest.json").read_text())
    assert manifest["config"]["proposals"]["n_landmarks"] == 12 and manifest["pad"] == 12
    assert [s["proposals.n_landmarks"] for s in manifest["describing_configs"]] == [12]
    assert len(ShardedMap.open(tmp_path / "sh", rec)) == 5
    with pytest.raises(DatabaseError, match=r"proposals.n_landmarks = 12 in the map, 30 now"):
        ShardedMap.open(tmp_path / "sh", wide)


def test_append_with_other_options_is_allowed_when_asked_and_recorded_as_a_mix(rec, tmp_path):
    """ShardedMap.append refused other options even when the map was opened allowing them."""
    _, _, rng = _maps(rec, tmp_path, n=20)            # 12 landmarks wide
    folder = tmp_path / "map"
    narrow = _rec_with(8)
    with pytest.raises(DatabaseError, match="other describing options"):
        ShardedMap.open(folder, narrow)
    m = ShardedMap.open(folder, narrow, allow_config_change=True)
    new = _desc(rng, n=8)
    assert m.append([("new", new)]) == 1
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["config"]["proposals"]["n_landmarks"] == 12 and manifest["pad"] == 12
    assert [s["proposals.n_landmarks"] for s in manifest["describing_configs"]] == [12, 8]
    assert [s["proposals.n_landmarks"] for s in m.describing_configs] == [12, 8]
    with pytest.raises(DatabaseError, match=r"mixes images described with 2 different sets"):
        ShardedMap.open(folder, rec)
    reopened = ShardedMap.open(folder, rec, allow_config_change=True)
    assert len(reopened) == 21 and reopened.query(new, k=1)[0].key == "new"
    # shards cannot widen: refused before describing (check_width) or at the first wider image
    wide = ShardedMap.open(folder, _rec_with(30), allow_config_change=True)
    with pytest.raises(DatabaseError, match="hold up to 12 landmarks per image and cannot widen"):
        wide.check_width(30)
    with pytest.raises(DatabaseError, match="'w1' has 30 landmarks, more than the 12"):
        wide.append([("w1", _desc(rng, n=30)), ("w2", "never-described.jpg")])
    assert len(ShardedMap.open(folder, rec, allow_config_change=True)) == 21


def test_write_sharded_refuses_a_used_folder(rec, tmp_path):
    db, _, _ = _maps(rec, tmp_path)
    with pytest.raises(DatabaseError, match="already a sharded map"):
        write_sharded(db, tmp_path / "map")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(DatabaseError, match="not empty"):
        write_sharded(db, tmp_path / "other")
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"


CHILD = textwrap.dedent("""
    import json, resource, sys
    import numpy as np
    from landmarks.config import CropConfig, MatchConfig, ProposalConfig, RecognizerConfig
    from landmarks.recognizer import ImageDescription, PlaceRecognizer
    from landmarks.shards import ShardedMap
    folder, queries, budget = sys.argv[1], sys.argv[2], int(sys.argv[3])
    rec = PlaceRecognizer(RecognizerConfig(precision="fp32", proposals=ProposalConfig(source="grid", n_landmarks=50),
                                           crops=CropConfig(whiten=False), matching=MatchConfig(shortlist=20)))
    m = ShardedMap.open(folder, rec)
    q = dict(np.load(queries))
    descs = [ImageDescription(boxes=q["boxes"][i], landmarks=q["landmarks"][i], holistic=q["holistic"][i],
                              image_size=(640, 480)) for i in range(len(q["holistic"]))]
    m.query(descs[0], k=3)                     # warm up: thread pools and arenas exist before the limit
    vm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmSize")) * 1024
    resource.setrlimit(resource.RLIMIT_AS, (vm + budget, vm + budget))
    out = [[(r.key, r.score) for r in m.query(d, k=3)] for d in descs]
    try:                                       # the limit binds: reading every landmark does not fit
        m._readers["landmarks"][:]
        out.append("read all")
    except MemoryError:
        out.append("limit holds")
    print(json.dumps(out))
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="address-space limit and /proc are Linux's")
def test_a_query_succeeds_with_memory_far_below_the_maps_landmark_data(tmp_path):
    rec = PlaceRecognizer(RecognizerConfig(precision="fp32", proposals=ProposalConfig(source="grid", n_landmarks=50),
                                           crops=CropConfig(whiten=False), matching=MatchConfig(shortlist=20)))
    rng = np.random.default_rng(5)
    db = PlaceDatabase(rec)
    for i in range(1300):                      # 1,300 x 50 x 1,064 float16 (unwhitened): 138 MB of landmarks
        db.add(f"p{i}", _desc(rng, n=50, dim=1064))
    write_sharded(db, tmp_path / "map", shard_size=250)
    data = sum(f.stat().st_size for f in (tmp_path / "map" / "shards").rglob("landmarks.npy"))
    budget = 40 * 2**20
    assert data >= 3 * budget
    queries = [_desc(rng, n=50, dim=1064) for _ in range(3)]
    np.savez(tmp_path / "q.npz", **{k: np.stack([getattr(d, k) for d in queries])
                                   for k in ("boxes", "landmarks", "holistic")})
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    run = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path / "map"), str(tmp_path / "q.npz"), str(budget)],
                         capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got[-1] == "limit holds"
    want = [[[r.key, r.score] for r in db.query(d, k=3)] for d in queries]
    # the same answers; the scores once differed by 1e-8 on a loaded machine (float rounding of
    # another summation order, we suppose), so they are compared to 1e-6
    assert [[key for key, _ in q] for q in got[:-1]] == [[key for key, _ in q] for q in want]
    np.testing.assert_allclose([[score for _, score in q] for q in got[:-1]],
                               [[score for _, score in q] for q in want], rtol=1e-6)


# -- the command line: db add --sharded, db shard, db info --verify, query and relocalise ---------

@pytest.fixture
def grid_config(tmp_path):
    path = tmp_path / "grid.toml"   # grid proposals: no BING model needed
    path.write_text('precision = "fp32"\n[proposals]\nsource = "grid"\nn_landmarks = 12\n')
    return path


def _mini(kind):
    from shared_data import GP_MINI

    folder = GP_MINI / kind
    if not folder.is_dir():
        pytest.skip(f"gardens_point_mini not found at {GP_MINI}")
    return folder


def test_cli_builds_queries_and_verifies_a_sharded_map_like_a_map_file(capsys, monkeypatch, tmp_path, grid_config):
    day, night = _mini("day"), _mini("night")
    query = sorted(night.iterdir())[3]
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", tmp_path / "map", day, "--sharded", "--shard-size", 4,
                        "--config", grid_config)
    assert rc == 0, err
    assert "added 10 images" in out
    rc, out, _ = in_process(capsys, monkeypatch, "db", "info", tmp_path / "map", "--verify", "--config", grid_config)
    info = json.loads(out)
    assert rc == 0 and info["n_images"] == 10 and info["shard_images"] == [4, 4, 2]
    assert info["verified"] == "every file's SHA-256"
    assert in_process(capsys, monkeypatch, "db", "add", tmp_path / "map.npz", day, "--config", grid_config)[0] == 0
    rc, out, err = in_process(capsys, monkeypatch, "db", "shard", tmp_path / "map.npz", tmp_path / "copy", "--shard-size", 3,
                        "--config", grid_config)
    assert rc == 0 and "10 images in 4 shard(s)" in out, err
    answers = [in_process(capsys, monkeypatch, "db", "query", m, query, "-k", 4, "--config", grid_config)
               for m in (tmp_path / "map.npz", tmp_path / "map", tmp_path / "copy")]
    assert all(a[0] == 0 for a in answers) and answers[0][1] == answers[1][1] == answers[2][1]
    best = float(answers[0][1].split()[0]) - 0.0001   # printed to 4 places: just below the score itself
    rc, out, _ = in_process(capsys, monkeypatch, "relocalise", tmp_path / "map", query, "--threshold", best, "--config", grid_config)
    assert rc == 0 and out.split()[0] == answers[0][1].split()[1]


def test_cli_an_allowed_config_change_is_recorded_as_a_mix(capsys, monkeypatch, tmp_path, grid_config):
    """After db add --allow-config-change the map said it was built with the new options: it
    then refused the config of 10 of its 11 images, with a false reason, and took the other."""
    day, night = _mini("day"), _mini("night")
    grid20 = tmp_path / "grid20.toml"
    grid20.write_text('precision = "fp32"\n[proposals]\nsource = "grid"\nn_landmarks = 20\n')
    query = sorted(night.iterdir())[0]
    assert in_process(capsys, monkeypatch, "db", "add", tmp_path / "m.npz", day, "--config", grid_config)[0] == 0
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", tmp_path / "m.npz", query, "--key", "path",
                              "--config", grid20, "--allow-config-change")
    assert rc == 0 and "11 in" in out, err
    for config, now in ((grid_config, 12), (grid20, 20)):
        rc, out, err = in_process(capsys, monkeypatch, "db", "query", tmp_path / "m.npz", query, "--config", config)
        assert rc == 2 and "mixes images described with 2 different sets of describing options" in err, err
        assert f"proposals.n_landmarks = 12 / 20 in the map, {now} now" in err
    rc, out, err = in_process(capsys, monkeypatch, "db", "query", tmp_path / "m.npz", query, "-k", 1,
                              "--config", grid_config, "--allow-config-change")
    assert rc == 0 and out.split()[1] == str(query), err


def test_cli_sharded_add_passes_allow_config_change_on_and_refuses_a_wider_one_first(capsys, monkeypatch, tmp_path,
                                                                                  grid_config):
    """Sharded db add --allow-config-change was refused after describing every image, with an
    error asking for the flag that was passed."""
    from landmarks.recognizer import PlaceRecognizer

    day, night = _mini("day"), _mini("night")
    narrow, wide = tmp_path / "grid8.toml", tmp_path / "grid30.toml"
    for path, n in ((narrow, 8), (wide, 30)):
        path.write_text(f'precision = "fp32"\n[proposals]\nsource = "grid"\nn_landmarks = {n}\n')
    query = sorted(night.iterdir())[0]
    assert in_process(capsys, monkeypatch, "db", "add", tmp_path / "map", day, "--sharded",
                      "--config", grid_config)[0] == 0
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", tmp_path / "map", query, "--key", "path",
                              "--config", narrow, "--allow-config-change")
    assert rc == 0 and "added 1 image" in out and "11 in" in out, err
    manifest = json.loads((tmp_path / "map" / "manifest.json").read_text())
    assert [s["proposals.n_landmarks"] for s in manifest["describing_configs"]] == [12, 8]
    described = []
    real = PlaceRecognizer.describe_many
    monkeypatch.setattr(PlaceRecognizer, "describe_many", lambda self, items, on_error=None:
                        described.append(items) or real(self, items, on_error))
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", tmp_path / "map", night, "--key", "path",
                              "--config", wide, "--allow-config-change")
    assert rc == 2 and "hold up to 12 landmarks per image and cannot widen" in err
    assert "--allow-config-change" not in err
    assert described == []                            # refused before describing any image


def test_cli_appends_to_a_sharded_map_and_keeps_full_shards_when_interrupted(capsys, tmp_path, grid_config,
                                                                             monkeypatch):
    from landmarks.recognizer import PlaceRecognizer

    day, night = _mini("day"), _mini("night")
    assert in_process(capsys, monkeypatch, "db", "add", tmp_path / "map", day, "--sharded", "--config", grid_config)[0] == 0
    real = PlaceRecognizer.describe_many
    calls = []

    def stop_at_sixth(self, items, on_error=None):
        calls.append(items)
        if len(calls) == 6:
            raise KeyboardInterrupt
        return real(self, items, on_error)

    monkeypatch.setattr(PlaceRecognizer, "describe_many", stop_at_sixth)
    rc, out, err = in_process(capsys, monkeypatch, "db", "add", tmp_path / "map", night, "--key", "path", "--shard-size", 4,
                        "--config", grid_config)
    assert rc == 130 and "saved the 5 image(s)" in err
    rc, out, _ = in_process(capsys, monkeypatch, "db", "info", tmp_path / "map", "--config", grid_config)
    assert json.loads(out)["shard_images"] == [10, 4, 1]


@pytest.mark.parametrize("args, mentions", [
    (["db", "add", "FILE", "IMAGES", "--sharded"], "--sharded needs a folder"),
    (["db", "query", "DIR", "IMAGE"], "not a sharded map"),
    (["db", "add", "DIR/map", "IMAGES", "--sharded", "--shard-size", "0"], "--shard-size"),
])
def test_cli_sharded_map_mistakes_fail_in_one_line(capsys, monkeypatch, tmp_path, grid_config, args, mentions):
    day = _mini("day")
    (tmp_path / "file.npz").write_bytes(b"x")
    image = sorted(day.iterdir())[0]
    subst = {"FILE": tmp_path / "file.npz", "IMAGES": day, "DIR": tmp_path, "IMAGE": image, "DIR/map": tmp_path / "m"}
    rc, out, err = in_process(capsys, monkeypatch, *[subst.get(a, a) for a in args], "--config", grid_config)
    assert rc == 2 and "Traceback" not in err and mentions in err
    assert (tmp_path / "file.npz").read_bytes() == b"x"


def test_a_faiss_shortlist_reads_only_the_shortlisted_rows(tmp_path, monkeypatch):
    pytest.importorskip("faiss")
    from landmarks.shards import RowReader

    rec = PlaceRecognizer(_config(shortlist=8, shortlist_index="faiss_flat"))
    db, sharded, rng = _maps(rec, tmp_path)
    read = []
    real = RowReader.__getitem__

    def counting(self, index):
        out = real(self, index)
        if self.name == "landmarks":
            read.append(len(out))
        return out

    monkeypatch.setattr(RowReader, "__getitem__", counting)
    for _ in range(3):
        q = _desc(rng)
        assert sharded.query(q, k=5) == db.query(q, k=5)
    assert read == [8, 8, 8]      # the shortlist's rows, never the map's 60


def test_int8_storage_shards_score_as_the_in_memory_map(tmp_path):
    rec = PlaceRecognizer(RecognizerConfig(precision="fp32", proposals=ProposalConfig(source="grid", n_landmarks=12),
                                           crops=CropConfig(centre=False), matching=MatchConfig(shortlist=8,
                                                                                                storage="int8")))
    rng = np.random.default_rng(2)
    db = PlaceDatabase(rec)
    for i in range(30):
        d = _desc(rng, dim=1064)
        db.add(f"i{i}", ImageDescription(boxes=d.boxes, landmarks=np.abs(d.landmarks), holistic=d.holistic,
                                         image_size=d.image_size))
    write_sharded(db, tmp_path / "map", shard_size=7)
    sharded = ShardedMap.open(tmp_path / "map", rec)
    assert sharded.storage == "int8" and len(sharded.shards) == 5
    for _ in range(3):
        q = _desc(rng, dim=1064)
        q = ImageDescription(boxes=q.boxes, landmarks=np.abs(q.landmarks), holistic=q.holistic, image_size=q.image_size)
        np.testing.assert_array_equal(db.score_images(q).scores, sharded.score_images(q).scores)
    np.testing.assert_array_equal(db.description("i4").landmarks, sharded.description("i4").landmarks)


# -- found in review: hostile or damaged files, crashes, permissions, duplicate keys --------------

def test_hostile_manifests_and_damaged_small_files_are_one_database_error(rec, tmp_path):
    _maps(rec, tmp_path)
    folder = tmp_path / "map"
    good = (folder / "manifest.json").read_text()

    def refused(manifest_text, match):
        (folder / "manifest.json").write_text(manifest_text)
        with pytest.raises(DatabaseError, match=match):
            ShardedMap.open(folder, rec).verify_data()
        (folder / "manifest.json").write_text(good)

    refused("[" * 200_000, "not a readable manifest")             # nesting deep enough for a RecursionError
    for change in ({"name": "../../x"}, {"name": "\u00b2\u00b2\u00b2\u00b2\u00b2"}, {"name": "00000"}):
        m = json.loads(good)
        m["shards"][1].update(change)                              # outside the folder, non-ASCII digits, twice
        refused(json.dumps(m), "corrupt manifest")
    m = json.loads(good)
    m["shards"][0]["files"]["../../../etc/hostname"] = {"bytes": 1, "sha256": "0" * 64}
    refused(json.dumps(m), "corrupt manifest")                     # verify never reads a listed path
    header = folder / "shards" / "00000" / "sizes.npy"
    data = bytearray(header.read_bytes())
    data[12] = ord("!")                                            # inside the header's dict
    header.write_bytes(bytes(data))
    with pytest.raises(DatabaseError, match=r"00000/sizes.npy: not a readable .npy header"):
        ShardedMap.open(folder, rec)


def test_a_first_append_killed_midway_leaves_a_map_to_retry(rec, tmp_path, monkeypatch):
    """Appending (db add --sharded, db build) keeps an empty map to append to again."""
    import landmarks.shards as shards

    rng = np.random.default_rng(4)
    db = PlaceDatabase(rec)
    for i in range(5):
        db.add(f"k{i}", _desc(rng))

    def killed(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(shards, "_write_shard", killed)
    with pytest.raises(KeyboardInterrupt):
        ShardedMap(rec, tmp_path / "map").append([(k, db.description(k)) for k in db.keys])
    monkeypatch.undo()
    empty = ShardedMap.open(tmp_path / "map", rec)                 # an empty map, not a dead folder
    assert len(empty) == 0 and empty.query(_desc(rng)) == []
    assert empty.append([(k, db.description(k)) for k in db.keys]) == 5
    assert len(ShardedMap.open(tmp_path / "map", rec)) == 5
    assert not list((tmp_path / "map").glob(".manifest.json.*.tmp"))


@pytest.mark.parametrize("existed", [False, True])
def test_a_new_sharded_map_that_fails_midway_leaves_its_folder_as_it_was(rec, tmp_path, monkeypatch, existed):
    """write_sharded (db shard) on a full disk: nothing of the new map stays, so the same
    command runs again; the error names the map and how many images it keeps."""
    import landmarks.shards as shards

    rng = np.random.default_rng(4)
    db = PlaceDatabase(rec)
    for i in range(5):
        db.add(f"k{i}", _desc(rng))
    folder = tmp_path / "map"
    if existed:
        folder.mkdir()

    def full_disk(*a, **k):
        raise OSError("106400 requested and 28608 written")   # numpy's short write: no errno, no name

    monkeypatch.setattr(shards, "_write_shard", full_disk)
    with pytest.raises(MapWriteError, match=r"cannot write the map .*map: .*written \(the disk full\?\)$"):
        write_sharded(db, folder, shard_size=2)
    monkeypatch.undo()
    assert [p.name for p in folder.iterdir()] == [".manifest.json.lock"]     # the lock file only
    write_sharded(db, folder, shard_size=2)
    assert len(ShardedMap.open(folder, rec)) == 5


def test_a_new_sharded_map_is_not_written_into_a_folder_with_other_files(rec, tmp_path):
    folder = tmp_path / "notes"
    folder.mkdir()
    (folder / "mine.txt").write_text("keep me")
    db = PlaceDatabase(rec)
    db.add("k0", _desc(np.random.default_rng(0)))
    with pytest.raises(DatabaseError, match="not empty and not a sharded map"):
        write_sharded(db, folder)
    assert (folder / "mine.txt").read_text() == "keep me" and sorted(p.name for p in folder.iterdir()) == ["mine.txt"]


def test_maps_are_readable_as_the_umask_allows(rec, tmp_path):
    old = os.umask(0o022)
    try:
        _maps(rec, tmp_path)
    finally:
        os.umask(old)
    folder = tmp_path / "map"
    assert (folder / "manifest.json").stat().st_mode & 0o777 == 0o644
    assert (folder / "shards" / "00000").stat().st_mode & 0o777 == 0o755


def test_a_key_the_map_holds_is_refused_before_writing(rec, tmp_path):
    from landmarks.shards import append_shards

    _, sharded, rng = _maps(rec, tmp_path)
    batch = PlaceDatabase(rec)
    batch.add("img003", _desc(rng))
    with pytest.raises(DatabaseError, match="'img003' is already in the map"):
        append_shards(tmp_path / "map", batch)
    assert len(ShardedMap.open(tmp_path / "map", rec)) == 60


def test_reads_are_completed_when_the_system_returns_part_of_a_block(rec, tmp_path, monkeypatch):
    import io

    db, sharded, rng = _maps(rec, tmp_path, shard_size=60)
    real_open = open

    class Trickle(io.FileIO):
        def readinto(self, b):   # as a read over ~2 GiB does on Linux: part of what was asked
            return super().readinto(memoryview(b)[:max(1, len(b) // 3)])

    def opener(path, mode="r", *args, **kw):
        return Trickle(path, "rb") if str(path).endswith("landmarks.npy") and mode == "rb" else real_open(path, mode, *args, **kw)

    import builtins
    monkeypatch.setattr(builtins, "open", opener)
    q = _desc(rng)
    np.testing.assert_array_equal(sharded.score_images(q, "landmarks").scores, db.score_images(q, "landmarks").scores)


def test_an_append_reads_only_the_new_shard(rec, tmp_path, monkeypatch):
    import landmarks.shards as shards

    _, sharded, rng = _maps(rec, tmp_path)
    hashed = []
    real = shards._check_hash
    monkeypatch.setattr(shards, "_check_hash", lambda path, record: hashed.append(path.parent.name) or real(path, record))
    sharded.append([("one_more", _desc(rng))])
    assert set(hashed) == {"00004"}               # not the four shards it had
    assert "one_more" in sharded and len(sharded) == 61


def test_append_refuses_what_is_not_key_image_pairs(rec, tmp_path):
    _, sm, rng = _maps(rec, tmp_path, n=5)
    desc = _desc(rng)
    for items, mentions in ((desc, "pairs$"), ([desc], "pairs$"), ({"ab": desc}, "pass its .items()")):
        # a dict iterated its keys: "ab" became key "a" with image path "b"
        with pytest.raises(TypeError, match=mentions):
            sm.append(items)
    assert len(sm) == 5 and sm.append([("new", desc)]) == 1 and len(ShardedMap.open(tmp_path / "map", rec)) == 6


def test_a_bad_shard_size_writes_nothing(rec, tmp_path):
    db = PlaceDatabase(rec)
    db.add("a", _desc(np.random.default_rng(3)))
    for size in (2.5, "4", 0):
        with pytest.raises(ValueError, match="shard_size must be a positive integer"):
            write_sharded(db, tmp_path / "new", shard_size=size)
        assert not (tmp_path / "new").exists()    # so a retry with a good size is not refused
    write_sharded(db, tmp_path / "new", shard_size=4)
    assert len(ShardedMap.open(tmp_path / "new", rec)) == 1


@pytest.mark.parametrize("case, said", [
    ("file", "a file, not a folder; db shard writes a new folder"),
    ("under_file", "the folder cannot be created ({blocker} is a file, not a folder)"),
    ("not_empty", "a folder that is not empty and not a sharded map"),
    ("sharded", "already a sharded map"),
    ("immutable", "the folder cannot be created ({parent} is not writable)"),
])
def test_db_shard_checks_its_output_folder_before_reading_the_map(case, said, capsys, monkeypatch, tmp_path,
                                                                  grid_config):
    """It used to read the map, then fail with a bare '[Errno 17] File exists' or '[Errno 1] ...'."""
    import subprocess

    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    parent = tmp_path / "locked"
    parent.mkdir()
    out = {"file": blocker, "under_file": blocker / "sharded", "not_empty": tmp_path / "full",
           "sharded": tmp_path / "map", "immutable": parent / "sharded"}[case]
    if case == "not_empty":
        out.mkdir()
        (out / "notes.txt").write_text("keep me")
    if case == "sharded":
        db = PlaceDatabase(PlaceRecognizer(_config()))
        db.add("a", _desc(np.random.default_rng(0), 4))
        write_sharded(db, out)
    if case == "immutable" and subprocess.run(["chattr", "+i", str(parent)], capture_output=True).returncode:
        pytest.skip("chattr +i is not available here")
    monkeypatch.setattr(PlaceDatabase, "load", lambda *a, **kw: pytest.fail("the map was read first"))
    try:
        rc, out_text, err = in_process(capsys, monkeypatch, "db", "shard", tmp_path / "map.npz", out,
                                       "--config", grid_config)
    finally:
        if case == "immutable":
            subprocess.run(["chattr", "-i", str(parent)], check=True)
    assert rc == 2 and err.startswith(f"error: {out}: {said.format(blocker=blocker, parent=parent)}"), err
    assert len(err.splitlines()) == 1 and "Errno" not in err
    assert blocker.read_text() == "not a folder" and not (parent / "sharded").exists()


def test_a_map_another_writer_finished_first_is_refused_and_kept(rec, tmp_path, monkeypatch):
    """Two `db shard` runs into one new folder: the one that takes the lock second finds the
    other's map and refuses, without removing it (its checks ran before the lock, and its
    clean-up deleted the finished map)."""
    import contextlib

    import landmarks.shards as shards

    rng = np.random.default_rng(6)
    theirs, mine = PlaceDatabase(rec), PlaceDatabase(rec)
    for i in range(3):
        theirs.add(f"t{i}", _desc(rng))
        mine.add(f"m{i}", _desc(rng))
    folder = tmp_path / "map"
    real_lock = shards.map_lock
    raced = []

    @contextlib.contextmanager
    def lock_taken_after_the_other_writer(path, *a, **k):
        if not raced:   # the other writer gets there first, between our check and our lock
            raced.append(True)
            monkeypatch.setattr(shards, "map_lock", real_lock)
            write_sharded(theirs, folder)
        with real_lock(path, *a, **k) as held:
            yield held

    monkeypatch.setattr(shards, "map_lock", lock_taken_after_the_other_writer)
    with pytest.raises(DatabaseError, match="already a sharded map"):
        write_sharded(mine, folder)
    assert ShardedMap.open(folder, rec).keys == ["t0", "t1", "t2"]


def test_db_shard_says_once_why_a_write_failed(capsys, monkeypatch, tmp_path, grid_config):
    """A failed write's own message (naming the map and the cause) is not wrapped again; an
    error from elsewhere is put in the same words."""
    import landmarks.shards as shards

    rec = PlaceRecognizer(RecognizerConfig.from_toml(grid_config))
    db = PlaceDatabase(rec)
    db.add("a", _desc(np.random.default_rng(1), 12))
    db.save(tmp_path / "map.npz")

    def full_disk(*a, **k):
        raise OSError("106400 requested and 28608 written")

    def refused(*a, **k):
        raise PermissionError(13, "Permission denied")

    for fault, said in ((full_disk, "cannot write the map {out}: 106400 requested and 28608 written (the disk full?)"),
                        (refused, "cannot write the sharded map {out}: Permission denied")):
        out = tmp_path / fault.__name__
        monkeypatch.setattr(shards, "_write_shard" if fault is full_disk else "append_shards", fault)
        rc, _, err = in_process(capsys, monkeypatch, "db", "shard", tmp_path / "map.npz", out, "--config", grid_config)
        monkeypatch.undo()
        assert rc == 2 and err == f"error: {said.format(out=out)}\n", err
