"""``python -m calc_core evaluate``: the model card's table, on real condition change first.

Holistic descriptors only (one per image). Rows: each weights file given (the bundled holistic and crop
weights by default), the untrained encoder (``CalcEncoder.untrained(seed=0)``, with each evaluated
preprocessing and holistic power), CALC's 3,648-D HOG with and without equalisation, and SeqSLAM's
raw pixels.
Columns: recall@1 / PR-AUC / recall at 100 % precision on the real development sets of
:mod:`eval.encoder_check` (Gardens Point pairs, nordland_sw20, gardens_point_mini), then on the
held-back synthetic check (a sanity check: it rewards exactly what training simulates).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from calc_core.data import load_gray, split_images
from calc_core.encoder import BUNDLED_HOLISTIC_WEIGHTS, BUNDLED_WEIGHTS, CalcEncoder
from calc_core.synthetic import make_synthetic_set
from calc_core.train import TrainConfig, load_config

SYNTHETIC_KEY = "synthetic"
# the training photos default to ../shared/data/train_images, which only a checkout beside the
# project's data has: a missing folder names the option that points elsewhere
DATA_DIR_HINT = "set data_dir in {config} or pass --config FILE"
DEFAULT_CONFIG = "configs/calc_train.toml"


def evaluation_config(path: str | None) -> TrainConfig:
    """The training config whose held-out photos make the synthetic check: ``--config``'s (a
    missing or bad file is an error, said before any set is loaded, never the defaults in its
    place), else the checkout's configs/calc_train.toml where the current folder has it, else the
    defaults (an installed package run from anywhere)."""
    if path is not None:
        return load_config(path)
    return load_config(DEFAULT_CONFIG) if Path(DEFAULT_CONFIG).is_file() else TrainConfig()


def _synthetic_set(cfg: TrainConfig, config_name: str):
    """The held-back synthetic check as a HolisticSet, or None when the training photos are absent."""
    from .encoder_check import HolisticSet

    try:
        _, held = split_images(cfg.data_dir, cfg.held_out_fraction, cfg.data_subsets)   # the check training logged
    except FileNotFoundError as exc:
        print(f"synthetic check left out: {exc} ({DATA_DIR_HINT.format(config=config_name)})")
        return None
    rs = make_synthetic_set(load_gray(held[: cfg.check_size], cfg.max_side))
    return HolisticSet(SYNTHETIC_KEY, "synthetic check (homography + tone change, held-back photos)",
                       rs.database, rs.queries, rs.ground_truth)


def descriptors(weights: list[Path]):
    """The table's rows: the given encoders, then the baselines with the same preprocessings."""
    from .encoder_check import calc_descriptor, hog_descriptor_rows, pixels_descriptor

    encoders = [(str(w), CalcEncoder.from_file(w, precision="fp32")) for w in weights]
    rows = [calc_descriptor(name, enc) for name, enc in encoders]
    # the untrained baseline gets each preprocessing and holistic power the evaluated files use
    for eq, power in sorted({(enc.equalize, enc.holistic_power) for _, enc in encoders}, key=str, reverse=True):
        label = f"equalize={eq}" + (f", holistic power {power:g}" if power != 1 else "")
        rows.append(calc_descriptor(f"untrained (seed 0, {label})",
                                    CalcEncoder.untrained(0, equalize=eq, precision="fp32", holistic_power=power)))
    rows += [hog_descriptor_rows(True), hog_descriptor_rows(False), pixels_descriptor()]
    return rows


def markdown_table(results: dict, sets) -> str:
    head = "| descriptor | " + " | ".join(f"{s.key} ({s.n_queries} q)" for s in sets) + " |"
    lines = [head, "|---" * (len(sets) + 1) + "|"]
    for name, per_set in results.items():
        cells = [f"{m['recall_at_1']:.3f} / {m['auc']:.3f} / {m['recall_at_100p']:.2f}"
                 for m in (per_set[s.key] for s in sets)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paired_text(results: dict, sets) -> str:
    """Each row after the first against the first, query by query, per set."""
    names = list(results)
    if len(names) < 2:
        return ""
    lines = [f"R@1 query by query against {names[0]}: queries only the row gets right / only {names[0]} does "
             "(exact sign test p; p > 0.05: the difference may be chance)"]
    for name in names[1:]:
        cells = [(s.key, results[name][s.key].get("paired_recall_at_1")) for s in sets]
        lines.append(f"  {name}: " + ", ".join(f"{key} {c['only_this']}/{c['only_other']} (p {c['p_value']:.2g})"
                                              for key, c in cells if c))
    return "\n".join(lines)


def check_json_out(json_out: Path) -> None:
    """Said before the long run, not after it, with the figures lost: ``--json`` must be a file
    this process can write (it is opened for appending, and removed again if it was not there)."""
    if json_out.is_dir() or not json_out.parent.is_dir():
        raise ValueError(f"--json {json_out}: " + ("is a folder" if json_out.is_dir() else
                                                   f"no folder {json_out.parent} to write into"))
    if json_out.exists() and not json_out.is_file():   # opening a FIFO would wait for a reader
        raise ValueError(f"--json {json_out}: not a regular file (a FIFO or device?)")
    existed = json_out.exists()
    try:
        json_out.open("a").close()
    except OSError as exc:
        raise OSError(f"--json {json_out}: cannot write it ({exc.strerror or exc})") from None
    if not existed:
        json_out.unlink()


def run_evaluate(args) -> dict:
    from .encoder_check import descriptor_scores, load_real_sets, score_metrics
    from .metrics import correct_at_k, paired_recall

    if args.data_root and Path(args.data_root).is_file():
        raise ValueError(f"--data-root {args.data_root}: is a file, not a folder")
    if args.json:
        check_json_out(Path(args.json))
    cfg = evaluation_config(args.config)
    weights = [Path(w) for w in args.weights] or [BUNDLED_HOLISTIC_WEIGHTS, BUNDLED_WEIGHTS]
    rows = descriptors(weights)          # a bad weights file fails before any image is read
    sets = load_real_sets(args.data_root, download=not args.no_download)
    synthetic = _synthetic_set(cfg, args.config or DEFAULT_CONFIG)
    if synthetic is not None:
        sets.append(synthetic)
    if not sets:
        raise FileNotFoundError("no evaluation set found: pass --data-root (the folder holding "
                                "GardensPoint/, nordland_sw20/, gardens_point_mini/)"
                                + (", or drop --no-download to fetch gardens_point_mini" if args.no_download else ""))
    results: dict[str, dict] = {}
    first_correct: dict[str, np.ndarray] = {}
    for d in rows:
        results[d.name] = {}
        for s in sets:
            scores = descriptor_scores(d, s)
            results[d.name][s.key] = score_metrics(scores, s)
            correct = correct_at_k(scores, s.ground_truth, 1)
            if s.key not in first_correct:   # every later row, query by query against the first
                first_correct[s.key] = correct
            else:
                results[d.name][s.key]["paired_recall_at_1"] = dataclasses.asdict(
                    paired_recall(correct, first_correct[s.key]))
        if not args.markdown:
            print(f"{d.name[:58]:58s} " + "  ".join(
                f"{s.key} {results[d.name][s.key]['recall_at_1']:.3f}/{results[d.name][s.key]['auc']:.3f}"
                for s in sets), flush=True)
    print("cells: recall@1 / PR-AUC / recall at 100 % precision; queries per set:")
    for s in sets:
        print(f"  {s.key}: {s.title}: {s.n_queries} queries, {len(s.database)} database images")
    if args.markdown:
        print(markdown_table(results, sets))
    print(paired_text(results, sets))
    if args.json:
        Path(args.json).write_text(json.dumps({"sets": {s.key: {"title": s.title, "queries": s.n_queries,
                                                                 "database": len(s.database)} for s in sets},
                                               "results": results}, indent=2))
    return results
