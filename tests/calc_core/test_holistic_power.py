"""Power normalisation of whole-image descriptors (calc_core.encoder) and its place in the weights file."""
import numpy as np
import pytest
import torch

from calc_core import CalcEncoder, WeightsError
from calc_core.__main__ import main
from calc_core.encoder import BUNDLED_WEIGHTS, pack_weights, power_normalize, with_holistic_power
from calc_core.model import CalcEncoder3, init_weights
from calc_core.train import TrainConfig
from calc_core.whitening import Whitening


def test_power_normalize_by_hand():
    rows = np.array([[0.36, 0.64, 0.0], [0.0, 0.0, 0.0]], np.float32)
    # square roots 0.6, 0.8, 0 already have norm 1; an all-zero row stays zero, never NaN
    np.testing.assert_allclose(power_normalize(rows, 0.5), [[0.6, 0.8, 0.0], [0, 0, 0]], atol=1e-6)
    # power 1 is off: the very same array
    assert power_normalize(rows, 1.0) is rows
    # the sign is kept (whitened or centred rows can be negative)
    np.testing.assert_allclose(power_normalize(np.array([[-0.36, 0.64]], np.float32), 0.5), [[-0.6, 0.8]], atol=1e-6)


def _weights(tmp_path, name="w.pt", whitening=None, **blob_extra):
    net = CalcEncoder3()
    init_weights(net, 0)
    blob = pack_weights(net, True, {"steps": 0}, whitening)
    blob.update(blob_extra)
    path = tmp_path / name
    torch.save(blob, path)
    return path


def test_the_power_applies_to_whole_images_only(tmp_path):
    plain = CalcEncoder.from_file(_weights(tmp_path), precision="fp32")
    powered = CalcEncoder.from_file(_weights(tmp_path, "p.pt", holistic_power=0.5), precision="fp32")
    assert (plain.holistic_power, powered.holistic_power) == (1.0, 0.5)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (120, 160)).astype(np.uint8) for _ in range(3)]
    raw = plain.encode_prepared(np.stack([plain.prepare(i) for i in images]))
    assert raw.min() >= 0     # ReLU outputs: the square root is defined on every value
    np.testing.assert_allclose(powered.encode(images), power_normalize(raw, 0.5), atol=1e-6)
    # landmark crops go through encode_prepared: no power there
    np.testing.assert_allclose(powered.encode_prepared(np.stack([powered.prepare(i) for i in images])), raw, atol=1e-6)
    assert not np.allclose(powered.encode(images), raw, atol=1e-3)


@pytest.mark.parametrize("bad", [0.0, 1.5, float("nan"), "half", True, -0.5])
def test_a_bad_power_in_a_weights_file_is_refused(tmp_path, bad):
    path = _weights(tmp_path, holistic_power=bad)
    with pytest.raises(WeightsError, match=r"w\.pt: 'holistic_power' must be a number in \(0, 1\]"):
        CalcEncoder.from_file(path)


def test_with_holistic_power_keeps_the_network_and_records_the_source(tmp_path):
    src = _weights(tmp_path)
    out = tmp_path / "powered.pt"
    enc = with_holistic_power(src, out, 0.5)
    base = CalcEncoder.from_file(src)
    assert enc.holistic_power == 0.5 and enc.meta["holistic_power_from"] == base.weights_hash
    assert enc.weights_hash != base.weights_hash   # a map knows which descriptors it holds
    for a, b in zip(enc.net.state_dict().values(), base.net.state_dict().values()):
        assert torch.equal(a, b)
    # back to power 1: the key is left out, as in files written before it existed
    with_holistic_power(out, tmp_path / "off.pt", 1.0)
    assert "holistic_power" not in torch.load(tmp_path / "off.pt", weights_only=True)


def test_a_whitened_file_must_be_refitted_not_repowered(tmp_path):
    w = Whitening(np.zeros(1064, np.float32), np.eye(1064, dtype=np.float32))
    with pytest.raises(WeightsError, match="whitening fitted at holistic power 1.0"):
        with_holistic_power(_weights(tmp_path, whitening=w), tmp_path / "x.pt", 0.5)
    assert not (tmp_path / "x.pt").exists()


def test_power_command_writes_the_file_and_refuses_a_bad_power(tmp_path, capsys):
    src, out = _weights(tmp_path), tmp_path / "out.pt"
    assert main(["power", str(src), "--power", "0.5", "--out", str(out)]) == 0
    assert CalcEncoder.from_file(out).holistic_power == 0.5
    assert main(["power", str(src), "--power", "2", "--out", str(tmp_path / "bad.pt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: power must be a number in (0, 1], got 2.0"]


def test_the_shipped_weights_use_the_square_root_and_the_recipe_says_so():
    from calc_core.train import load_config

    assert CalcEncoder.from_file(BUNDLED_WEIGHTS).holistic_power == 0.5
    assert load_config("configs/calc_train.toml").holistic_power == 0.5


def test_train_config_refuses_a_bad_power():
    with pytest.raises(ValueError, match="holistic_power"):
        TrainConfig(holistic_power=0).validate()


def test_power_command_refuses_a_bad_out_in_one_line_and_never_half_writes(tmp_path, capsys):
    src = _weights(tmp_path)
    before = src.read_bytes()
    for out, why in ((tmp_path / "no" / "such" / "w.pt", "does not exist"), (tmp_path, "it is a folder")):
        assert main(["power", str(src), "--power", "0.5", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"error: cannot write weights to {out}") and why in err[0]
    # an --out that names a photo (a slip of the tab key) leaves the photo as it was
    photo = tmp_path / "photo.jpg"
    photo.write_bytes(b"\xff\xd8\xff\xe0 not weights")
    assert main(["power", str(src), "--power", "0.5", "--out", str(photo)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: cannot write weights to {photo}: it exists and is not a weights file, so it is "
                   f"left as it is; name a new file or remove that one first"]
    assert photo.read_bytes() == b"\xff\xd8\xff\xe0 not weights"
    photo.unlink()
    # writing onto the source goes through a temporary file: the result is whole and loads
    assert main(["power", str(src), "--power", "0.5", "--out", str(src)]) == 0
    assert src.read_bytes() != before and CalcEncoder.from_file(src).holistic_power == 0.5
    assert [p.name for p in tmp_path.iterdir()] == ["w.pt"]   # no temporary file left


def test_a_separate_holistic_encoder_powers_whole_images_and_not_the_crops(tmp_path):
    from landmarks.config import RecognizerConfig
    from landmarks.recognizer import PlaceRecognizer

    plain = CalcEncoder.from_file(_weights(tmp_path), precision="fp32")
    with_holistic_power(_weights(tmp_path), tmp_path / "p.pt", 0.5)
    powered = CalcEncoder.from_file(tmp_path / "p.pt", precision="fp32")
    cfg = RecognizerConfig()
    cfg.proposals.source = "grid"   # no BING files needed
    image = np.random.default_rng(4).integers(0, 256, (240, 320)).astype(np.uint8)
    shared = PlaceRecognizer(cfg, encoder=powered).describe(image)
    split = PlaceRecognizer(cfg, encoder=plain, holistic_encoder=powered).describe(image)
    np.testing.assert_allclose(shared.holistic, powered.encode([image])[0], atol=1e-5)
    np.testing.assert_allclose(split.holistic, shared.holistic, atol=1e-5)
    np.testing.assert_allclose(split.landmarks, shared.landmarks, atol=1e-5)   # crops: no power either way
