"""ONNX export of the deployed CALC encoder, with the preprocessing spec a C++ or ROS user needs.

    python -m calc_core export-onnx OUT.onnx [--weights FILE]

writes ``OUT.onnx`` (float32 N x 1 x 120 x 160 in [0, 1] -> N x 1,064, L2-normalised: exactly
what ``CalcEncoder.encode_prepared`` returns) and ``OUT.json`` beside it: how an image becomes the
input (as ``calc_core.preprocess.prepare`` does it, with the OpenCV calls) and what a whole
image's descriptor needs after the network (the holistic power of the weights, then L2 again).

The graph is the network as deployed (the convolution form of LRN, see ``ChannelWindowLRN``): it
exports to plain Conv / MaxPool / Relu / Mul / Div / Sqrt nodes, where ``nn.LocalResponseNorm``
would become a tangle of Pad / AveragePool / If. It is always float32, whatever precision the
Python encoder runs at. Weights that carry a whitening are refused: the spec would need the
1,064 x 1,064 matrix as well, and no shipped file has one.

``onnx`` (and ``onnxruntime`` to run the result) are optional: ``pip install onnx onnxruntime``
or the project's ``scale`` extra. They are imported only when exporting, so calc_core imports
without them.
"""
from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from .encoder import CalcEncoder
from .model import DESCRIPTOR_DIM, DESCRIPTOR_SHAPE, INPUT_HEIGHT, INPUT_WIDTH, CalcEncoder3
from .preprocess import CLAHE_CLIP_LIMIT, CLAHE_TILES

OPSET = 17   # stated, not torch's default: a reader older than it refuses the file (onnxruntime >= 1.12)
INPUT_NAME, OUTPUT_NAME = "image", "descriptor"
BATCH_AXIS = "batch"
L2_EPS = 1e-12                 # as calc_core.encoder.l2_normalize: an all-zero row stays zero
SPEC_FORMAT, SPEC_VERSION = "calc-encoder-onnx-spec", 1
INSTALL_HINT = "pip install onnx onnxruntime (or the project's extra: pip install -e '.[scale]')"


class OnnxExportError(ValueError):
    """The export cannot be made: onnx missing, weights it cannot express, or an unwritable output."""


class NormalisedEncoder(nn.Module):
    """The exported graph: CalcEncoder3, then each row divided by max(its L2 norm, 1e-12)."""

    def __init__(self, net: CalcEncoder3):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.net(x), dim=1, eps=L2_EPS)


def spec_path(onnx_path: str | Path) -> Path:
    """Where the spec goes: beside the model, ``OUT.onnx`` -> ``OUT.json``."""
    return Path(onnx_path).with_suffix(".json")


def check_exportable(encoder: CalcEncoder, what: str) -> None:
    """Refuse weights the exported graph plus spec could not reproduce (a whitening)."""
    if encoder.whitening is not None:
        raise OnnxExportError(f"{what} carries a holistic whitening, which export-onnx does not export; "
                              f"export the weights it was fitted on (before `python -m calc_core whiten`)")


def check_output_path(out: Path) -> None:
    """The model must be named ``*.onnx`` (the spec takes ``*.json``) in a folder that exists."""
    if out.suffix != ".onnx":
        raise OnnxExportError(f"{out}: the output must end in .onnx (the spec is written beside it as .json)")
    if not out.parent.is_dir():
        raise OnnxExportError(f"{out}: no folder {out.parent} to write into")
    for path in (out, spec_path(out)):   # found now, not after the model was written without its spec
        if path.is_dir():
            raise OnnxExportError(f"{path}: a folder is in the way of the {'model' if path == out else 'spec'}")


def fp32_network(encoder: CalcEncoder) -> NormalisedEncoder:
    """A float32, NCHW copy of the encoder's network (the encoder itself may be channels_last or
    on a GPU; the export must not change it)."""
    net = CalcEncoder3()
    net.load_state_dict(encoder.net.state_dict())
    return NormalisedEncoder(net.float().eval())


def export_graph(encoder: CalcEncoder, path: Path, opset: int = OPSET) -> None:
    """The network as an ONNX file at ``path``, the batch axis dynamic."""
    example = torch.zeros(2, 1, INPUT_HEIGHT, INPUT_WIDTH)
    with warnings.catch_warnings():
        # torch >= 2.9 calls the TorchScript exporter "legacy": it is kept because the newer one
        # would add onnxscript to the dependencies, and for these layers it gives a plain graph
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(fp32_network(encoder), (example,), str(path), input_names=[INPUT_NAME],
                          output_names=[OUTPUT_NAME], opset_version=opset, dynamo=False,
                          dynamic_axes={INPUT_NAME: {0: BATCH_AXIS}, OUTPUT_NAME: {0: BATCH_AXIS}})


def whole_image_steps(power: float) -> list[str]:
    """What a whole image's descriptor needs after the network: ``CalcEncoder.holistic``."""
    if power == 1.0:
        return ["the output as is (holistic_power 1: no power normalisation)"]
    return [f"x = sign(x) * |x|^{power:g} element-wise (holistic_power)", f"x = x / max(||x||_2, {L2_EPS:g})"]


def preprocessing_spec(encoder: CalcEncoder, model_file: str, opset: int = OPSET) -> dict:
    """Everything between a camera image and a usable descriptor, for code outside Python.

    The machine-readable fields (``equalize``, ``holistic_power``, ``input``, ``output``) are what
    a reader branches on; ``preprocessing`` and ``postprocessing`` say each step in words and the
    OpenCV call that calc_core.preprocess makes."""
    p = encoder.holistic_power
    return {
        "format": SPEC_FORMAT, "version": SPEC_VERSION, "model": model_file, "opset": opset,
        "weights_hash": encoder.weights_hash, "equalize": encoder.equalize, "holistic_power": p,
        "whitening": None,
        # the landmarks package's step after centring crops; not exported (in the .pt file only)
        "landmark_whitening": encoder.landmark_whitening is not None,
        "input": {"name": INPUT_NAME, "dtype": "float32", "shape": [BATCH_AXIS, 1, INPUT_HEIGHT, INPUT_WIDTH],
                  "layout": "NCHW: one gray channel, 120 rows of 160 pixels, row-major", "range": [0.0, 1.0]},
        "output": {"name": OUTPUT_NAME, "dtype": "float32", "shape": [BATCH_AXIS, DESCRIPTOR_DIM],
                   "l2_normalised": True, "layout": f"conv3's {'x'.join(map(str, DESCRIPTOR_SHAPE))} "
                                                    "(channels, rows, columns) output, flattened"},
        "preprocessing": [
            {"step": "to_uint8", "how": "uint8 as is; uint16: value >> 8; float in [0, 1]: floor(value * 255 + 0.5)"},
            {"step": "gray", "how": "3-channel BGR: cv2.cvtColor(img, cv2.COLOR_BGR2GRAY); 4-channel: "
                                    "cv2.COLOR_BGRA2GRAY (alpha ignored); 1-channel as is",
             "formula": "Y = 0.299 R + 0.587 G + 0.114 B (OpenCV's fixed-point rounding; channels in BGR order)"},
            {"step": "clahe", "apply": encoder.equalize == "clahe",
             "how": f"cv2.createCLAHE(clipLimit={CLAHE_CLIP_LIMIT}, tileGridSize={CLAHE_TILES}).apply(gray) on the "
                    "full-resolution gray image, before the histogram equalisation"
                    + ("" if encoder.equalize == "clahe" else " (not done with these weights)")},
            {"step": "equalize_histogram", "apply": bool(encoder.equalize),
             "how": "cv2.equalizeHist(gray) on the full-resolution gray image, before resizing"
                    + ("" if encoder.equalize else " (not done with these weights)")},
            {"step": "resize", "width": INPUT_WIDTH, "height": INPUT_HEIGHT,
             "how": f"cv2.resize(gray, ({INPUT_WIDTH}, {INPUT_HEIGHT}), interpolation=cv2.INTER_AREA if width >= "
                    f"{INPUT_WIDTH} and height >= {INPUT_HEIGHT} else cv2.INTER_CUBIC); aspect ratio not kept; "
                    f"an image already {INPUT_WIDTH}x{INPUT_HEIGHT} is not resized"},
            {"step": "scale", "how": "float32(pixel) * float32(1 / 255): values in [0, 1]"},
        ],
        "postprocessing": {
            "landmark_crops": "the output as is (each crop cut from the equalised full-resolution gray image "
                              "and resized as above; the landmarks package may then centre them per image and apply the "
                              "weights file's landmark whitening, which is not exported)",
            "whole_images": whole_image_steps(p),
            "similarity": "cosine = dot product of two descriptors",
        },
    }


def _import_onnx():
    try:
        import onnx
    except ImportError:
        raise OnnxExportError(f"export-onnx needs the onnx package: {INSTALL_HINT}") from None
    return onnx


def export_onnx(out: str | Path, weights: str | Path | None = None, opset: int = OPSET) -> tuple[Path, Path]:
    """Write the encoder of ``weights`` (default: the bundled file) to ``out`` (``*.onnx``) and its
    spec beside it; returns both paths. Each file is written under a temporary name and renamed
    into place once complete, the model after the ONNX checker accepted it."""
    onnx = _import_onnx()
    out = Path(out)
    check_output_path(out)
    encoder = CalcEncoder.pretrained() if weights is None else CalcEncoder.from_file(weights)
    check_exportable(encoder, str(weights) if weights is not None else "the bundled weights")
    spec_file = spec_path(out)
    spec = preprocessing_spec(encoder, out.name, opset)
    part_model, part_spec = out.with_name(out.name + ".part"), spec_file.with_name(spec_file.name + ".part")
    try:
        export_graph(encoder, part_model, opset)
        model = onnx.load(str(part_model))
        # the weights hash travels inside the model too, for a reader that lost the spec file
        onnx.helper.set_model_props(model, {"weights_hash": encoder.weights_hash, "spec": spec_file.name})
        onnx.checker.check_model(model)
        onnx.save(model, str(part_model))
        part_spec.write_text(json.dumps(spec, indent=2) + "\n")
        os.replace(part_model, out)
        os.replace(part_spec, spec_file)
    except OSError as exc:
        raise OnnxExportError(f"cannot write {out}: {exc.strerror or exc}") from None
    finally:
        part_model.unlink(missing_ok=True)
        part_spec.unlink(missing_ok=True)
    return out, spec_file
