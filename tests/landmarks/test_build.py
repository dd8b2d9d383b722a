"""Building a sharded map (landmarks/build.py): every engine writes the same bytes, bad images
are skipped and listed, and a killed build resumes into the map an uninterrupted one writes."""
import shutil
from pathlib import Path

import pytest

from landmarks.build import BuildError, build_map, chunked
from landmarks.config import ProposalConfig, RecognizerConfig
from landmarks.recognizer import PlaceRecognizer
from landmarks.shards import ShardedMap

from shared_data import BING_DIR, GP_MINI, needs_bing
from test_cli import in_process


def _files(tmp_path: Path) -> list[tuple[str, Path]]:
    """gardens_point_mini's 20 images plus one corrupt file, keyed folder/name."""
    if not (GP_MINI / "day").is_dir():
        pytest.skip(f"gardens_point_mini not found at {GP_MINI}")
    src = tmp_path / "images"
    for kind in ("day", "night"):
        shutil.copytree(GP_MINI / kind, src / kind)
    (src / "night" / "zz_broken.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    return [(f"{p.parent.name}/{p.name}", p) for p in sorted(src.rglob("*.jpg"))]


def _kill_at_third_chunk(monkeypatch):
    """Make build_map's third chunk raise KeyboardInterrupt, as a killed build; returns the real describe_chunk."""
    import landmarks.build as build

    real, calls = build.describe_chunk, []

    def killed(recognizer, chunk):
        calls.append(chunk)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(recognizer, chunk)

    monkeypatch.setattr(build, "describe_chunk", killed)
    return real


def _config() -> RecognizerConfig:
    # building is what is tested, not the landmark count: 50 boxes (not the default's 200) keep it quick
    return RecognizerConfig(proposals=ProposalConfig(bing_dir=str(BING_DIR), allow_download=False, n_landmarks=50))


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and not p.name.endswith(".lock")}


def test_chunks_keep_the_order_and_the_last_is_shorter():
    items = [(str(i), f"{i}.jpg") for i in range(7)]
    assert [[k for k, _ in c] for c in chunked(items, 3)] == [["0", "1", "2"], ["3", "4", "5"], ["6"]]
    with pytest.raises(ValueError, match="shard_size"):
        chunked(items, 0)


@needs_bing
def test_ray_workers_write_the_same_map_as_one_process_and_list_bad_images(tmp_path):
    pytest.importorskip("ray")
    items = _files(tmp_path)
    cfg = _config()
    local = build_map(cfg, items, tmp_path / "local", engine="local", shard_size=6)
    ray = build_map(cfg, items, tmp_path / "ray", engine="ray", workers=2, shard_size=6)
    for report in (local, ray):
        assert report.added == 20 and report.shards_written == 4
        assert [Path(p).name for p, _ in report.skipped] == ["zz_broken.jpg"]
        assert "zz_broken.jpg" in report.skipped[0][1]
    assert _tree(tmp_path / "local") == _tree(tmp_path / "ray")
    assert len(ShardedMap.open(tmp_path / "ray", PlaceRecognizer(cfg))) == 20


@needs_bing
def test_a_killed_build_resumes_into_the_same_map(tmp_path, monkeypatch):
    import landmarks.build as build

    items = _files(tmp_path)
    cfg = _config()
    rec = PlaceRecognizer(cfg)
    build_map(cfg, items, tmp_path / "whole", shard_size=6, recognizer=rec)
    real = _kill_at_third_chunk(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        build_map(cfg, items, tmp_path / "resumed", shard_size=6, recognizer=rec)
    assert len(ShardedMap.open(tmp_path / "resumed", rec).shards) == 2
    monkeypatch.setattr(build, "describe_chunk", real)
    report = build_map(cfg, items, tmp_path / "resumed", shard_size=6, recognizer=rec)
    assert report.shards_before == 2 and report.shards_written == 2 and report.added == 8   # 6 + 3 images, one broken
    assert _tree(tmp_path / "resumed") == _tree(tmp_path / "whole")


def test_engine_and_workers_are_checked(tmp_path):
    with pytest.raises(ValueError, match="engine"):
        build_map(RecognizerConfig(), [], tmp_path / "m", engine="dask")
    with pytest.raises(ValueError, match="workers"):
        build_map(RecognizerConfig(), [], tmp_path / "m", workers=0)


def test_ray_missing_is_one_clear_error(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kw):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("no ray here")
        return real_import(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    rec = PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid")))
    with pytest.raises(BuildError, match="pip install ray"):
        build_map(rec.config, [("a", tmp_path / "a.jpg")], tmp_path / "m", engine="ray", recognizer=rec)
    assert not (tmp_path / "m").exists()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_cluster_address_goes_to_ray_init_instead_of_a_local_instance(tmp_path, monkeypatch):
    """--address: Ray joins that cluster (no num_cpus of its own); something must answer there."""
    import socket

    ray = pytest.importorskip("ray")
    seen = {}

    def fake_init(**kw):
        seen.update(kw)
        raise RuntimeError("stop here: no cluster in a test")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", fake_init)
    rec = PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid")))
    with socket.socket() as server:          # a port that answers, standing in for a cluster's head
        server.bind(("127.0.0.1", 0))
        server.listen()
        address = f"127.0.0.1:{server.getsockname()[1]}"
        with pytest.raises(RuntimeError, match="stop here"):
            build_map(rec.config, [("a", tmp_path / "a.jpg")], tmp_path / "m", engine="ray", address=address,
                      recognizer=rec)
    assert seen["address"] == address and "num_cpus" not in seen


# -- the command line ----------------------------------------------------------------------------

@pytest.mark.parametrize("port", ["0", "65536", "99999999999999999999", "\u00b2"])
def test_an_address_with_an_impossible_port_is_refused_in_one_line(port):
    from landmarks.build import check_ray_address

    with pytest.raises(BuildError, match="port must be a number from 1 to 65535"):
        check_ray_address(f"127.0.0.1:{port}")
    check_ray_address("auto")            # not HOST:PORT: left to Ray


@pytest.mark.parametrize("address", ["127.0.0.1:{port}", "ray://127.0.0.1:{port}"])
def test_cli_build_refuses_an_address_nothing_answers_at(capsys, tmp_path, monkeypatch, address, grid_fifty):
    pytest.importorskip("ray")
    from test_cli import assert_clean_failure

    _files(tmp_path)
    address = address.format(port=_free_port())
    rc, out, err = in_process(capsys, monkeypatch, "db", "build", tmp_path / "map", tmp_path / "images" / "day",
                              "--engine", "ray", "--address", address, "--config", grid_fifty)
    assert_clean_failure(rc, err, address, "no Ray cluster answers there")
    assert not (tmp_path / "map").exists()      # nothing described, nothing written

@needs_bing
def test_cli_build_lists_skips_refuses_a_used_map_and_resumes(capsys, tmp_path, monkeypatch, fifty_landmarks):
    _files(tmp_path)
    folder = tmp_path / "images"
    few = fifty_landmarks
    rc, out, err = in_process(capsys, monkeypatch, "db", "build", tmp_path / "map", folder / "day", folder / "night",
                              "--shard-size", 8, "--config", few)
    assert rc == 0, err
    assert "added 20 images in 3 shard(s)" in out and "skipped 1" in out and "zz_broken.jpg" in out
    assert "warning: skipped" in err
    rc, out, err = in_process(capsys, monkeypatch, "db", "build", tmp_path / "map", folder / "day", "--shard-size", 8,
                              "--config", few)
    assert rc == 2 and "--resume" in err
    import landmarks.build as build

    opened = []
    real_open = build.ShardedMap.open
    monkeypatch.setattr(build.ShardedMap, "open", lambda *a, **kw: opened.append(a[0]) or real_open(*a, **kw))
    rc, out, err = in_process(capsys, monkeypatch, "db", "build", tmp_path / "map", folder / "day", folder / "night", "--shard-size", 8,
                              "--resume", "--config", few)
    assert rc == 0 and "added 0 images" in out and "3 shard(s) kept" in out
    assert len(opened) == 1      # the map is opened (and its files hashed) once, not once more by build_map
    # resuming with other images would leave a map of both sets: refused, the map untouched
    before = sorted(p.name for p in (tmp_path / "map").iterdir())
    rc, out, err = in_process(capsys, monkeypatch, "db", "build", tmp_path / "map", folder / "day", "--shard-size", 8,
                              "--resume", "--config", few)
    assert rc == 2 and "that are not among the images given" in err and "db add" in err
    assert sorted(p.name for p in (tmp_path / "map").iterdir()) == before
    # resuming with other describing options: refused without pointing at a flag db build lacks
    other = tmp_path / "n20.toml"
    other.write_text("[proposals]\nn_landmarks = 20\n")
    rc, out, err = in_process(capsys, monkeypatch, "db", "build", tmp_path / "map", folder / "day", folder / "night",
                              "--shard-size", 8, "--resume", "--config", other)
    assert rc == 2 and "other describing options" in err, err
    assert err.strip().endswith("db build has no such option: continue the build with the config it began with")
    assert sorted(p.name for p in (tmp_path / "map").iterdir()) == before
    (tmp_path / "file").write_text("mine")
    rc, out, err = in_process(capsys, monkeypatch, "db", "build", tmp_path / "file", folder / "day")
    assert rc == 2 and "sharded map folder" in err and (tmp_path / "file").read_text() == "mine"


def test_a_resume_with_another_shard_size_adds_every_missing_image(tmp_path, monkeypatch):
    import landmarks.build as build

    items = _files(tmp_path)
    cfg = RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=8))
    rec = PlaceRecognizer(cfg)
    real = _kill_at_third_chunk(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        build_map(cfg, items, tmp_path / "map", shard_size=6, recognizer=rec)
    monkeypatch.setattr(build, "describe_chunk", real)
    report = build_map(cfg, items, tmp_path / "map", shard_size=8, recognizer=rec)   # chunks cut otherwise
    assert report.shards_before == 2 and report.added == 8
    assert sorted(ShardedMap.open(tmp_path / "map", rec).keys) == sorted(k for k, _ in items if "broken" not in k)


def test_two_images_with_one_key_are_refused_before_describing(tmp_path):
    rec = PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid")))
    with pytest.raises(ValueError, match="'a' is given to more than one image"):
        build_map(rec.config, [("a", tmp_path / "1.jpg"), ("b", tmp_path / "2.jpg"), ("a", tmp_path / "3.jpg")],
                  tmp_path / "map", recognizer=rec)
    assert not (tmp_path / "map").exists()
