"""Command line: ``python -m landmarks {eval,describe,match,db,relocalise} ...``.

Errors a user can fix (bad option, config, image or database file) print one line naming the
culprit and exit with code 2; no tracebacks.
"""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path


def _add_recognizer_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="recogniser TOML (see configs/landmarks.toml)")
    p.add_argument("--weights", help="CALC weights file (default: the bundled ones)")
    p.add_argument("--bing-dir", help="folder holding the BING model files")


def _recognizer(args):
    from .config import RecognizerConfig
    from .recognizer import PlaceRecognizer

    cfg = RecognizerConfig.from_toml(args.config) if args.config else RecognizerConfig()
    if args.weights:
        cfg.weights = args.weights
    if args.bing_dir:
        cfg.proposals.bing_dir = args.bing_dir
    return PlaceRecognizer(cfg)


def _image_files(items: list[str]) -> list[Path]:
    from calc_core.data import IMAGE_SUFFIXES

    files: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            files.extend(sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES))
        else:
            files.append(p)
    return files


def cmd_describe(args) -> int:
    rec = _recognizer(args)
    d = rec.describe(args.image)
    print(json.dumps({"image": args.image, "image_size": d.image_size, "n_landmarks": d.n_landmarks,
                      "timings_ms": d.timings_ms, "boxes": d.boxes.round(1).tolist()}, indent=2))
    return 0


def cmd_match(args) -> int:
    import cv2

    from .images import load_image
    from .score import pair_score
    from .viz import draw_matches

    rec = _recognizer(args)
    a, b = load_image(args.image_a), load_image(args.image_b)
    da, db = rec.describe(a), rec.describe(b)
    cfg = rec.config.matching
    score, n = pair_score(da.landmarks, da.box_sizes, db.landmarks, db.box_sizes, cfg)
    holistic = float(da.holistic @ db.holistic)
    print(f"landmark score {score:.4f} ({n} matched pairs of {da.n_landmarks} x {db.n_landmarks} landmarks); "
          f"holistic cosine {holistic:.4f}")
    if args.out:
        pic = draw_matches(a, b, da, db, cfg, title=f"score {score:.3f}, {n} pairs, holistic {holistic:.3f}")
        try:
            written = cv2.imwrite(args.out, pic)
        except cv2.error:  # OpenCV raises for an extension it has no writer for
            written = False
        if not written:
            raise OSError(f"cannot write {args.out} (does its folder exist? use a .png or .jpg name)")
        print(f"wrote {args.out}")
    return 0


def cmd_db(args) -> int:
    from .database import PlaceDatabase

    rec = _recognizer(args)
    path = Path(args.database)
    if args.db_command == "add":
        db = PlaceDatabase.load(path, rec) if path.exists() else PlaceDatabase(rec)
        files = _image_files(args.images)
        skipped = []

        def warn(item, exc):
            skipped.append(str(item))
            print(f"warning: skipped {exc}", file=sys.stderr)

        added = 0
        for f in files:
            key = f.name if args.key == "name" else str(f)
            if key in db:
                print(f"warning: skipped {f}: key {key!r} already in the database", file=sys.stderr)
                skipped.append(str(f))
                continue
            desc = rec.describe_many([f], on_error=warn)[0]
            if desc is not None:
                db.add(key, desc)
                added += 1
        db.save(path)
        print(f"added {added} images, skipped {len(skipped)}; {len(db)} in {path}")
        for s in skipped:
            print(f"  skipped: {s}")
        return 0
    db = PlaceDatabase.load(path, rec)
    if args.db_command == "info":
        print(json.dumps({"database": str(path), "n_images": len(db), "weights_hash": rec.weights_hash,
                          "storage": db.storage, "keys_head": db.keys[:10]}, indent=2))
        return 0
    matches = db.query(args.image, k=args.k, method=args.method)
    for m in matches:
        print(f"{m.score:.4f}  {m.key}  ({m.method}, {m.n_mutual} pairs)")
    if not matches:
        print("database is empty")
    return 0


def cmd_relocalise(args) -> int:
    from .database import PlaceDatabase

    rec = _recognizer(args)
    db = PlaceDatabase.load(args.database, rec)
    m = db.relocalise(args.image, args.threshold, method=args.method)
    if m is None:
        print(f"no match at threshold {args.threshold}")
        return 1
    print(f"{m.key}  score {m.score:.4f}  ({m.method}, {m.n_mutual} pairs)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m landmarks", description="CALC landmark place recognition")
    sub = parser.add_subparsers(dest="command", required=True)

    from eval.run import add_eval_arguments
    add_eval_arguments(sub.add_parser("eval", help="evaluate on a dataset (gardens_point, gardens_point_mini, folders)"))

    p = sub.add_parser("describe", help="proposals and timings for one image")
    p.add_argument("image")
    _add_recognizer_options(p)

    p = sub.add_parser("match", help="score two images and draw their landmark matches")
    p.add_argument("image_a")
    p.add_argument("image_b")
    p.add_argument("--out", help="write the side-by-side picture (PNG/JPEG)")
    _add_recognizer_options(p)

    p = sub.add_parser("db", help="build and query a place database (.npz)")
    dbs = p.add_subparsers(dest="db_command", required=True)
    a = dbs.add_parser("add", help="add image files or folders (bad files are skipped and listed)")
    a.add_argument("database")
    a.add_argument("images", nargs="+")
    a.add_argument("--key", choices=["name", "path"], default="name", help="key each image by file name or path")
    q = dbs.add_parser("query", help="best matches of an image")
    q.add_argument("database")
    q.add_argument("image")
    q.add_argument("-k", type=int, default=5)
    q.add_argument("--method", choices=["landmarks", "holistic", "fusion"])
    i = dbs.add_parser("info", help="size and provenance of a database")
    i.add_argument("database")
    for s in (a, q, i):
        _add_recognizer_options(s)

    p = sub.add_parser("relocalise", help="high-precision mode: a match only above a threshold")
    p.add_argument("database")
    p.add_argument("image")
    p.add_argument("--threshold", type=float, required=True)
    p.add_argument("--method", choices=["landmarks", "holistic", "fusion"])
    _add_recognizer_options(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    from calc_core import InvalidImageError, WeightsError, retain_freed_memory
    from eval.run import run_eval_command

    from .config import ConfigError
    from .database import DatabaseError
    from .download import DownloadError
    from .proposals import BingModelError

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "db" and args.db_command == "query" and args.k < 1:
        parser.error(f"argument -k: must be >= 1, got {args.k}")
    retain_freed_memory()   # an application may set process-wide malloc policy (calc_core/runtime.py)
    handlers = {"eval": run_eval_command, "describe": cmd_describe, "match": cmd_match, "db": cmd_db,
                "relocalise": cmd_relocalise}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            return handlers[args.command](args)
    except (ConfigError, InvalidImageError, DatabaseError, WeightsError, BingModelError, DownloadError,
            OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
