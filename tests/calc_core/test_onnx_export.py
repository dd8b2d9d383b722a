"""calc_core.onnx_export: the ONNX graph computes what the PyTorch encoder does, and its spec file
says enough to reproduce whole-image descriptors outside Python."""
from __future__ import annotations

import json
import sys

import cv2
import numpy as np
import pytest
import torch

from calc_core import CalcEncoder
from calc_core.__main__ import main
from calc_core.encoder import pack_weights
from calc_core.model import CalcEncoder3, init_weights
from calc_core.onnx_export import INPUT_NAME, OPSET, OUTPUT_NAME, export_onnx, spec_path
from calc_core.whitening import Whitening

onnx = pytest.importorskip("onnx", reason="onnx not installed (pip install onnx onnxruntime)")
ort = pytest.importorskip("onnxruntime", reason="onnxruntime not installed (pip install onnx onnxruntime)")


def _session(path) -> "ort.InferenceSession":
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _run(session, x: np.ndarray) -> np.ndarray:
    return session.run([OUTPUT_NAME], {INPUT_NAME: x})[0]


def _row_cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))


def _weights(tmp_path, name: str, *, equalize: bool = True, power: float = 1.0, whitening=None):
    net = CalcEncoder3()
    init_weights(net, 1)
    path = tmp_path / name
    torch.save(pack_weights(net, equalize, {"steps": 0}, whitening, power), path)
    return path


def prepare_by_spec(bgr: np.ndarray, spec: dict) -> np.ndarray:
    """A (1, 120, 160) float32 input made by following the spec's steps, not calc_core.preprocess."""
    steps = {s["step"]: s for s in spec["preprocessing"]}
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    if spec["equalize"]:
        gray = cv2.equalizeHist(gray)
    w, h = steps["resize"]["width"], steps["resize"]["height"]
    interp = cv2.INTER_AREA if gray.shape[1] >= w and gray.shape[0] >= h else cv2.INTER_CUBIC
    gray = cv2.resize(gray, (w, h), interpolation=interp)
    return (gray.astype(np.float32) * np.float32(1 / 255))[None]


def whole_image_by_spec(descriptors: np.ndarray, spec: dict) -> np.ndarray:
    """The spec's post-processing of whole images: power, then L2 again."""
    x = np.sign(descriptors) * np.abs(descriptors) ** spec["holistic_power"]
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


@pytest.fixture(scope="module")
def bundled(tmp_path_factory):
    """The bundled weights exported once: (model path, spec dict)."""
    model, spec = export_onnx(tmp_path_factory.mktemp("onnx") / "calc.onnx")
    return model, json.loads(spec.read_text())


@pytest.mark.parametrize("batch", [1, 5])
def test_onnxruntime_matches_the_pytorch_encoder(bundled, batch):
    model, _ = bundled
    enc = CalcEncoder.pretrained(precision="fp32")
    crops = np.random.default_rng(batch).integers(0, 256, (batch, 120, 160), dtype=np.uint8)
    got = _run(_session(model), crops[:, None].astype(np.float32) / np.float32(255))
    want = enc.encode_prepared(crops)
    assert got.shape == (batch, 1064)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-5)   # the graph L2-normalises
    assert _row_cosines(got, want).min() >= 0.9999
    np.testing.assert_allclose(got, want, atol=1e-4)


@pytest.mark.parametrize("batch", [1, 5])
def test_the_spec_reproduces_encode_on_real_images(bundled, mini_dir, batch):
    model, spec = bundled
    images = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in sorted((mini_dir / "day").glob("*.jpg"))[:batch]]
    assert len(images) == batch and all(img is not None for img in images)
    x = np.stack([prepare_by_spec(img, spec) for img in images])
    got = whole_image_by_spec(_run(_session(model), x), spec)
    want = CalcEncoder.pretrained(precision="fp32").encode(images)
    assert _row_cosines(got, want).min() >= 0.9999
    np.testing.assert_allclose(got, want, atol=1e-4)


def test_the_model_has_the_stated_opset_names_and_a_dynamic_batch(bundled):
    model, spec = bundled
    proto = onnx.load(str(model))
    assert spec["opset"] == OPSET == next(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx"))
    session = _session(model)
    (inp,), (out,) = session.get_inputs(), session.get_outputs()
    assert (inp.name, out.name) == (spec["input"]["name"], spec["output"]["name"])
    assert inp.shape[1:] == spec["input"]["shape"][1:] == [1, 120, 160] and isinstance(inp.shape[0], str)
    assert out.shape[1:] == spec["output"]["shape"][1:] == [1064]
    assert {p.key: p.value for p in proto.metadata_props}["weights_hash"] == spec["weights_hash"]


def test_the_spec_carries_the_bundled_weights_preprocessing(bundled):
    _, spec = bundled
    enc = CalcEncoder.pretrained()
    assert (spec["equalize"], spec["holistic_power"], spec["weights_hash"]) == \
        (enc.equalize, enc.holistic_power, enc.weights_hash)
    assert spec["whitening"] is None and spec["output"]["l2_normalised"] is True
    resize = next(s for s in spec["preprocessing"] if s["step"] == "resize")
    assert (resize["width"], resize["height"]) == (160, 120)
    assert "COLOR_BGR2GRAY" in json.dumps(spec["preprocessing"]) and "INTER_AREA" in resize["how"]


def test_the_spec_follows_other_weights(tmp_path):
    """Not the bundled file's values by accident: weights without equalisation and with power 1."""
    weights = _weights(tmp_path, "plain.pt", equalize=False, power=1.0)
    _, spec_file = export_onnx(tmp_path / "plain.onnx", weights)
    spec = json.loads(spec_file.read_text())
    assert (spec["equalize"], spec["holistic_power"]) == (False, 1.0)
    assert spec["weights_hash"] == CalcEncoder.from_file(weights).weights_hash
    assert next(s for s in spec["preprocessing"] if s["step"] == "equalize_histogram")["apply"] is False
    assert spec["postprocessing"]["whole_images"] == ["the output as is (holistic_power 1: no power normalisation)"]


def test_cli_writes_the_model_and_its_spec(tmp_path, capsys):
    out = tmp_path / "calc.onnx"
    assert main(["export-onnx", str(out)]) == 0
    assert out.is_file() and spec_path(out).is_file() and spec_path(out) == tmp_path / "calc.json"
    assert "opset 17" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calc.json", "calc.onnx"]   # no .part left


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


@pytest.mark.parametrize("case", ["missing weights", "whitened weights", "not .onnx", "no folder",
                                  "output is a folder", "spec is a folder"])
def test_cli_refuses_with_one_error_line(tmp_path, capsys, case):
    out, args = tmp_path / "x.onnx", []
    if case == "missing weights":
        args, expect = ["--weights", str(tmp_path / "missing.pt")], "missing.pt"
    elif case == "whitened weights":
        w = Whitening(np.zeros(1064, np.float32), np.eye(1064, dtype=np.float32))
        args, expect = ["--weights", str(_weights(tmp_path, "white.pt", whitening=w))], "whitening"
    elif case == "not .onnx":
        out, expect = tmp_path / "x.json", "must end in .onnx"
    elif case == "no folder":
        out, expect = tmp_path / "nowhere" / "x.onnx", "no folder"
    elif case == "output is a folder":
        out.mkdir()
        expect = "a folder is in the way of the model"
    else:   # before, the model was written and left there without its spec
        (tmp_path / "x.json").mkdir()
        expect = "a folder is in the way of the spec"
    before = sorted(tmp_path.rglob("*"))
    assert main(["export-onnx", str(out), *args]) == 2
    assert expect in _one_error_line(capsys)
    assert sorted(tmp_path.rglob("*")) == before                    # nothing written, nothing left


def test_cli_without_onnx_names_the_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnx", None)                  # import onnx now raises ImportError
    assert main(["export-onnx", str(tmp_path / "x.onnx")]) == 2
    assert "pip install onnx onnxruntime" in _one_error_line(capsys)
    assert not list(tmp_path.iterdir())
