"""``python -m landmarks eval DATASET``: every method on one dataset, PR metrics, plots, score dumps.

Per method: describe every database and query image (timed, cached on disk), score each query
against the whole database (timed), then the CALC paper's protocol (see calc_core/metrics.py).
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calc_core.progress import counted
from landmarks.sequence import PATH_SCORES, parse_velocity_range

from .metrics import correct_at_k, evaluate_scores, paired_recall
from .methods import ALL_METHODS, OPTIONAL_METHODS, make_method

DATASETS = ("gardens_point", "gardens_point_mini", "folders")
DATASET_HELP = ("gardens_point (the benchmark, downloaded once), gardens_point_mini (10 day/night pairs, "
                "fetched on first use) or folders (your own: --database and --queries)")
# the three standard Gardens Point pairs (database:query), which `eval gardens_point` runs
# without --pair; published numbers (e.g. Schubert et al.'s VPR tutorial) use day_right:night_right
GP_PAIRS = {"day_left:day_right": "viewpoint", "day_right:night_right": "day/night",
            "day_left:night_right": "viewpoint + day/night"}


def add_dataset_options(p: argparse.ArgumentParser, pair_default: str | None = None) -> None:
    """Where the evaluation data is and how its ground truth is defined (eval and ablate share
    these); ``pair_default``: the one pair a command runs without --pair (None: eval's three)."""
    default = pair_default or f"the three pairs {', '.join(GP_PAIRS)} in one table"
    p.add_argument("--pair", help=f"gardens_point traversals database:query (default: {default})")
    p.add_argument("--tolerance", type=int, help="frames either side that count as the same place "
                   "(gardens_point default 2; for folders, query i matches database i give or take N, both "
                   "in natural filename order; or use --ground-truth)")
    p.add_argument("--data-root", help="where datasets live (default $LANDMARKS_DATA_ROOT, else the user cache, "
                   "$XDG_CACHE_HOME/landmarks or ~/.cache/landmarks; a dataset missing there is taken from "
                   "../shared/data beside the repository if it is there)")
    p.add_argument("--no-download", action="store_true", help="never download; fail with instructions instead")
    p.add_argument("--mini-dir", help="gardens_point_mini folder (default $LANDMARKS_GP_MINI, else <data root>/"
                   "gardens_point_mini, else ../shared/data/gardens_point_mini, else downloaded into the data root)")
    p.add_argument("--database", help="folders: database image folder")
    p.add_argument("--queries", help="folders: query image folder")
    p.add_argument("--ground-truth", help="folders: CSV of query_filename,database_filename rows "
                   "(an empty database cell: a query whose place is not in the database)")
    p.add_argument("--unmatched-queries", metavar="DIR", help="folders: more queries whose places are "
                   "not in the database; reports how many a calibrated relocaliser wrongly accepts")


def add_eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", choices=DATASETS, help=DATASET_HELP)
    add_dataset_options(p)
    p.add_argument("--methods", default=",".join(ALL_METHODS),
                   help=f"comma list from {', '.join(ALL_METHODS + OPTIONAL_METHODS)} (default: {','.join(ALL_METHODS)})")
    p.add_argument("--config", help="recogniser TOML")
    p.add_argument("--weights", help="CALC weights file for crops and whole images (default: the bundled crop and "
                   "holistic weights)")
    p.add_argument("--bing-dir", help="folder holding the BING model files")
    p.add_argument("--out", help="write results.json, pr_curves.png, matches.png and scores.npz here: for "
                   "gardens_point without --pair into one subfolder per pair, DB_to_QUERY/, plus summary.json")
    p.add_argument("--cache-dir", help="descriptor cache (default: descriptor_cache in the user cache, "
                   "~/.cache/landmarks on Linux)")
    p.add_argument("--sequence-length", type=int, default=1, metavar="L",
                   help="score each query by the best constant-velocity path through its last L frames "
                        "(SeqSLAM; queries and database in frame order); 1 = single frames (default)")
    p.add_argument("--sequence-velocity", default="0.8:1.25", metavar="MIN:MAX",
                   help="database images per query frame that sequence paths may take (default 0.8:1.25)")
    p.add_argument("--sequence-score", choices=PATH_SCORES, default=PATH_SCORES[0],
                   help="a path's score: sum of its z-scores / sqrt(frames) (stouffer, the default: a longer "
                        "agreeing path is more confident) or their mean; the same ranking within a query, so "
                        "R@k is the same, PR-AUC and R@100P differ")
    p.add_argument("--no-cache", action="store_true", help="recompute every descriptor")


@dataclass
class LoadedSet:
    names: list[str]
    images: list[np.ndarray]
    keep: np.ndarray  # indices into the dataset's list that loaded


@dataclass
class MethodResult:
    name: str
    scores: np.ndarray
    metrics: object
    extract_ms: float
    query_ms: float
    extra: dict = field(default_factory=dict)
    extract_cached: bool = False   # extract_ms was measured when the descriptor cache was filled


def load_images(paths, skipped: list[str]) -> LoadedSet:
    """Read every file; unreadable ones are warned about, listed in ``skipped`` and left out."""
    from landmarks.images import load_image
    from calc_core import InvalidImageError

    from calc_core.progress import progress

    names, images, keep = [], [], []
    for k, p in enumerate(progress(paths, "reading images")):
        try:
            images.append(load_image(p))
        except InvalidImageError as exc:
            print(f"warning: skipped {exc}", file=sys.stderr)
            skipped.append(str(p))
            continue
        names.append(Path(p).name)
        keep.append(k)
    return LoadedSet(names, images, np.asarray(keep, dtype=np.int64))


# the dataset options (add_dataset_options) each dataset reads
DATASET_OPTIONS = {"gardens_point": ("pair", "tolerance"), "gardens_point_mini": ("mini_dir",),
                   "folders": ("database", "queries", "ground_truth", "unmatched_queries", "tolerance")}


_said: set[str] = set()


def say_once(line: str) -> None:
    """A dataset's note on stderr, once per process: `eval gardens_point` loads three pairs from
    one folder, and "using the copy beside the checkout" is news the first time only."""
    if line not in _said:
        _said.add(line)
        print(line, file=sys.stderr)


def build_dataset(args, pair: str | None = None):
    """The dataset the arguments name; ``pair`` overrides ``args.pair`` (Gardens Point)."""
    from . import datasets

    for option in sorted(set().union(*DATASET_OPTIONS.values()) - set(DATASET_OPTIONS[args.dataset])):
        if getattr(args, option, None) is not None:   # refused, not silently ignored
            readers = " / ".join(name for name, names in DATASET_OPTIONS.items() if option in names)
            raise ValueError(f"--{option.replace('_', '-')} is for eval {readers}, not {args.dataset}")
    if args.dataset == "gardens_point_mini":
        return datasets.gardens_point_mini(args.mini_dir, download=not args.no_download, data_root=args.data_root,
                                           log=say_once)
    if args.dataset == "gardens_point":
        return datasets.gardens_point(args.data_root, pair=pair or args.pair or "day_left:night_right",
                                      tolerance=2 if args.tolerance is None else args.tolerance,
                                      download=not args.no_download, log=say_once)
    if not args.database or not args.queries:
        raise ValueError("eval folders needs --database DIR and --queries DIR")
    if (args.tolerance is None) == (args.ground_truth is None):
        raise ValueError("eval folders needs exactly one of --tolerance N or --ground-truth FILE.csv")
    return datasets.folders(args.database, args.queries, tolerance=args.tolerance, ground_truth_csv=args.ground_truth,
                            unmatched_dir=args.unmatched_queries)


# -- descriptor cache -------------------------------------------------------------------------
def _describe_key(method, recognizer) -> str:
    if method.name in ("landmarks", "fusion"):
        from landmarks.database import describing_options

        # the options that change a description (not where the BING files lie), as maps record them
        options = describing_options(recognizer.config.to_dict())
        # fp32 and bf16 forwards give (slightly) different descriptors
        precisions = [recognizer.encoder.precision, recognizer.holistic_encoder.precision]
        # whitening by its effect, as maps record it (`[crops] whiten` does nothing without one)
        return "landmarks:" + json.dumps([options, recognizer.weights_hash, precisions,
                                          recognizer.whitens_landmarks], sort_keys=True)
    if method.name == "holistic":
        return f"holistic:{recognizer.holistic_encoder.weights_hash}:{recognizer.holistic_encoder.precision}"
    return method.name + ":" + json.dumps(getattr(method, "cache_params", {}), sort_keys=True)


# bump when describing code changes what a cache entry would hold for the same files and options
CACHE_FORMAT = 3   # 3: whitened landmark descriptors stored without their zero padding
_file_digests: dict[tuple, str] = {}   # (path, inode, size, mtime, ctime) -> content digest, this process


def _file_digest(path: Path) -> str:
    """The content digest of the (resolved) ``path``: a cache entry follows what the image holds,
    not its size and time (copies made with ``cp -p`` or unpacked from an archive keep both)."""
    st = os.stat(path)
    # ctime changes with every write and cannot be set back (utime sets mtime only)
    stat_key = (str(path), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    if stat_key not in _file_digests:
        with open(path, "rb") as f:
            _file_digests[stat_key] = hashlib.file_digest(f, "sha1").hexdigest()
    return _file_digests[stat_key]


def _files_key(paths) -> str:
    h = hashlib.sha1(f"cache format {CACHE_FORMAT}\n".encode())
    for p in paths:
        resolved = Path(p).resolve()
        h.update(f"{resolved}|{_file_digest(resolved)}\n".encode())
    return h.hexdigest()


def write_or_remove(path: Path, write) -> None:
    """``write`` into a temp file beside ``path`` (calc_core.files.temp_path_beside), then renamed
    over it: an interrupted or failed write leaves the old file or none, never half of one. Where
    it fails (a full disk) the OSError names ``path`` in one line instead of a bare "[Errno 28] No
    space left on device"."""
    from calc_core.files import temp_path_beside

    tmp = temp_path_beside(path)
    try:
        write(tmp)
        tmp.replace(path)
    except OSError as exc:
        raise OSError(f"cannot write {path}: {exc.strerror or exc}") from None
    finally:
        tmp.unlink(missing_ok=True)


def _save_descriptors(path: Path, descs, extract_ms: float) -> bool:
    from landmarks.recognizer import ImageDescription

    if isinstance(descs, np.ndarray):
        arrays = {"kind": np.array("array"), "desc": descs}
    elif isinstance(descs, list) and all(isinstance(d, ImageDescription) for d in descs):
        arrays = {"kind": np.array("descriptions"),
                  "counts": np.array([d.n_landmarks for d in descs], np.int64),
                  "boxes": np.concatenate([d.boxes for d in descs]) if descs else np.zeros((0, 4), np.float32),
                  "landmarks": np.concatenate([d.landmarks for d in descs]) if descs else np.zeros((0, 1), np.float32),
                  "holistic": np.stack([d.holistic for d in descs]) if descs else np.zeros((0, 1064), np.float32),
                  "image_size": np.array([d.image_size for d in descs], np.int64).reshape(-1, 2)}
    else:
        return False  # e.g. sparse BoW vectors: cheap enough to recompute
    path.parent.mkdir(parents=True, exist_ok=True)
    # through a temp file of this process's own: two runs sharing a cache never rename each
    # other's half-written entry
    write_or_remove(path, lambda p: np.savez(p, extract_ms=np.array(extract_ms), **arrays))
    return True


def _load_descriptors(path: Path, n_images: int):
    """A cache entry for ``n_images`` images, or None when it is missing, stale, damaged or
    inconsistent (then it is recomputed): readable but wrong arrays must not crash a later run."""
    from calc_core import DESCRIPTOR_DIM
    from landmarks.recognizer import ImageDescription

    try:
        with np.load(path, allow_pickle=False) as z:
            kind = str(z["kind"])
            ms = float(z["extract_ms"])
            if kind == "array":
                desc = z["desc"]
                ok = desc.ndim == 2 and len(desc) == n_images and np.isfinite(desc).all()
                return (desc, ms) if ok else None
            # each array read once: every z[name] decompresses the whole array again
            counts, boxes, landmarks, holistic, sizes = (z[name] for name in
                                                         ("counts", "boxes", "landmarks", "holistic", "image_size"))
            total = int(counts.sum()) if counts.ndim == 1 and (counts >= 0).all() else -1
            if not (len(counts) == len(holistic) == len(sizes) == n_images and total == len(landmarks) == len(boxes)
                    and landmarks.ndim == 2 and 1 <= landmarks.shape[1] <= DESCRIPTOR_DIM   # landmark_dim
                    and holistic.shape[1:] == (DESCRIPTOR_DIM,)
                    and boxes.shape[1:] == (4,) and sizes.shape[1:] == (2,)
                    and np.isfinite(landmarks).all() and np.isfinite(holistic).all()):
                return None
            ends = np.cumsum(counts)
            starts = ends - counts
            descs = [ImageDescription(boxes=boxes[s:e], landmarks=landmarks[s:e], holistic=holistic[k],
                                      image_size=tuple(int(v) for v in sizes[k]))
                     for k, (s, e) in enumerate(zip(starts, ends))]
            return descs, ms
    except Exception:  # a stale or damaged cache entry is simply recomputed
        return None


def describe_cached(method, recognizer, images, paths, dataset_name, split, cache_dir, memo):
    """(descriptors, extract ms per image, whether both came from the disk cache) from ``memo``,
    the disk cache or a fresh describe."""
    describe_key = _describe_key(method, recognizer)
    # by the files alone, not the set or the role they play: day_right as one pair's queries and
    # another's database is one entry
    key = f"{describe_key}|{_files_key(paths)}"
    if key in memo:
        return memo[key]
    digest = hashlib.sha1(key.encode()).hexdigest()[:20]
    # named by what is described, not by the method: landmarks and fusion share one file
    kind = describe_key.split(":", 1)[0]
    folder = Path(paths[0]).resolve().parent.name if len(paths) else "none"   # named for whoever looks in the cache
    safe_name = "".join(c if c.isalnum() or c in "-_." else "_" for c in folder)
    path = Path(cache_dir) / f"{safe_name}-{kind}-{digest}.npz" if cache_dir and getattr(method, "cacheable", True) \
        else None
    if path is not None and path.exists():
        loaded = _load_descriptors(path, len(images))
        if loaded is not None:
            memo[key] = (*loaded, True)
            return memo[key]
    # minutes for a large set on first use: say what the silence is (stderr; results stay on stdout)
    print(f"{dataset_name} {split}: describing {counted(len(images), 'image')} ({kind})"
          + ("; cached for later runs" if path is not None else ""), file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    descs = method.describe(images)
    ms = (time.perf_counter() - t0) * 1000 / max(len(images), 1)
    if path is not None:
        _save_descriptors(path, descs, ms)
    memo[key] = (descs, ms, False)
    return memo[key]


# -- the run --------------------------------------------------------------------------------------
def parse_methods(text: str) -> list[str]:
    names = [m.strip() for m in text.split(",") if m.strip()]
    accepted = ALL_METHODS + OPTIONAL_METHODS
    bad = [m for m in names if m not in accepted]
    if bad or not names:
        raise ValueError(f"--methods: unknown {', '.join(bad) or '(empty)'}; accepted: {', '.join(accepted)}")
    return list(dict.fromkeys(names))


def sequence_scores_over_gaps(scores: np.ndarray, query_keep: np.ndarray, db_keep: np.ndarray, n_database: int,
                              query_runs, length: int, path_velocities, path_score: str) -> np.ndarray:
    """Sequence scores of the readable frames, as if the unreadable ones were there: a skipped
    database frame keeps its place (a column of filler, which sequence matching counts as the row
    mean), so paths keep their velocity across it; a skipped query frame ends a run of frames, so
    no path joins the frames on either side of it as if they were consecutive."""
    from landmarks.sequence import sequence_scores

    full = np.full((len(scores), n_database), np.nan)
    full[:, db_keep] = scores
    runs = np.zeros(len(query_keep), np.int64) if query_runs is None else np.asarray(query_runs)[query_keep]
    starts = np.r_[True, (np.diff(query_keep) > 1) | (runs[1:] != runs[:-1])]
    return sequence_scores(full, length, path_velocities, query_runs=np.cumsum(starts),
                           path_score=path_score)[:, db_keep]


def evaluate(dataset, recognizer, methods: list[str], cache_dir: str | None, sequence_length: int = 1,
             path_velocities=None, path_score: str = "stouffer") -> dict:
    """Every method on ``dataset``; with ``sequence_length`` > 1 each method's score matrix is
    sequence-matched (landmarks.sequence, paths scored by ``path_score``) before the metrics."""
    skipped: list[str] = []
    db = load_images(dataset.database, skipped)
    qs = load_images(dataset.queries, skipped)
    for what, loaded, paths in (("database", db, dataset.database), ("query", qs, dataset.queries)):
        if not loaded.images:
            raise ValueError(f"none of the {len(paths)} {what} images of {dataset.name} could be read")
    gt = dataset.ground_truth[np.ix_(qs.keep, db.keep)]
    # a query whose only true matches were unreadable still has its place in the map: a miss,
    # not a query "without a true match"
    has_match = dataset.ground_truth[qs.keep].any(axis=1)
    unanswerable = [dataset.queries[i].name for i in qs.keep[has_match & ~gt.any(axis=1)]]
    if unanswerable:
        print(f"warning: the true matches of {len(unanswerable)} queries could not be read "
              f"({', '.join(unanswerable[:5])}{', ...' if len(unanswerable) > 5 else ''}); "
              "they count as misses", file=sys.stderr)
    memo: dict = {}
    results: list[MethodResult] = []
    for name in methods:
        method = make_method(name, recognizer)
        db_paths = [dataset.database[i] for i in db.keep]
        q_paths = [dataset.queries[i] for i in qs.keep]
        db_desc, db_ms, db_cached = describe_cached(method, recognizer, db.images, db_paths, dataset.name,
                                                    "database", cache_dir, memo)
        q_desc, q_ms, q_cached = describe_cached(method, recognizer, qs.images, q_paths, dataset.name,
                                                 "queries", cache_dir, memo)
        from_cache = db_cached or q_cached
        t0 = time.perf_counter()
        scores = method.score(q_desc, db_desc)
        query_ms = (time.perf_counter() - t0) * 1000 / max(len(qs.images), 1)
        if sequence_length > 1:
            # shortlist filler is not a score: sequence matching counts it as the row's mean
            filler = ~getattr(method, "scored", np.ones(scores.shape, bool))
            scores = sequence_scores_over_gaps(np.where(filler, np.nan, scores), qs.keep, db.keep,
                                               len(dataset.database), dataset.query_runs, sequence_length,
                                               path_velocities, path_score)
        n_total = len(db.images) + len(qs.images)
        extract_ms = (db_ms * len(db.images) + q_ms * len(qs.images)) / max(n_total, 1)
        extra = {}
        if hasattr(method, "fallback_rate"):
            extra["holistic_fallback_rate"] = method.fallback_rate(q_desc)
        if name == "landmarks" and getattr(method, "checked", None):
            extra["verification"] = method.verification_check(gt)
        results.append(MethodResult(name, scores, evaluate_scores(scores, gt, has_match), extract_ms, query_ms, extra, from_cache))
        if name in ("landmarks", "fusion"):
            memo["_landmark_descs"] = (db_desc, q_desc)
    return {"db": db, "queries": qs, "ground_truth": gt, "has_match": has_match, "unanswerable": unanswerable,
            "skipped": skipped, "results": results, "memo": memo,
            "sequence_length": sequence_length, "sequence_score": path_score if sequence_length > 1 else None,
            "sequence_velocities": None if path_velocities is None else [float(v) for v in path_velocities]}


def results_json(dataset, recognizer, run: dict) -> dict:
    out = {"dataset": dataset.name, "pair": dataset.pair, "tolerance": dataset.tolerance,
           "n_queries": len(run["queries"].images), "n_database": len(run["db"].images),
           "sequence_length": run.get("sequence_length", 1), "sequence_velocities": run.get("sequence_velocities"),
           "sequence_score": run.get("sequence_score"),
           "skipped_files": run["skipped"], "unanswerable_queries": run.get("unanswerable", []),
           "config": recognizer.config.to_dict(),
           "recall_convention": "recall = correct accepted / queries with a true match (Schubert et al.; not VPR-Bench)",
           "methods": {}}
    out["config"]["weights_hash"] = recognizer.weights_hash
    for r in run["results"]:
        m = r.metrics
        out["methods"][r.name] = {"auc": m.auc, "recall_at_100p": m.recall_at_100p, "recall_at_1": m.recall_at_1,
                                  "recall_at_5": m.recall_at_5, "recall_at_10": m.recall_at_10,
                                  "extract_ms_per_image": r.extract_ms, "query_ms": r.query_ms,
                                  "threshold_at_100p": m.threshold_at_100p, "extract_ms_from_cache": r.extract_cached,
                                  **r.extra}
        if m.open_set is not None:
            out["methods"][r.name]["open_set"] = dataclasses.asdict(m.open_set)
    # every other method query by query against the first (the default's place in the table)
    correct = [correct_at_k(r.scores, run["ground_truth"], 1, run["has_match"]) for r in run["results"]]
    for r, c in zip(run["results"][1:], correct[1:]):
        out["methods"][r.name]["paired_recall_at_1"] = {"against": run["results"][0].name,
                                                        **dataclasses.asdict(paired_recall(c, correct[0]))}
    return out


def format_table(res: dict) -> str:
    truth = "ground truth CSV" if res["tolerance"] is None else f"tolerance {res['tolerance']}"
    # queries without a true match count in every metric below (an accepted one is a false positive)
    unmatched = next((m["open_set"]["n_unmatched"] for m in res["methods"].values() if "open_set" in m), 0)
    lines = [f"dataset {res['dataset']}  pair {res['pair']}  {truth}  queries {res['n_queries']}"
             + (f" ({unmatched} without a true match)" if unmatched else "")
             + f"  database {res['n_database']}  skipped {len(res['skipped_files'])}"
             + (f" ({len(res['unanswerable_queries'])} queries' true matches among them: misses)"
                if res.get("unanswerable_queries") else "")
             + (f"  sequence length {res['sequence_length']} ({res.get('sequence_score', 'stouffer')})"
                if res.get("sequence_length", 1) > 1 else ""),
             f"{'method':10s} {'PR-AUC':>7s} {'R@100P':>7s} {'R@1':>6s} {'R@5':>6s} {'R@10':>6s} "
             f"{'extract ms':>10s} {'query ms':>9s}"]
    for name, m in res["methods"].items():
        mark = "*" if m.get("extract_ms_from_cache") else " "
        lines.append(f"{name:10s} {m['auc']:7.3f} {m['recall_at_100p']:7.3f} {m['recall_at_1']:6.3f} "
                     f"{m['recall_at_5']:6.3f} {m['recall_at_10']:6.3f} {m['extract_ms_per_image']:9.1f}{mark} "
                     f"{m['query_ms']:9.2f}")
    if any(m.get("extract_ms_from_cache") for m in res["methods"].values()):
        lines.append("* descriptors of the database, the queries or both from the cache: their extract ms as measured "
                     "when it was filled (--no-cache to re-time)")
    lines.append("recall = correct accepted / queries with a true match (curve ends at R@1)"
                 + (f"; precision counts each of the {unmatched} queries without one that is accepted as a "
                    "false match" if unmatched > 0 else ""))
    paired = {name: m["paired_recall_at_1"] for name, m in res["methods"].items() if "paired_recall_at_1" in m}
    if paired:
        first = next(iter(paired.values()))["against"]
        lines.append(f"R@1 query by query against {first}: queries only the method gets right / only {first} does "
                     "(exact sign test p; p > 0.05: the difference may be chance)")
        lines.append("  " + ", ".join(f"{name} {c['only_this']} / {c['only_other']} (p {c['p_value']:.2g})"
                                      for name, c in paired.items()))
    v = res["methods"].get("landmarks", {}).get("verification")
    if v:
        def share(x):
            return "-" if x is None else f"{x:.0%}"
        lines.append(f"spatial verification, of the best landmark matches before it: moved {v['right_rejected']} of "
                     f"{v['right_best']} right ones off the top ({v['right_lost']} for a wrong match; "
                     f"{share(v['right_kept_share'])} of their mutual matches consistent), {v['wrong_rejected']} of "
                     f"{v['wrong_best']} wrong ones ({share(v['wrong_kept_share'])} consistent)")
    open_set = {name: m["open_set"] for name, m in res["methods"].items() if "open_set" in m}
    if open_set:
        n = next(iter(open_set.values()))["n_unmatched"]
        lines.append(f"open set: {n} queries without a true match; threshold = lowest with 100 % precision "
                     "on the matched queries (none: no threshold gives it)")
        lines.append(f"{'method':10s} {'threshold':>10s} {'unmatched accepted':>19s} {'precision':>9s} {'recall':>7s}")
        for name, o in open_set.items():
            t = "none" if o["threshold"] is None else f"{o['threshold']:.4f}"
            p = "-" if o["precision"] is None else f"{o['precision']:.3f}"   # None: nothing accepted
            lines.append(f"{name:10s} {t:>10s} {o['unmatched_accepted']:>12d} of {n:<4d} {p:>9s} "
                         f"{o['recall']:7.3f}")
    return "\n".join(lines)


def write_outputs(out_dir: Path, res: dict, run: dict, dataset, recognizer) -> None:
    from .plots import plot_matches, plot_pr_curves

    if out_dir.exists() and not out_dir.is_dir():
        raise NotADirectoryError(f"--out {out_dir}: is a file, not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    write_or_remove(out_dir / "results.json", lambda p: p.write_text(json.dumps(res, indent=2)))
    arrays = {r.name: r.scores for r in run["results"]}
    write_or_remove(out_dir / "scores.npz", lambda p: np.savez(
        p, ground_truth=run["ground_truth"], has_match=run["has_match"], query_files=np.array(run["queries"].names, dtype=np.str_),
        database_files=np.array(run["db"].names, dtype=np.str_), **arrays))
    write_or_remove(out_dir / "pr_curves.png",
                    lambda p: plot_pr_curves(run["results"], p, title=f"{res['dataset']} ({res['pair'] or ''})"))
    write_or_remove(out_dir / "matches.png", lambda p: plot_matches(run, recognizer, p))


def format_summary(results: list[dict]) -> str:
    """One table over several runs (the Gardens Point pairs): R@1 / PR-AUC / R@100P per method."""
    pairs = [r["pair"] for r in results]
    head = f"{'method':10s}" + "".join(f" {p + ' (' + GP_PAIRS.get(p, '') + ')':>34s}" for p in pairs)
    seq = results[0].get("sequence_length", 1)
    how = f", sequence length {seq} ({results[0].get('sequence_score')})" if seq > 1 else ""
    lines = [f"summary: recall@1 / PR-AUC / R@100P, {results[0]['n_queries']} queries per pair{how}", head]
    for name in results[0]["methods"]:
        cells = []
        for r in results:
            m = r["methods"][name]
            cells.append(f"{m['recall_at_1']:.3f} / {m['auc']:.3f} / {m['recall_at_100p']:.3f}")
        lines.append(f"{name:10s}" + "".join(f" {c:>34s}" for c in cells))
    return "\n".join(lines)


def run_eval_command(args) -> int:
    from landmarks.config import RecognizerConfig
    from landmarks.recognizer import PlaceRecognizer

    from .datasets import downloads_allowed, ground_truth_notes

    several = args.dataset == "gardens_point" and args.pair is None
    pairs = list(GP_PAIRS) if several else [None]
    from landmarks.cli import refuse_empty_paths

    try:
        refuse_empty_paths(args, "config", "weights", "bing_dir", "out", "cache_dir")
        methods = parse_methods(args.methods)
        if args.sequence_length < 1:
            raise ValueError(f"--sequence-length must be >= 1, got {args.sequence_length}")
        path_velocities = parse_velocity_range(args.sequence_velocity)
        _note_missing_data_root(args)   # before a download into it starts
        datasets = [build_dataset(args, pair) for pair in pairs]
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cfg = RecognizerConfig.from_flag(args.config)
    if args.weights:
        cfg.weights = args.weights
    if args.bing_dir:
        cfg.proposals.bing_dir = args.bing_dir
    if not downloads_allowed(not args.no_download):   # the BING models as well as the data
        cfg.proposals.allow_download = False
    recognizer = PlaceRecognizer(cfg)
    cache_dir = None if args.no_cache else (args.cache_dir or str(_default_cache_dir(args)))
    for flag, folder in (("--out", args.out), ("--cache-dir", cache_dir)):
        if folder and Path(folder).exists() and not Path(folder).is_dir():
            print(f"error: {flag} {folder}: is a file, not a folder", file=sys.stderr)
            return 2
    try:
        check_out_folder(args.out, datasets)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cache_dir = usable_cache_dir(cache_dir)
    results = []
    for dataset in datasets:
        for note in ground_truth_notes(dataset, args.sequence_length):
            print(f"warning: {note}", file=sys.stderr)
        try:
            run = evaluate(dataset, recognizer, methods, cache_dir, args.sequence_length, path_velocities,
                           args.sequence_score)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        res = results_json(dataset, recognizer, run)
        results.append(res)
        print(format_table(res))
        if args.out:
            out = Path(args.out) / dataset.pair.replace(":", "_to_") if several else Path(args.out)
            write_outputs(out, res, run, dataset, recognizer)
            print(f"wrote {out}/results.json, pr_curves.png, matches.png, scores.npz")
        if several:
            print()
    if several:
        print(format_summary(results))
        if args.out:
            summary = {"sequence_length": results[0].get("sequence_length", 1),
                       "sequence_score": results[0].get("sequence_score"),
                       "pairs": {r["pair"]: {"change": GP_PAIRS[r["pair"]], "tolerance": r["tolerance"],
                                             "methods": r["methods"]} for r in results}}
            write_or_remove(Path(args.out) / "summary.json", lambda p: p.write_text(json.dumps(summary, indent=2)))
            print(f"wrote {args.out}/summary.json")
    return 0


def check_out_folder(out: str | None, datasets, note_stale_summary: bool = True) -> None:
    """Make ``--out`` now, not after the describing, and refuse one among the input images (the
    pictures written there would be read as images by the next run)."""
    if not out:
        return
    out_dir = Path(out).resolve()
    for dataset in datasets:
        # the folders listed (a link loop among the images cannot be resolved, its folder can)
        for folder in {Path(p).parent.resolve() for p in [*dataset.database, *dataset.queries]}:
            if out_dir == folder or folder in out_dir.parents:
                raise ValueError(f"--out {out}: inside the image folder {folder}; write the results elsewhere")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(f"--out {out}: cannot make the folder ({exc.strerror or exc})") from None
    if note_stale_summary and len(datasets) == 1 and (out_dir / "summary.json").exists():
        print(f"note: {out}/summary.json is from an earlier run over all three pairs; this run writes "
              "results.json beside it", file=sys.stderr)


def usable_cache_dir(cache_dir: str | None) -> str | None:
    """``cache_dir`` when descriptors can be written there, else None with a warning: a cache that
    cannot be written costs the next run time, not this run its results."""
    if cache_dir is None:
        return None
    try:
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=cache_dir, prefix=".write-test-"):
            pass
    except OSError as exc:
        print(f"warning: --cache-dir {cache_dir}: cannot write there ({exc.strerror or exc}); "
              "descriptors are not cached this run", file=sys.stderr)
        return None
    remove_stale_temp_files(Path(cache_dir))
    return cache_dir


STALE_TEMP_SECONDS = 24 * 3600   # no entry takes a day to write: an older temp file is a killed run's


def remove_stale_temp_files(cache_dir: Path) -> None:
    """Temp files of killed runs (write_or_remove names them by process) would stay for ever."""
    cutoff = time.time() - STALE_TEMP_SECONDS
    for tmp in cache_dir.glob("*.tmp.npz"):
        try:
            if tmp.stat().st_mtime < cutoff:
                tmp.unlink()
        except OSError:   # another run removed or renamed it meanwhile
            pass


def _note_missing_data_root(args) -> None:
    """A data root the user named (--data-root, $LANDMARKS_DATA_ROOT) that does not exist is
    where a download would go: say so, since it is more often a typo than a wish."""
    from .datasets import ENV_DATA_ROOT

    named = args.data_root if args.data_root is not None else os.environ.get(ENV_DATA_ROOT, "").strip() or None
    if args.dataset == "gardens_point" and named and not Path(named).expanduser().exists():
        source = "--data-root" if args.data_root is not None else f"${ENV_DATA_ROOT}"
        print(f"note: data root {named} ({source}) does not exist (a typo?); the dataset would be "
              f"downloaded into it", file=sys.stderr)


def _default_cache_dir(args) -> Path:
    """The descriptor cache without --cache-dir: in the user cache, not inside the data root (a
    dataset folder may be shared or read-only). A data root that is a file is refused here, before
    any work, rather than by the first read below it."""
    from landmarks.download import user_cache_dir

    from .datasets import ENV_DATA_ROOT, data_root

    root = data_root(args.data_root)
    if root.is_file():
        raise NotADirectoryError(f"data root {root} (--data-root or {ENV_DATA_ROOT}) is a file, not a folder")
    return user_cache_dir() / "descriptor_cache"
