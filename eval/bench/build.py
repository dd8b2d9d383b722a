"""11. Building a sharded map from real photos (landmarks/build.py): Ray workers against this one
process, in the same run, on the same images; and whether both wrote the same bytes.

Ray's start (``ray.init``) is timed apart from the build, which includes starting the workers
(each imports torch and loads the recogniser); ``ray_build_speedup`` is the one-process wall time
over Ray's whole wall time, start included, ``ray_build_speedup_after_start`` leaves the start out.
The images are read once beforehand, so neither run pays for a cold disk.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Callable, Sequence

from landmarks import PlaceRecognizer
from landmarks.build import build_map

from .params import BenchParams


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and not p.name.endswith(".lock")}


def bench_ray_build(recognizer: PlaceRecognizer, paths: Sequence[Path], p: BenchParams,
                    log: Callable[[str], None] = lambda s: None) -> dict:
    """The ``ray_build_*`` keys; None with a note when Ray is missing or there are no photos."""
    none = {"ray_build_speedup": None}
    try:
        import ray
    except ImportError:
        return {**none, "ray_build_note": "Ray is not installed (pip install ray)"}
    if not paths:
        return {**none, "ray_build_note": "no training photos to build from"}
    items = [(f"{i:05d}_{path.name}", path) for i, path in enumerate(paths)]
    for _, path in items:       # into the page cache: both runs read warm files
        path.read_bytes()
    with tempfile.TemporaryDirectory(prefix="bench_build_") as tmp:
        log(f"map build of {len(items)} photos in this process ...")
        t = time.perf_counter()
        local = build_map(recognizer.config, items, Path(tmp) / "local", shard_size=p.build_shard_size,
                          recognizer=recognizer)
        local_s = time.perf_counter() - t
        log(f"the same on Ray, {p.build_workers} workers ...")
        t = time.perf_counter()
        ray.init(num_cpus=p.build_workers, include_dashboard=False, log_to_driver=False, configure_logging=False,
                 object_store_memory=200 * 2**20)
        start_s = time.perf_counter() - t
        try:
            t = time.perf_counter()
            build_map(recognizer.config, items, Path(tmp) / "ray", engine="ray", workers=p.build_workers,
                      shard_size=p.build_shard_size)
            ray_s = time.perf_counter() - t
        finally:
            ray.shutdown()
        same = _tree(Path(tmp) / "local") == _tree(Path(tmp) / "ray")
    return {"ray_build_speedup": local_s / (start_s + ray_s), "ray_build_speedup_after_start": local_s / ray_s,
            "ray_build_local_s": local_s, "ray_build_start_s": start_s, "ray_build_s": ray_s,
            "ray_build_images": local.added, "ray_build_skipped": len(local.skipped),
            "ray_build_workers": p.build_workers, "ray_build_shard_size": p.build_shard_size,
            "ray_build_same_bytes": same}
