"""Layers point one way: calc_core <- landmarks <- eval. The calc_core library imports with eval
and landmarks blocked (its command line, calc_core.__main__, is the application on top)."""
import subprocess
import sys

import calc_core

LIBRARY_MODULES = ["calc_core", "calc_core.train", "calc_core.encoder", "calc_core.metrics", "calc_core.appearance",
                   "calc_core.whitening", "calc_core.synthetic", "calc_core.data", "calc_core.progress",
                   "calc_core.onnx_export"]

BLOCK = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("eval", "landmarks"):
            raise ImportError(f"calc_core must not import {name}")
sys.meta_path.insert(0, Block())
import importlib
for m in sys.argv[1:]:
    importlib.import_module(m)
from calc_core.metrics import evaluate_scores   # training's metrics come from calc_core itself
print("ok")
"""


def test_calc_core_imports_without_eval_or_landmarks():
    r = subprocess.run([sys.executable, "-c", BLOCK, *LIBRARY_MODULES], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_the_blocker_would_catch_an_upward_import():
    r = subprocess.run([sys.executable, "-c", BLOCK, "eval.metrics"], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "must not import eval" in r.stderr
