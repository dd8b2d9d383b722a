"""``python -m eval.bench [--quick] [--json FILE] [--threads N] [--default-malloc]``."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from calc_core import retain_freed_memory
from landmarks.download import DownloadError
from landmarks.proposals import BingModelError

from . import __doc__ as OVERVIEW
from .output import format_table, jsonable
from .params import BenchParams
from .runner import run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.bench", description=OVERVIEW.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, few repeats (about a minute)")
    ap.add_argument("--json", metavar="FILE", help="also write every measurement to FILE as JSON")
    ap.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's own choice)")
    ap.add_argument("--default-malloc", action="store_true",
                    help="leave glibc's malloc thresholds alone (default: retain freed memory, as the CLI does)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    retained = False if args.default_malloc else retain_freed_memory()
    p = BenchParams.quick() if args.quick else BenchParams.full()
    try:
        res = run(p, log=lambda s: print(s, file=sys.stderr, flush=True))
    except (FileNotFoundError, DownloadError, BingModelError, ValueError) as exc:
        # the bench needs gardens_point_mini and training photos (../shared/data/train_images)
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
