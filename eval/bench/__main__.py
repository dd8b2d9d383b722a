"""``python -m eval.bench [--quick] [--json FILE] [--threads N] [--default-malloc] [--mini-dir DIR]
[--data-root DIR] [--train-dir DIR]``."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from calc_core import retain_freed_memory
from calc_core.files import unreadable_reason
from landmarks.download import DownloadError
from landmarks.proposals import BingModelError

from . import __doc__ as OVERVIEW
from .output import format_table, jsonable
from .params import BenchParams
from .runner import run


def path_argument_problem(flag: str, value: str | None, want: str) -> str | None:
    """Why ``value`` of ``flag`` cannot be used, or None: refused before the run (minutes of
    measuring otherwise come first). ``want`` "folder": it may be missing (then downloaded into
    or skipped) but not a file; "file": it is written, so an existing one must be a regular file
    (a FIFO would block the write until something reads it)."""
    if value is None or not Path(value).exists():
        return None
    path = Path(value)
    if want == "folder" and not path.is_dir():
        return f"{flag} {value}: is a file, not a folder" if path.is_file() else \
            f"{flag} {value}: not a folder (a FIFO or device?)"
    if want == "file" and (problem := unreadable_reason(path)):
        return f"{flag} {value}: {problem}"
    return None


def _sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(v.replace("_", "")) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma list of whole numbers: {text!r}") from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"sizes must be >= 1: {text!r}")
    return sizes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.bench", description=OVERVIEW.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, few repeats (about a minute)")
    ap.add_argument("--json", metavar="FILE", help="also write every measurement to FILE as JSON")
    ap.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's own choice)")
    ap.add_argument("--default-malloc", action="store_true",
                    help="leave glibc's malloc thresholds alone (default: retain freed memory, as the CLI does)")
    ap.add_argument("--mini-dir", metavar="DIR", help="gardens_point_mini folder (default: found as "
                    "'landmarks eval gardens_point_mini' finds it, downloaded on first use)")
    ap.add_argument("--data-root", metavar="DIR", help="data root whose gardens_point_mini/ is used or "
                    "downloaded into (default $LANDMARKS_DATA_ROOT, else the user cache)")
    ap.add_argument("--train-dir", metavar="DIR", help="training photos for the databases and recall sets "
                    "(default $LANDMARKS_TRAIN_DIR, else ../shared/data/train_images; sections without them "
                    "are skipped, each with one line)")
    ap.add_argument("--n-landmarks", metavar="N", type=int,
                    help="landmarks per image of every description (default: the default config's, "
                         f"{BenchParams.n_landmarks}; configs/realtime.toml keeps 50)")
    ap.add_argument("--shortlist-sizes", metavar="N,N,...", type=_sizes,
                    help="map sizes of the holistic shortlist section (default 10000,100000,1000000; "
                         "--quick: 10000,100000); 1,000,000 needs about 9 GB and a 20-minute HNSW build on 2 cores")
    args = ap.parse_args(argv)
    if args.n_landmarks is not None and args.n_landmarks < 1:
        ap.error(f"--n-landmarks must be >= 1, got {args.n_landmarks}")
    if args.threads is not None and args.threads < 1:
        ap.error(f"--threads must be >= 1, got {args.threads}")
    for flag, value, want in (("--data-root", args.data_root, "folder"), ("--train-dir", args.train_dir, "folder"),
                              ("--json", args.json, "file")):
        if problem := path_argument_problem(flag, value, want):
            ap.error(problem)
    if args.json and (Path(args.json).is_dir() or not Path(args.json).parent.is_dir()):   # now, not after the run
        ap.error(f"--json {args.json}: not a file in an existing folder")
    if args.threads:
        torch.set_num_threads(args.threads)
    retained = False if args.default_malloc else retain_freed_memory()
    p = BenchParams.quick() if args.quick else BenchParams.full()
    if args.shortlist_sizes:
        p.shortlist_scale_sizes = args.shortlist_sizes
    if args.n_landmarks:   # one image's encoder batch follows its landmark count
        default_batch = p.image_batch
        p.n_landmarks = args.n_landmarks
        p.encoder_batches = tuple(p.image_batch if b == default_batch else b for b in p.encoder_batches)
    try:
        res = run(p, mini_root=args.mini_dir, train_root=args.train_dir, data_root=args.data_root,
                  log=lambda s: print(s, file=sys.stderr, flush=True))
    except (FileNotFoundError, DownloadError, BingModelError, ValueError) as exc:
        # the bench needs gardens_point_mini; without training photos it skips what needs them
        print(f"error: {exc}", file=sys.stderr)
        return 2
    res["quick"] = bool(args.quick)
    res["machine"]["freed_memory_retained"] = retained
    print(format_table(res))
    if args.json:
        Path(args.json).write_text(json.dumps(jsonable(res), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
