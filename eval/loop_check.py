"""How often does online loop closure close, and how often falsely, on a real revisit?

``python -m eval.loop_check [--data-root DIR] [--step S] [--traversals A,B,...] [--thresholds T,...]
[--reverse] [--sequence-length L] [--cache-dir DIR] [--config FILE] [--list-false]`` builds a stream from Gardens Point:
day_left frames 0, S, 2S, ... (one traversal), then day_right over the same frames (a revisit
from the other side of the path; with ``--reverse`` in reverse order, a loop driven the other
way), or the traversals named, in that order (``day_left,day_right,night_right``: a second revisit, at
night). It runs ``LoopDetector`` over it once per method and replays the detector's decisions at
each threshold (the other options at their defaults). A closure is *true* when a revisit frame
closes on an earlier traversal within Gardens Point's 2-frame tolerance; every other closure is
false, and those within 6 frames are counted apart as near misses. Recall = revisit frames with
a true closure / revisit frames. ``--list-false`` prints each false closure under its row.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

from .encoder_check import dev_data_root

TOLERANCE = 2
NEAR = 6
# auto: its fusion frames' threshold, its landmark frames at the landmark default
SWEPT_THRESHOLDS = {"landmarks": (0.1, 0.15, 0.2, 0.25), "fusion": (3.0, 3.5, 3.75, 4.0),
                    "auto": (3.0, 3.5, 3.75, 4.0)}
# with --sequence-length > 1, paths of z-scores (landmark z-scores run higher: their rows are sparse)
SWEPT_SEQUENCE_THRESHOLDS = {"landmarks": (10.0, 12.0, 13.0, 14.0, 16.0),
                             "fusion": (8.0, 9.0, 10.0, 10.5, 11.0, 12.0, 13.0, 14.0),
                             "auto": (8.0, 9.0, 10.0, 10.5, 11.0, 12.0, 13.0, 14.0)}


def replay(history, cfg, labels) -> dict:
    """Closures the detector would report with ``cfg`` from its recorded per-frame results.

    ``labels[index]`` = (traversal, frame) of each stream position; the traversals follow one
    another, so every frame after the first traversal is a revisit."""
    from landmarks.loops import ClosureRun, is_match

    run = ClosureRun(cfg)
    true = near = 0
    first = labels[0][0] if labels else None
    revisits = {i for i, (side, _) in enumerate(labels) if side != first}
    closed = set()
    false_closures = []   # (query label, match label, score, inliers)
    for r in history:
        if not run.update(r.best_index, is_match(r, cfg)):
            continue
        (q_side, q_frame), (m_side, m_frame) = labels[r.index], labels[r.best_index]
        gap = abs(q_frame - m_frame)
        if q_side != m_side and gap <= TOLERANCE:
            true += 1
            closed.add(r.index)
        else:
            near += q_side != m_side and gap <= NEAR
            false_closures.append((labels[r.index], labels[r.best_index], r.score, r.inliers))
    false = len(false_closures)
    return {"closures": true + false, "true": true, "false": false, "near_misses": near,
            "recall": len(closed) / max(len(revisits), 1), "false_closures": false_closures}


def false_closure_lines(false_closures) -> list[str]:
    """What ``--list-false`` prints for each of ``replay``'s false closures."""
    return [f"  false: {q_side} frame {q_frame} -> {m_side} frame {m_frame} ({abs(q_frame - m_frame)} frames "
            f"apart), score {score:.2f}, {inliers} consistent matches"
            for (q_side, q_frame), (m_side, m_frame), score, inliers in false_closures]


def main(argv=None) -> int:
    from landmarks.cli import finite_floats

    p = argparse.ArgumentParser(prog="python -m eval.loop_check", description=__doc__.split("\n\n")[0])
    p.add_argument("--data-root", help="folder holding GardensPoint/ (default: $LANDMARKS_DEV_DATA, else "
                   "$LANDMARKS_DATA_ROOT, else ../shared/data)")
    p.add_argument("--step", type=int, default=1, help="every S-th frame of each traversal (default 1)")
    p.add_argument("--traversals", default="day_left,day_right",
                   help="Gardens Point traversals in stream order, comma-separated (default day_left,day_right)")
    p.add_argument("--methods", default="landmarks,fusion,auto")
    p.add_argument("--thresholds", type=finite_floats, help="comma list (default per method)")
    p.add_argument("--reverse", action="store_true",
                   help="the revisits run backwards (frames in reverse order): a loop driven the other way")
    p.add_argument("--sequence-length", type=int, default=None, metavar="L",
                   help="score candidates by their best path through the last L frames (default: LoopConfig's, "
                        "10; 1 = each frame alone)")
    p.add_argument("--cache-dir", help="descriptor cache shared with eval (default: none)")
    p.add_argument("--config", metavar="FILE", help="recogniser TOML (default: the defaults), e.g. "
                   "configs/loops.toml: thresholds are measured for the config that describes the frames")
    p.add_argument("--list-false", action="store_true", help="print each false closure (frames, score, inliers)")
    args = p.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    try:
        thresholds = args.thresholds
        if args.step < 1:
            raise ValueError(f"--step must be >= 1, got {args.step}")
        if args.sequence_length is not None and args.sequence_length < 1:
            raise ValueError(f"--sequence-length must be >= 1, got {args.sequence_length}")
        traversals = [t.strip() for t in args.traversals.split(",") if t.strip()]
        if len(traversals) < 2 or len(set(traversals)) != len(traversals):
            raise ValueError(f"--traversals: at least two different traversals, got {args.traversals!r}")
        for name in methods:
            if name not in SWEPT_THRESHOLDS and thresholds is None:
                raise ValueError(f"--methods: {name!r} needs --thresholds (swept by default: "
                                 f"{', '.join(SWEPT_THRESHOLDS)})")
            if name not in ("landmarks", "fusion", "auto", "holistic"):
                raise ValueError(f"--methods: unknown {name!r}; accepted: landmarks, fusion, auto, holistic")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    from landmarks.config import ConfigError, RecognizerConfig
    from landmarks.loops import LoopConfig, LoopDetector, default_threshold
    from landmarks.recognizer import PlaceRecognizer

    try:   # before any frame is read
        config = RecognizerConfig.from_flag(args.config)
    except (ConfigError, OSError) as exc:
        print(f"error: --config: {exc}", file=sys.stderr)
        return 2

    if args.sequence_length is None:
        args.sequence_length = LoopConfig().sequence_length

    from . import datasets
    from .methods import make_method
    from .run import describe_cached, load_images

    streams = {}   # traversal -> its image files, in frame order
    try:
        for a, b in zip(traversals[:1] * (len(traversals) - 1), traversals[1:]):
            ds = datasets.gardens_point(dev_data_root(args.data_root), pair=f"{a}:{b}", tolerance=TOLERANCE, download=False)
            streams[a], streams[b] = ds.database, ds.queries
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    recognizer = PlaceRecognizer(config)
    method = make_method("landmarks", recognizer)
    frames = range(0, len(streams[traversals[0]]), args.step)
    described = {}   # traversal -> {frame: description}, only the frames of the stream
    for side in traversals:
        used = [streams[side][i] for i in frames]
        loaded = load_images(used, [])
        descs, _, _ = describe_cached(method, recognizer, loaded.images, used, ds.name, side, args.cache_dir, {})
        described[side] = dict(zip(frames, descs))
    revisit_frames = list(reversed(frames)) if args.reverse else list(frames)
    labels = [(traversals[0], i) for i in frames] + [(side, i) for side in traversals[1:] for i in revisit_frames]
    n_revisit = len(labels) - len(frames)
    print(f"stream: Gardens Point {' then '.join(traversals)}, every {args.step} frame(s): {len(labels)} frames, "
          f"{n_revisit} revisit frames; true closure = within {TOLERANCE} frames of a revisited one"
          + (f"; sequences of {args.sequence_length} frames" if args.sequence_length > 1 else "")
          + ("; revisits in reverse" if args.reverse else ""))
    print(f"{'method':10s} {'threshold':>9s} {'closures':>8s} {'true':>5s} {'false':>5s} "
          f"{'(near)':>6s} {'recall':>6s}")
    for name in methods:
        base = LoopConfig(method=name, threshold=thresholds[0] if thresholds else None,
                          sequence_length=args.sequence_length)
        # every frame's best candidate recorded, whatever its score: the thresholds are replayed below
        accept_all = -sys.float_info.max
        det = LoopDetector(recognizer, replace(base, threshold=accept_all, min_inliers=0, consecutive=1))
        start = time.perf_counter()
        for k, (side, i) in enumerate(labels):
            det.step(described[side][i], f"{side}/{i}")
        rate = len(labels) / (time.perf_counter() - start)
        base = replace(base, landmark_threshold=det.config.landmark_threshold)   # auto: as the detector's
        sequences = args.sequence_length > 1
        for t in thresholds or (SWEPT_SEQUENCE_THRESHOLDS if sequences else SWEPT_THRESHOLDS)[name]:
            r = replay(det.history, replace(base, threshold=t), labels)
            mark = " (default)" if t == default_threshold(name, sequence_length=args.sequence_length,
                                                          n_landmarks=config.proposals.n_landmarks,
                                                          match_baseline=config.matching.match_baseline) else ""
            print(f"{name:10s} {t:9.3f} {r['closures']:8d} {r['true']:5d} {r['false']:5d} "
                  f"{r['near_misses']:6d} {r['recall']:6.3f}{mark}")
            for line in false_closure_lines(r["false_closures"]) if args.list_false else ():
                print(line)
        print(f"{name:10s} matching alone: {rate:.1f} frames/s (describing excluded)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
