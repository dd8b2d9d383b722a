"""python -m calc_core {train,evaluate,whiten,power,export-onnx} ...

The command line is the application on top of the layers: it may use eval (the real-set checks
of training and ``evaluate``'s report); the calc_core library modules never import eval.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import finite_number, whole_number_at_least


def _require_photo_folder(data_dir: str, config: str) -> None:
    """Training photos are needed: say in one line which option points elsewhere."""
    from eval.encoder_report import DATA_DIR_HINT

    if not Path(data_dir).is_dir():
        raise FileNotFoundError(f"training photos not found: no folder {data_dir} ({DATA_DIR_HINT.format(config=config)})")


def _os_error_line(exc: OSError) -> str:
    """An OSError as one line naming its path ("[Errno 13] ..." names it only in quotes, if at all)."""
    if exc.filename is not None and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    return str(exc)


def _train_config(args):
    """The config file with the command line's overrides, checked again as a file's is: an
    override is refused as the value in the file would be (``--max-minutes 0`` included)."""
    from dataclasses import replace

    from .config import check
    from .train import load_config

    cfg = load_config(args.config)
    flags = []
    if args.out_dir is not None:
        cfg, flags = replace(cfg, out_dir=args.out_dir), flags + [f"--out-dir {args.out_dir!r}"]
    if args.max_minutes is not None:
        cfg, flags = replace(cfg, max_minutes=args.max_minutes), flags + [f"--max-minutes {args.max_minutes}"]
    if flags:
        check(cfg, f"{args.config} with {' '.join(flags)}")
    return cfg


def main(argv: list[str] | None = None) -> int:
    from .config import ConfigError
    from .encoder import WeightsError
    from .train import TrainingDiverged

    parser = argparse.ArgumentParser(prog="python -m calc_core", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train the CALC autoencoder (unsupervised)")
    t.add_argument("--config", default="configs/calc_train.toml",
                   help="training TOML: photos (data_dir), steps, output folder (default configs/calc_train.toml)")
    t.add_argument("--resume", action="store_true", help="continue from out_dir/checkpoint.pt")
    t.add_argument("--out-dir", help="override the config's out_dir")
    t.add_argument("--max-minutes", type=float, help="override the wall-time budget")
    e = sub.add_parser("evaluate", help="compare encoders and baselines on real condition change "
                                         "(Gardens Point, nordland_sw20, mini) and the synthetic check")
    e.add_argument("weights", nargs="*", help="weights files to evaluate (default: the bundled ones)")
    e.add_argument("--config", help="for data_dir and the held-out split (default: configs/calc_train.toml "
                                     "where the current folder has it, else the defaults)")
    e.add_argument("--data-root", help="folder holding GardensPoint/, nordland_sw20/, gardens_point_mini/ "
                                       "(default: $LANDMARKS_DEV_DATA, else $LANDMARKS_DATA_ROOT, else "
                                       "../shared/data); a set not there is "
                                       "left out, except gardens_point_mini: taken from the data cache, "
                                       "downloaded there on first use")
    e.add_argument("--no-download", action="store_true",
                   help="never download gardens_point_mini (also $LANDMARKS_NO_DOWNLOAD=1)")
    e.add_argument("--markdown", action="store_true", help="print a Markdown table for the model card")
    e.add_argument("--json", help="also write every figure to this JSON file")
    w = sub.add_parser("whiten", help="learn the holistic whitening of a weights file on training photos")
    w.add_argument("weights", help="CALC weights file to whiten")
    w.add_argument("--out", required=True, help="where to write the weights with the whitening")
    w.add_argument("--config", default="configs/calc_train.toml", help="for data_dir and the held-out split")
    w.add_argument("--photos", type=whole_number_at_least(2), default=2000,   # a covariance needs two
                   help="training photos to fit on (default 2000)")
    # nan would write a whitening that cannot be loaded, inf an all-zero one
    w.add_argument("--eps", type=finite_number(above=0), default=0.01, help="eigenvalue regulariser, x mean eigenvalue")
    pw = sub.add_parser("power", help="set the holistic power normalisation of a weights file")
    pw.add_argument("weights", help="CALC weights file (without a whitening)")
    pw.add_argument("--power", type=float, required=True, help="exponent in (0, 1]; 1 = off (the shipped file: 0.5)")
    pw.add_argument("--out", required=True, help="where to write the weights with that power")
    ox = sub.add_parser("export-onnx", help="export the encoder to ONNX, with its preprocessing spec (OUT.json)")
    ox.add_argument("out", help="the .onnx file to write; the spec goes beside it as .json")
    ox.add_argument("--weights", help="CALC weights file without a whitening (default: the bundled crop weights; "
                    "calc_core/weights/calc_holistic.pt is the bundled whole-image one)")
    args = parser.parse_args(argv)
    from .runtime import retain_freed_memory

    retain_freed_memory()   # process-wide malloc policy for this application (see runtime.py)
    try:
        if args.command == "train":
            from .train import train
            cfg = _train_config(args)
            _require_photo_folder(cfg.data_dir, args.config)
            real_check = None
            if cfg.real_data_root:
                from eval.encoder_check import real_set_check
                real_check = real_set_check(cfg.real_data_root, report=lambda m: print(m, flush=True))
            # a progress bar on a terminal only, as every loop over images (calc_core.progress)
            train(cfg, resume=args.resume, progress=sys.stderr.isatty(), real_check=real_check)
        elif args.command == "whiten":
            from .train import load_config
            from .whitening import whiten_weights
            cfg = load_config(args.config)
            _require_photo_folder(cfg.data_dir, args.config)
            whiten_weights(args.weights, args.out, cfg.data_dir, cfg.held_out_fraction, args.photos, args.eps,
                           cfg.max_side, data_subsets=cfg.data_subsets)
            print(f"wrote {args.out}: {args.weights} with a holistic whitening fitted on up to "
                  f"{args.photos} training photos of {cfg.data_dir}")
        elif args.command == "export-onnx":
            from .onnx_export import OPSET, export_onnx
            model, spec = export_onnx(args.out, args.weights)
            print(f"wrote {model} (ONNX opset {OPSET}: float32 N x 1 x 120 x 160 in [0, 1] -> N x 1064, "
                  f"L2-normalised) and {spec} (preprocessing and post-processing)")
        elif args.command == "power":
            from .encoder import with_holistic_power
            enc = with_holistic_power(args.weights, args.out, args.power)
            print(f"wrote {args.out} ({enc.weights_hash}): {args.weights} with holistic power {enc.holistic_power}")
        else:
            from eval.encoder_report import run_evaluate
            run_evaluate(args)
    except (ConfigError, WeightsError, ValueError, TrainingDiverged) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:   # a missing input, an output folder that is a file or not writable, ...
        print(f"error: {_os_error_line(exc)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
