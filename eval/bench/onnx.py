"""8. The encoder in other runtimes: ``CalcEncoder.encode_prepared`` against the graph that
``python -m calc_core export-onnx`` writes, run by onnxruntime (CPUExecutionProvider) and, where
it is importable, OpenVINO; the same prepared crops, called in turn, with torch's thread count.

Each call includes turning the uint8 crops into the float input, so all three do the same work:
crops in, L2-normalised descriptors out. onnxruntime runs the graph in float32; our encoder and
OpenVINO at their own default precision (bf16 on CPUs with native bf16), hence the cosines.
"""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from calc_core import CalcEncoder
from calc_core.onnx_export import INPUT_NAME, OPSET, check_exportable, export_graph
from calc_core.preprocess import to_tensor_batch

from .encoder import min_cosine
from .timing import interleaved_median_ms

Encode = Callable[[np.ndarray], np.ndarray]   # (N, 120, 160) uint8 crops -> (N, 1064) descriptors
# each runtime's crops/s over our encoder's: the JSON key (onnxruntime's is the headline name)
RATIO_KEY = {"onnxruntime": "onnx_vs_torch_ratio", "openvino": "openvino_vs_torch_ratio"}


def onnxruntime_encode(model: Path, threads: int) -> tuple[Encode, str]:
    """An onnxruntime session of ``model`` on ``threads`` intra-op threads, and its version."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    # its threads would otherwise spin after each run, taking the cores from the torch call timed next
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    session = ort.InferenceSession(str(model), opts, providers=["CPUExecutionProvider"])
    return (lambda crops: session.run(None, {INPUT_NAME: to_tensor_batch(crops)})[0]), ort.__version__


def openvino_encode(model: Path, threads: int) -> tuple[Encode, str, str]:
    """The model compiled by OpenVINO for the CPU on ``threads`` threads: the call, its version and
    the precision it chose (ImportError where OpenVINO is not installed)."""
    import openvino as ov

    compiled = ov.Core().compile_model(str(model), "CPU", {"INFERENCE_NUM_THREADS": threads})
    output = compiled.output(0)
    precision = compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()   # "f32", "bf16"
    return (lambda crops: compiled([to_tensor_batch(crops)])[output]), ov.__version__, precision


def runtime_figures(name: str, n: int, ms: float, torch_ms: float, desc: np.ndarray, ref: np.ndarray) -> dict:
    """crops/s of one runtime, its ratio to our encoder's crops/s in the same rounds, and how
    closely its descriptors match ours."""
    return {f"{name}_crops_per_s": n / ms * 1000, f"{name}_ms": ms, RATIO_KEY[name]: torch_ms / ms,
            f"{name}_min_cosine": min_cosine(desc, ref)}


def bench_onnx_runtimes(encoder: CalcEncoder, crops: np.ndarray, warmup: int, repeats: int) -> dict:
    """Our encoder, onnxruntime and OpenVINO (when importable) on the same ``crops``, interleaved.

    ``onnx_vs_torch_ratio`` is onnxruntime's crops/s over ours (above 1: onnxruntime is faster).
    Without onnx or onnxruntime the section is skipped and ``onnx_note`` says why; without
    OpenVINO, ``openvino_note``."""
    try:
        import onnx  # noqa: F401   (torch's exporter needs it)
        import onnxruntime  # noqa: F401
    except ImportError as exc:
        return {"onnx_note": f"{exc.name} not installed (pip install onnx onnxruntime): not timed"}
    check_exportable(encoder, "the benchmarked encoder")
    threads = torch.get_num_threads()
    res: dict = {"onnx_batch": len(crops), "onnx_threads": threads, "onnx_opset": OPSET}
    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "calc_encoder.onnx"
        export_graph(encoder, model)
        ort_encode, res["onnxruntime_version"] = onnxruntime_encode(model, threads)
        runtimes: dict[str, Encode] = {"torch": lambda c: encoder.encode_prepared(c, batch_size=len(c)),
                                       "onnxruntime": ort_encode}
        try:
            runtimes["openvino"], res["openvino_version"], res["openvino_precision"] = openvino_encode(model, threads)
        except ImportError:
            res["openvino_note"] = "OpenVINO not installed (pip install openvino): not timed"
        timed = interleaved_median_ms([lambda f=f: f(crops) for f in runtimes.values()], warmup, repeats)
    (torch_ms, ref), *others = timed
    res["onnx_torch_crops_per_s"] = len(crops) / torch_ms * 1000
    for name, (ms, desc) in zip(list(runtimes)[1:], others):
        res.update(runtime_figures(name, len(crops), ms, torch_ms, desc, ref))
    return res
