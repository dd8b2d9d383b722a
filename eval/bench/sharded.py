"""10. A sharded map (landmarks/shards.py) queried from a fresh process: its peak RSS beside the
size of the map's landmark data, and its query time beside the same map in memory.

The map holds perturbed copies of the real descriptions (databases.PerturbedStream). The child
process (``python -m eval.bench.sharded MAP QUERIES``) imports everything, notes its RSS, opens
the map, answers every query and prints one JSON line: the RSS before opening, the peak after
the queries, the median query time and the keys it found. The parent times the same queries on
the in-memory map in between, so both see the machine alike, and checks the answers agree.
"""
from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from landmarks import ImageDescription, PlaceDatabase, PlaceRecognizer
from landmarks.shards import write_sharded

from .databases import PerturbedStream, shortlist_of
from .params import BenchParams

MIB = 2**20


def _peak_rss_mib() -> float:
    """This process's peak resident memory. Linux's VmHWM belongs to the process's own memory map;
    ru_maxrss would carry the parent's peak across fork and exec."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:")) / 1024
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024   # Linux and BSD report KiB


def _save_queries(queries: Sequence[ImageDescription], path: Path) -> None:
    """Queries as plain arrays (no pickle): padded landmarks and boxes with their counts."""
    n = max(q.n_landmarks for q in queries)
    lm = np.zeros((len(queries), n, queries[0].landmarks.shape[1]), np.float32)
    boxes = np.zeros((len(queries), n, 4), np.float32)
    for i, q in enumerate(queries):
        lm[i, :q.n_landmarks], boxes[i, :q.n_landmarks] = q.landmarks, q.boxes
    np.savez(path, landmarks=lm, boxes=boxes, counts=[q.n_landmarks for q in queries],
             holistic=np.stack([q.holistic for q in queries]), image_size=np.array([q.image_size for q in queries]))


def _load_queries(path: Path) -> list[ImageDescription]:
    z = np.load(path, allow_pickle=False)
    return [ImageDescription(boxes=z["boxes"][i, :c], landmarks=z["landmarks"][i, :c], holistic=z["holistic"][i],
                             image_size=tuple(int(v) for v in z["image_size"][i])) for i, c in enumerate(z["counts"])]


def bench_sharded(recognizer: PlaceRecognizer, bases: Sequence[ImageDescription], queries: Sequence[ImageDescription],
                  p: BenchParams, log: Callable[[str], None] = lambda s: None) -> dict:
    """The ``sharded_*`` keys; with ``p.sharded_images`` 0 the section is skipped (None, a note)."""
    if p.sharded_images <= 0 or not bases or not queries:
        return {"sharded_query_peak_rss_mib": None, "sharded_data_mib": None, "sharded_note": "not run"}
    stream = PerturbedStream(bases, np.random.default_rng(p.seed + 7), p.descriptor_noise, p.box_jitter)
    db = PlaceDatabase(recognizer)
    for i in range(p.sharded_images):
        db.add(f"img{i:06d}", stream.next())
    with tempfile.TemporaryDirectory(prefix="bench_sharded_") as tmp:
        folder, qfile = Path(tmp) / "map", Path(tmp) / "queries.npz"
        t = time.perf_counter()
        write_sharded(db, folder, shard_size=p.sharded_shard_size)
        write_s = time.perf_counter() - t
        data = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
        landmark_data = sum(f.stat().st_size for f in folder.rglob("landmarks.npy"))
        _save_queries(queries, qfile)
        with shortlist_of(db, p.shortlist):
            for q in queries[:1]:
                db.query(q, k=5)
            times = []
            want = []
            for q in queries:
                t = time.perf_counter()
                want.append([m.key for m in db.query(q, k=5)])
                times.append((time.perf_counter() - t) * 1000)
        log(f"sharded map: {p.sharded_images} images, {data / MIB:.0f} MiB on disk; querying it from a fresh process ...")
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
        run = subprocess.run([sys.executable, "-m", "eval.bench.sharded", str(folder), str(qfile), str(p.shortlist),
                              str(p.n_landmarks)],
                             capture_output=True, text=True, env=env, timeout=1800)
        if run.returncode != 0:
            return {"sharded_query_peak_rss_mib": None, "sharded_data_mib": data / MIB,
                    "sharded_note": f"child failed: {run.stderr.strip().splitlines()[-1:]}"}
        child = json.loads(run.stdout.strip().splitlines()[-1])
    return {"sharded_images": p.sharded_images, "sharded_shard_size": p.sharded_shard_size,
            "sharded_data_mib": data / MIB, "sharded_landmark_data_mib": landmark_data / MIB,
            "sharded_write_s": write_s,
            "sharded_query_peak_rss_mib": child["peak_rss_mib"],
            "sharded_rss_before_open_mib": child["rss_before_open_mib"],
            "sharded_query_ms": child["query_ms"], "sharded_in_memory_query_ms": statistics.median(times),
            "sharded_same_results": child["keys"] == want, "sharded_n_queries": len(queries),
            "sharded_shortlist": p.shortlist}


def _child(folder: str, queries_file: str, shortlist: int, n_landmarks: int) -> None:
    from .inputs import load_encoder, make_recognizer
    from landmarks.shards import ShardedMap

    recognizer = make_recognizer(load_encoder()[0], n_landmarks=n_landmarks)   # the map's own config
    recognizer.config.matching.shortlist = shortlist
    queries = _load_queries(Path(queries_file))
    before = _peak_rss_mib()
    sharded = ShardedMap.open(folder, recognizer)
    sharded.query(queries[0], k=5)
    keys, times = [], []
    for q in queries:
        t = time.perf_counter()
        keys.append([m.key for m in sharded.query(q, k=5)])
        times.append((time.perf_counter() - t) * 1000)
    print(json.dumps({"rss_before_open_mib": before, "peak_rss_mib": _peak_rss_mib(),
                      "query_ms": statistics.median(times), "keys": keys}))


if __name__ == "__main__":
    _child(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
