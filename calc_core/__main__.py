"""python -m calc_core {train,evaluate} ..."""
from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    from .config import ConfigError

    parser = argparse.ArgumentParser(prog="python -m calc_core", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train the CALC autoencoder (unsupervised)")
    t.add_argument("--config", default="configs/calc_train.toml")
    t.add_argument("--resume", action="store_true", help="continue from out_dir/checkpoint.pt")
    t.add_argument("--out-dir", help="override the config's out_dir")
    t.add_argument("--max-minutes", type=float, help="override the wall-time budget")
    e = sub.add_parser("evaluate", help="compare encoders on the synthetic check and gardens_point_mini")
    e.add_argument("weights", nargs="*", help="weights files to evaluate (default: the bundled ones)")
    e.add_argument("--config", default="configs/calc_train.toml", help="for data_dir and the held-out split")
    e.add_argument("--mini-dir", help="gardens_point_mini folder (default: LANDMARKS_GP_MINI or ../shared/...)")
    e.add_argument("--markdown", action="store_true", help="print a Markdown table for the model card")
    args = parser.parse_args(argv)
    from .runtime import retain_freed_memory

    retain_freed_memory()   # process-wide malloc policy for this application (see runtime.py)
    try:
        if args.command == "train":
            from dataclasses import replace
            from .train import load_config, train
            cfg = load_config(args.config)
            if args.out_dir:
                cfg = replace(cfg, out_dir=args.out_dir)
            if args.max_minutes:
                cfg = replace(cfg, max_minutes=args.max_minutes)
            train(cfg, resume=args.resume, progress=sys.stderr.isatty() or True)
        else:
            from .evaluate import run_evaluate
            run_evaluate(args)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
