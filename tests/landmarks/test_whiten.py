"""Landmark whitening (landmarks.whiten): fitted on training photos' crops, stored in the crop
weights, applied after centring, and recorded in maps."""
from pathlib import Path

import numpy as np
import pytest
import torch

from calc_core import CalcEncoder
from calc_core.encoder import pack_weights
from calc_core.model import CalcEncoder3, init_weights
from calc_core.whitening import Whitening
from landmarks.cli import main
from landmarks.config import CropConfig, ProposalConfig, RecognizerConfig
from landmarks.database import DatabaseError, PlaceDatabase
from landmarks.recognizer import PlaceRecognizer, whiten_landmarks
from landmarks.whiten import appearance_pairs, whiten_crop_weights


def _config(**crops):
    return RecognizerConfig(precision="fp32", proposals=ProposalConfig(source="grid", n_landmarks=12),
                            crops=CropConfig(**crops))


@pytest.fixture(scope="module")
def plain_weights(tmp_path_factory):
    net = CalcEncoder3()
    init_weights(net, 3)
    path = tmp_path_factory.mktemp("w") / "plain.pt"
    torch.save(pack_weights(net, True, {"steps": 0}), path)
    return path


@pytest.fixture(scope="module")
def fitted(plain_weights, train_dir, tmp_path_factory):
    """The plain weights with a landmark whitening fitted on 6 real training photos (grid crops)."""
    out = tmp_path_factory.mktemp("w") / "whitened.pt"
    whiten_crop_weights(plain_weights, out, train_dir, _config(), n_photos=6, dims=16, eps=1.0)
    return out


def test_fitting_stores_a_whitening_of_the_asked_rank_and_keeps_the_network(plain_weights, fitted):
    src, enc = CalcEncoder.from_file(plain_weights), CalcEncoder.from_file(fitted)
    assert src.landmark_whitening is None and enc.whitening is None
    assert enc.landmark_whitening.matrix.shape == (1064, 16)
    for k, v in src.net.state_dict().items():
        assert torch.equal(v, enc.net.state_dict()[k])
    meta = enc.meta["landmark_whitening"]
    assert meta["photos"] == 6 and meta["crops"] == 2 * 6 * 12 and meta["dims"] == 16 and meta["centre"] is True
    assert meta["method"] == "learned" and meta["from_weights"] == src.weights_hash


def test_plain_pca_is_the_other_method(plain_weights, train_dir, tmp_path):
    out = tmp_path / "pca.pt"
    whiten_crop_weights(plain_weights, out, train_dir, _config(), n_photos=4, dims=8, method="pca")
    meta = CalcEncoder.from_file(out).meta["landmark_whitening"]
    assert meta["method"] == "pca" and meta["crops"] == 4 * 12
    with pytest.raises(ValueError, match="method"):
        whiten_crop_weights(plain_weights, out, train_dir, _config(), n_photos=4, method="lda")


def test_appearance_pairs_are_the_same_boxes_under_another_light(plain_weights, train_dir):
    from calc_core.data import split_images

    rec = PlaceRecognizer(_config(whiten=False), encoder=CalcEncoder.from_file(plain_weights, precision="fp32"))
    photos = split_images(train_dir, 0.05)[0][:3]
    a, b = appearance_pairs(rec, photos, seed=0)
    assert a.shape == b.shape == (3 * 12, 1064)
    np.testing.assert_allclose(a, np.concatenate([rec.describe(p).landmarks for p in photos]), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, rtol=1e-5)
    assert not np.allclose(a, b, atol=1e-3)                        # the copies were changed
    again = appearance_pairs(rec, photos, seed=0)[1]
    np.testing.assert_array_equal(b, again)                        # and by the seed alone


def test_the_recogniser_whitens_its_centred_crop_descriptors_only(fitted, mini_dir):
    image = next((mini_dir / "day").iterdir())
    on = PlaceRecognizer(_config(), encoder=CalcEncoder.from_file(fitted, precision="fp32"))
    off = PlaceRecognizer(_config(whiten=False), encoder=CalcEncoder.from_file(fitted, precision="fp32"))
    assert on.whitens_landmarks and not off.whitens_landmarks
    a, b = on.describe(image), off.describe(image)
    expected = on.encoder.landmark_whitening.apply(b.landmarks)          # (n, 16)
    assert on.landmark_dim == 16 and off.landmark_dim == 1064
    assert a.landmarks.shape == (b.n_landmarks, 16) and b.landmarks.shape == (b.n_landmarks, 1064)
    np.testing.assert_allclose(a.landmarks, expected, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(a.landmarks, axis=1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(a.holistic, b.holistic)
    np.testing.assert_array_equal(a.boxes, b.boxes)


def test_weights_without_a_whitening_leave_descriptors_as_they_were(plain_weights, mini_dir):
    image = next((mini_dir / "day").iterdir())
    rec = PlaceRecognizer(_config(), encoder=CalcEncoder.from_file(plain_weights, precision="fp32"))
    off = PlaceRecognizer(_config(whiten=False), encoder=rec.encoder)
    assert not rec.whitens_landmarks
    np.testing.assert_array_equal(rec.describe(image).landmarks, off.describe(image).landmarks)


def test_an_all_zero_descriptor_stays_zero_by_hand():
    w = Whitening(np.ones(3, np.float32), np.array([[2.0, 0.0], [0.0, 1.0], [0.0, 0.0]], np.float32))
    out = whiten_landmarks(np.array([[0, 0, 0], [3, 1, 5]], np.float32), w)
    # (x - 1) @ [[2, 0], [0, 1], [0, 0]] = (4, 0) -> (1, 0); the zero row would be (-2, -1), kept at 0
    np.testing.assert_allclose(out, [[0, 0], [1, 0]], atol=1e-6)
    assert whiten_landmarks(np.zeros((0, 3), np.float32), w).shape == (0, 2)   # no crops: still 2 wide


def test_a_map_records_whether_its_landmarks_were_whitened(fitted, mini_dir, tmp_path):
    enc = CalcEncoder.from_file(fitted, precision="fp32")
    rec = PlaceRecognizer(_config(), encoder=enc)
    db = PlaceDatabase(rec)
    db.add("a", rec.describe(next((mini_dir / "day").iterdir())))
    path = tmp_path / "map.npz"
    db.save(path)
    assert len(PlaceDatabase.load(path, rec)) == 1
    for allow in (False, True):
        with pytest.raises(DatabaseError, match=r"map\.npz.*whiten = true"):
            PlaceDatabase.load(path, PlaceRecognizer(_config(whiten=False), encoder=enc), allow_config_change=allow)


def test_a_whitening_fitted_on_centred_crops_leaves_uncentred_ones_alone(fitted, mini_dir):
    enc = CalcEncoder.from_file(fitted, precision="fp32")
    uncentred = PlaceRecognizer(_config(centre=False), encoder=enc)
    assert PlaceRecognizer(_config(), encoder=enc).whitens_landmarks and not uncentred.whitens_landmarks
    image = next((mini_dir / "day").iterdir())
    np.testing.assert_array_equal(uncentred.describe(image).landmarks,
                                  PlaceRecognizer(_config(centre=False, whiten=False), encoder=enc).describe(image).landmarks)


def test_cli_names_a_missing_photo_folder_and_a_bad_output(plain_weights, tmp_path, capsys):
    assert main(["whiten-crops", str(plain_weights), "--out", str(tmp_path / "o.pt"),
                 "--data-dir", str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["whiten-crops", str(plain_weights), "--out", str(tmp_path / "no" / "o.pt"),
                 "--data-dir", str(empty)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["whiten-crops", str(plain_weights), "--out", str(tmp_path / "o.pt"), "--data-dir", str(empty)]) == 2
    assert "training photos" in capsys.readouterr().err
    for flag, value in (("--eps", "nan"), ("--eps", "inf"), ("--eps", "0"), ("--dims", "1065")):
        try:   # nan and inf are refused as the flags are read (argparse exits), the others when checked
            rc = main(["whiten-crops", str(plain_weights), "--out", str(tmp_path / "o.pt"), "--data-dir", str(empty),
                       flag, value])
        except SystemExit as exc:
            rc = exc.code
        assert rc == 2
        assert flag in capsys.readouterr().err
    assert not (tmp_path / "o.pt").exists()


def test_cli_finds_the_photos_as_the_other_commands_do(plain_weights, tmp_path, capsys, monkeypatch):
    """No --data-dir: $LANDMARKS_TRAIN_DIR, else ../shared beside the repository, from any folder
    (it was ../shared relative to the working folder)."""
    from calc_core.data import default_train_dir

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("LANDMARKS_TRAIN_DIR", raising=False)
    assert default_train_dir() == Path(__file__).resolve().parents[2].parent / "shared" / "data" / "train_images"
    monkeypatch.setenv("LANDMARKS_TRAIN_DIR", str(tmp_path / "photos_here"))
    assert main(["whiten-crops", str(plain_weights), "--out", str(tmp_path / "o.pt")]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'photos_here'}: no such folder of training photos" in err and "LANDMARKS_TRAIN_DIR" in err


def test_int8_maps_refuse_whitened_descriptors_with_a_clear_error(plain_weights, train_dir, tmp_path):
    out = tmp_path / "uncentred.pt"        # a whitening fitted on uncentred crops applies to them
    whiten_crop_weights(plain_weights, out, train_dir, _config(centre=False), n_photos=3, dims=8, method="pca")
    rec = PlaceRecognizer(_config(centre=False), encoder=CalcEncoder.from_file(out, precision="fp32"))
    assert rec.whitens_landmarks
    with pytest.raises(ValueError, match=r"whiten = false for int8"):
        PlaceDatabase(rec, storage="int8")
    assert PlaceDatabase(PlaceRecognizer(_config(centre=False, whiten=False), encoder=rec.encoder),
                         storage="int8").storage == "int8"


def _whitened_map(fitted, mini_dir, landmark_dim=None):
    """A map of three real day images described with the 16-dim whitening, and its recogniser;
    ``landmark_dim`` 1064: in the layout of a map from before version 3 (zero-padded)."""
    rec = PlaceRecognizer(_config(), encoder=CalcEncoder.from_file(fitted, precision="fp32"))
    db = PlaceDatabase(rec, landmark_dim=landmark_dim)
    for path in sorted((mini_dir / "day").iterdir())[:3]:
        db.add(path.name, rec.describe(path))
    return db, rec


def _map_header(path):
    import json

    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["header"])), z["landmarks"].shape


def test_a_whitened_map_stores_descriptors_of_the_whitening_length(fitted, mini_dir, tmp_path, capsys):
    import json

    db, rec = _whitened_map(fitted, mini_dir)
    query = rec.describe(sorted((mini_dir / "night").iterdir())[1])
    assert db.landmark_dim == 16 and query.landmarks.shape[1] == 16
    db.save(tmp_path / "m.npz")
    header, shape = _map_header(tmp_path / "m.npz")
    assert (header["version"], header["landmark_dim"]) == (3, 16) and shape[0] == 3 and shape[2] == 16
    assert main(["db", "info", str(tmp_path / "m.npz"), "--verify"]) == 0
    assert json.loads(capsys.readouterr().out)["landmark_dim"] == 16
    loaded = PlaceDatabase.load(tmp_path / "m.npz", rec)
    np.testing.assert_array_equal(loaded.scores(query)[0], db.scores(query)[0])
    np.testing.assert_array_equal(loaded.description(db.keys[0]).landmarks, db.description(db.keys[0]).landmarks)
    # a description of another length is refused, naming it, not broadcast or cut
    unwhitened = PlaceRecognizer(_config(whiten=False), encoder=rec.encoder).describe(sorted((mini_dir / "day").iterdir())[4])
    with pytest.raises(ValueError, match=r"cannot add 'x'.*\(\d+, 16\).*another length"):
        db.add("x", unwhitened)
    with pytest.raises(ValueError, match=r"cannot score 'query'.*another length"):
        db.query(unwhitened)
    assert "x" not in db and len(db) == 3


def test_a_map_from_before_version_3_loads_without_its_zero_padding(fitted, mini_dir, tmp_path, capsys):
    """Versions 1 and 2 held whitened descriptors zero-padded to 1,064: such a map loads, scores
    exactly as the compact one, and is saved compact."""
    from tests.landmarks.test_database import _rewrite_header

    compact, rec = _whitened_map(fitted, mini_dir)
    old, _ = _whitened_map(fitted, mini_dir, landmark_dim=1064)
    old.save(tmp_path / "padded.npz")            # the older layout, as this version writes it
    assert PlaceDatabase.load(tmp_path / "padded.npz", rec).landmark_dim == 16
    old.save(tmp_path / "old.npz")
    _rewrite_header(tmp_path / "old.npz", lambda h: (h.pop("landmark_dim"), h.update(version=1)))
    header, shape = _map_header(tmp_path / "old.npz")
    assert header["version"] == 1 and "landmark_dim" not in header and shape[2] == 1064
    loaded = PlaceDatabase.load(tmp_path / "old.npz", rec)
    assert loaded.landmark_dim == 16
    query = rec.describe(sorted((mini_dir / "night").iterdir())[1])
    np.testing.assert_array_equal(loaded.scores(query)[0], compact.scores(query)[0])
    assert main(["db", "info", str(tmp_path / "old.npz")]) == 0   # any recogniser: it reads the header
    assert "saved compact by the next `db add`" in capsys.readouterr().out
    loaded.save(tmp_path / "old.npz")
    assert _map_header(tmp_path / "old.npz")[1][2] == 16
    # values past the whitening's dimensions are no padding: refused as corrupt
    old._arrays["landmarks"][0, 0, 100] = 0.5
    old.save(tmp_path / "bad.npz")
    _rewrite_header(tmp_path / "bad.npz", lambda h: h.pop("landmark_dim"))
    with pytest.raises(DatabaseError, match=r"bad\.npz.*past the whitening's 16 dimensions"):
        PlaceDatabase.load(tmp_path / "bad.npz", rec)


def test_a_map_header_must_state_its_landmark_length_consistently(fitted, mini_dir, tmp_path):
    from tests.landmarks.test_database import _rewrite_header

    db, rec = _whitened_map(fitted, mini_dir)
    for name, change, message in (
            ("none", lambda h: h.pop("landmark_dim"), r"landmark_dim None in a version 3"),
            ("text", lambda h: h.update(landmark_dim="16"), r"landmark_dim '16'"),
            ("v1", lambda h: h.update(version=1), r"landmark_dim 16 in a version 1"),
            ("wide", lambda h: h.update(landmark_dim=1064), r"landmark_dim 1064 in a version 3"),   # written as 1
            ("int8", lambda h: h.update(storage="int8"), r"storage 'int8' in a version 3"),      # never whitened
            ("other", lambda h: h.update(landmark_dim=32), r"other\.npz: inconsistent array shapes")):
        db.save(tmp_path / f"{name}.npz")
        _rewrite_header(tmp_path / f"{name}.npz", change)
        with pytest.raises(DatabaseError, match=message):
            PlaceDatabase.load(tmp_path / f"{name}.npz", rec)


def _as_older_sharded_map(folder):
    """Rewrite a sharded map of whitened descriptors as version 1 wrote it: each shard's
    landmarks.npy zero-padded to 1,064 values (its size and SHA-256 in the manifest with it), and
    no landmark_dim in the manifest."""
    import hashlib
    import json

    path = folder / "manifest.json"
    manifest = json.loads(path.read_text())
    for shard in manifest["shards"]:
        file = folder / "shards" / shard["name"] / "landmarks.npy"
        lm = np.load(file)
        np.save(file, np.pad(lm, ((0, 0), (0, 0), (0, 1064 - lm.shape[2]))))
        shard["files"]["landmarks.npy"] = {"bytes": file.stat().st_size,
                                           "sha256": hashlib.sha256(file.read_bytes()).hexdigest()}
    manifest.pop("landmark_dim")
    manifest["version"] = 1
    path.write_text(json.dumps(manifest))


def test_sharded_maps_store_the_whitening_length_and_open_older_padded_ones(fitted, mini_dir, tmp_path, capsys):
    import json

    from landmarks.shards import ShardedMap, write_sharded

    compact, rec = _whitened_map(fitted, mini_dir)
    night = sorted((mini_dir / "night").iterdir())
    query = rec.describe(night[1])
    write_sharded(compact, tmp_path / "new", shard_size=2)
    manifest = json.loads((tmp_path / "new" / "manifest.json").read_text())
    assert (manifest["version"], manifest["landmark_dim"]) == (2, 16)
    assert np.load(tmp_path / "new" / "shards" / "00000" / "landmarks.npy").shape[2] == 16
    opened = ShardedMap.open(tmp_path / "new", rec)
    np.testing.assert_array_equal(opened.scores(query)[0], compact.scores(query)[0])
    # a version 1 map of zero-padded descriptors: opened as it is on disk, queries and additions padded to it
    write_sharded(compact, tmp_path / "old", shard_size=2)
    _as_older_sharded_map(tmp_path / "old")
    assert np.load(tmp_path / "old" / "shards" / "00000" / "landmarks.npy").shape[2] == 1064
    opened = ShardedMap.open(tmp_path / "old", rec)
    assert opened.landmark_dim == 1064
    np.testing.assert_allclose(opened.scores(query)[0], compact.scores(query)[0], rtol=0, atol=1e-6)
    assert opened.append([("night2", rec.describe(night[2]))]) == 1
    reopened = ShardedMap.open(tmp_path / "old", rec)
    assert len(reopened) == 4 and reopened.description("night2").landmarks.shape[1] == 16
    assert reopened.query(rec.describe(night[2]), k=1)[0].key == "night2"
    from landmarks.build import build_map   # `db build` into it: the same layout

    assert build_map(rec.config, [("night3", night[3])], tmp_path / "old", recognizer=rec).added == 1
    assert len(ShardedMap.open(tmp_path / "old", rec)) == 5
    # only the recogniser's length is padded: unwhitened descriptors of 1,064 values are refused
    unwhitened = PlaceRecognizer(_config(whiten=False), encoder=rec.encoder).describe(night[4])
    with pytest.raises(ValueError, match=r"cannot add 'raw'.*1064.*takes the recogniser's 16 values"):
        reopened.append([("raw", unwhitened)])
    with pytest.raises(ValueError, match=r"cannot score 'query'.*takes the recogniser's 16 values"):
        reopened.query(unwhitened)
    # a copy of the older map is written compact: the way to shrink one
    write_sharded(ShardedMap.open(tmp_path / "old", rec), tmp_path / "copy", shard_size=3)
    copy = ShardedMap.open(tmp_path / "copy", rec)
    assert copy.landmark_dim == 16 and json.loads((tmp_path / "copy" / "manifest.json").read_text())["version"] == 2
    older = ShardedMap.open(tmp_path / "old", rec)
    assert len(copy) == len(older) == 5 and copy.data_bytes < older.data_bytes / 3
    np.testing.assert_allclose(copy.scores(query)[0], older.scores(query)[0], rtol=0, atol=1e-6)
    # the same from the command line
    (tmp_path / "grid.toml").write_text('precision = "fp32"\n[proposals]\nsource = "grid"\nn_landmarks = 12\n')
    assert main(["db", "shard", str(tmp_path / "old"), str(tmp_path / "cli_copy"), "--shard-size", "2",
                 "--weights", str(fitted), "--config", str(tmp_path / "grid.toml")]) == 0
    cli_copy = ShardedMap.open(tmp_path / "cli_copy", rec)
    assert cli_copy.landmark_dim == 16 and len(cli_copy.shards) == 3 and cli_copy.keys == older.keys
    as_built = ["--weights", str(fitted), "--config", str(tmp_path / "grid.toml")]
    for folder, note in ((tmp_path / "old", "zero-padded to 1,064 values"), (tmp_path / "cli_copy", None)):
        capsys.readouterr()
        assert main(["db", "info", str(folder), *as_built]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["landmark_dim"] == (1064 if note else 16) and (note in info["note"] if note else "note" not in info)
    # a compact batch is not written into the padded layout behind the caller's back
    from landmarks.shards import append_shards

    with pytest.raises(DatabaseError, match=r"old: the map stores landmark descriptors of 1064 values, the images to add 16"):
        append_shards(tmp_path / "old", compact)


def test_an_empty_older_sharded_map_takes_the_whitening_length(fitted, mini_dir, tmp_path):
    """An older map with no shards yet (an empty write, a first append killed midway) holds no
    padded rows: its first shards are written at the recogniser's length, as a version 2 map."""
    import json

    from landmarks.shards import ShardedMap, write_sharded

    rec = PlaceRecognizer(_config(), encoder=CalcEncoder.from_file(fitted, precision="fp32"))
    write_sharded(PlaceDatabase(rec), tmp_path / "m")
    _as_older_sharded_map(tmp_path / "m")
    path = tmp_path / "m" / "manifest.json"
    opened = ShardedMap.open(tmp_path / "m", rec)
    assert opened.landmark_dim == 16
    day = sorted((mini_dir / "day").iterdir())
    assert opened.append([(p.name, rec.describe(p)) for p in day[:2]]) == 2
    manifest = json.loads(path.read_text())
    assert (manifest["version"], manifest["landmark_dim"]) == (2, 16)
    assert ShardedMap.open(tmp_path / "m", rec).query(rec.describe(day[1]), k=1)[0].key == day[1].name
