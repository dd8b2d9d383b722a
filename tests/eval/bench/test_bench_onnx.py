"""eval.bench.onnx: our encoder beside onnxruntime (and OpenVINO where installed), no timing assertions."""
from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest

from calc_core import CalcEncoder
from eval.bench import onnx as bench_onnx
from eval.bench.output import format_table, onnx_rows

HAVE_OPENVINO = importlib.util.find_spec("openvino") is not None


@pytest.fixture(scope="module")
def tiny_section() -> dict:
    pytest.importorskip("onnx", reason="onnx not installed (pip install onnx onnxruntime)")
    pytest.importorskip("onnxruntime", reason="onnxruntime not installed (pip install onnx onnxruntime)")
    crops = np.random.default_rng(0).integers(0, 256, (3, 120, 160), dtype=np.uint8)
    return bench_onnx.bench_onnx_runtimes(CalcEncoder.untrained(0), crops, warmup=0, repeats=1)


def test_the_section_gives_positive_figures(tiny_section):
    r = tiny_section
    assert r["onnx_batch"] == 3 and r["onnx_opset"] == 17 and r["onnx_threads"] >= 1
    for key in ("onnxruntime_crops_per_s", "onnx_vs_torch_ratio", "onnx_torch_crops_per_s"):
        assert r[key] > 0, key
    assert r["onnx_vs_torch_ratio"] == pytest.approx(r["onnxruntime_crops_per_s"] / r["onnx_torch_crops_per_s"])
    assert r["onnxruntime_min_cosine"] >= 0.999         # the same network, fp32 against ours (maybe bf16)
    if HAVE_OPENVINO:
        assert r["openvino_crops_per_s"] > 0 and r["openvino_vs_torch_ratio"] > 0 and "openvino_note" not in r
    else:
        assert "OpenVINO not installed" in r["openvino_note"] and "openvino_crops_per_s" not in r


def test_the_table_shows_raw_crops_per_s_and_the_ratio(tiny_section):
    rows = list(onnx_rows(tiny_section))
    assert rows[0][0].startswith("encoder, batch 3: onnxruntime") and rows[0][1].endswith("crops/s")
    assert f"x{tiny_section['onnx_vs_torch_ratio']:.2f}" in rows[0][2]
    assert len(rows) == 2 and ("skipped" in rows[1][1]) != HAVE_OPENVINO


def test_without_onnxruntime_the_section_is_skipped_with_a_note(monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    r = bench_onnx.bench_onnx_runtimes(CalcEncoder.untrained(0), np.zeros((1, 120, 160), np.uint8), 0, 1)
    assert r == {"onnx_note": "onnxruntime not installed (pip install onnx onnxruntime): not timed"}
    assert list(onnx_rows(r)) == [("encoder: onnxruntime / OpenVINO", "skipped", r["onnx_note"])]
    assert list(onnx_rows({})) == []                    # a JSON from before this section: no row


def test_the_whole_run_includes_the_section(tiny_section, tiny_run):   # tiny_section: skipped without onnx
    assert tiny_run["onnxruntime_crops_per_s"] > 0 and tiny_run["onnx_vs_torch_ratio"] > 0
    assert "onnxruntime" in format_table(tiny_run)
