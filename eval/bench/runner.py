"""The whole run: describe the real images once, then every section in turn, into one dict
(the keys ``--json`` writes)."""
from __future__ import annotations

import resource
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import cv2

from eval.datasets import gardens_point_mini
from landmarks import PlaceDatabase, PlaceRecognizer, RecognizerConfig
from landmarks.images import load_image

from .build import bench_ray_build
from .describe import bench_describe, bench_describe_fewer_landmarks
from .encoder import bench_encoder, bench_fresh_process_malloc, real_crops
from .inputs import describe_all, load_encoder, machine_info, make_recognizer, train_image_sample, train_images_dir
from .memory import bench_float16, peak_rss_mb, storage_bytes_per_image
from .onnx import bench_onnx_runtimes
from .params import BenchParams
from .queries import bench_queries, bench_whitened_landmarks
from .recall import recall_headline, recall_sets
from .reference import reference_speed_section
from .sharded import bench_sharded
from .shortlist_scale import bench_shortlist_scale


def run(p: BenchParams, mini_root: str | Path | None = None, train_root: Path | None = None,
        bing_dir: str | Path | None = None, log: Callable[[str], None] = lambda s: None,
        data_root: str | Path | None = None) -> dict:
    """Every measurement of the table as one dict (the keys ``--json`` writes). gardens_point_mini
    is found as ``landmarks eval`` finds it (``mini_root``: --mini-dir, ``data_root``: --data-root);
    ``train_root``: the training photos (default :func:`inputs.train_images_dir`)."""
    t_start = time.perf_counter()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    cpu_start = ru.ru_utime + ru.ru_stime
    _log = log
    log = lambda s: _log(f"[{time.perf_counter() - t_start:6.1f} s] {s}")  # noqa: E731
    encoder, weights = load_encoder()
    recognizer = make_recognizer(encoder, bing_dir, p.n_landmarks)
    res: dict = {"params": asdict(p), "weights": weights, "machine": machine_info(encoder)}

    ds = gardens_point_mini(mini_root, data_root=data_root, log=log)
    train_root = train_images_dir(train_root)
    night_paths, day_paths = ds.database[:p.n_pairs], ds.queries[:p.n_pairs]
    log(f"describing {2 * len(day_paths)} gardens_point_mini images ...")
    night_img = [load_image(x) for x in night_paths]
    day_img = [load_image(x) for x in day_paths]
    night = describe_all(recognizer, night_img, "night images")
    day = describe_all(recognizer, day_img, "day images")
    train_paths = train_image_sample(p.n_train_images, train_root, log)
    log(f"describing {len(train_paths)} training images ...")
    train = describe_all(recognizer, train_paths, "training images")

    log("encoder throughput ...")
    batches = real_crops(recognizer, night_img + day_img, night + day)
    res.update(bench_encoder(encoder, batches, p.encoder_batches, p.encoder_warmup, p.encoder_repeats))
    res["encoder_crops_available"] = int(sum(len(b) for b in batches))

    if p.fresh_process_rounds:
        log("encoder in fresh processes, freed memory retained or not ...")
        res.update(bench_fresh_process_malloc(batch=p.image_batch, repeats=p.encoder_repeats + 4, rounds=p.fresh_process_rounds))

    log("describe 640x480 ...")
    img640 = cv2.resize(day_img[0], (640, 480), interpolation=cv2.INTER_AREA)
    res.update(bench_describe(recognizer, img640, p.describe_warmup, p.describe_runs))
    res.update(bench_describe_fewer_landmarks(recognizer, img640, p.fewer_landmarks, p.describe_warmup,
                                              p.describe_runs))

    port_batch = next((b for b in batches if len(b) == p.image_batch), batches[0])
    log("encoder beside onnxruntime / OpenVINO ...")
    res.update(bench_onnx_runtimes(encoder, port_batch, p.encoder_warmup, p.encoder_repeats))

    def beside_the_port(db: PlaceDatabase, db8: PlaceDatabase) -> dict:
        return reference_speed_section(recognizer, img640, port_batch, db, db8, day, p.query_warmup,
                                       p.reference_rounds, log)

    log(f"query time at {', '.join(map(str, p.db_sizes))} images ...")
    q_res, big_db = bench_queries(recognizer, night + day + train, day, p, at_1k=beside_the_port)
    res.update(q_res)
    res.update(storage_bytes_per_image(big_db))
    del big_db
    default = PlaceRecognizer(RecognizerConfig(proposals=recognizer.config.proposals), encoder=encoder,
                              holistic_encoder=recognizer.holistic_encoder)
    if default.whitens_landmarks:   # crop weights with a landmark whitening (the bundled ones)
        log("the default recogniser's whitened landmarks against uncentred ones ...")
        bases_w = [default.describe(x) for x in night_img + day_img + train_paths]
        res.update(bench_whitened_landmarks(recognizer, default, (night + day + train, bases_w),
                                            (day, bases_w[len(night):len(night) + len(day)]), p,
                                            n=min(1_000, p.exhaustive_max)))

    log("two-stage recall ...")
    res["recall_sets"] = sets = recall_sets(recognizer, night, day, p, train_root, log)
    res.update(recall_headline(sets))
    res.update(bench_float16(recognizer, night, day))
    log("sharded map from a fresh process ...")
    res.update(bench_sharded(recognizer, night + day + train, day, p, log))
    res["peak_rss_mb"] = peak_rss_mb()   # of the sections above: the synthetic maps below reach 4.3 GB
    log("map build on Ray against one process ...")
    res.update(bench_ray_build(recognizer, train_image_sample(p.build_images, train_root, log), p, log))
    log("holistic shortlist at scale ...")
    res.update(bench_shortlist_scale(p, log))
    res["shortlist_scale_peak_rss_mb"] = peak_rss_mb()
    log("done")
    res["n_base_descriptions"] = len(night) + len(day) + len(train)
    res["runtime_s"] = time.perf_counter() - t_start
    ru = resource.getrusage(resource.RUSAGE_SELF)
    res["cpu_s"] = ru.ru_utime + ru.ru_stime - cpu_start
    # below ~1 per thread means other processes held the cores: wall-clock times are inflated
    res["cpu_per_wall"] = res["cpu_s"] / res["runtime_s"]
    return res
