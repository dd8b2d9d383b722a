"""``python -m eval.ablate ABLATION.toml --dataset NAME --out DIR``: one evaluation per grid point.

An ablation file names recogniser options to vary; every combination of their values (a grid
point) is evaluated with :func:`eval.run.evaluate` on one dataset, and the results are written as

* ``DIR/<name>.csv``  — one row per grid point x method: ``point``, the varied option values,
  ``method``, ``auc``, ``recall_at_100p``, ``recall_at_1``, ``recall_at_5``, ``recall_at_10``,
  ``extract_ms_per_image``, ``query_ms``, then ``holistic_fallback_rate`` (landmarks/fusion only)
  and ``reused`` (see below); when some queries have no true match (``--unmatched-queries``, or
  empty database cells of a ground-truth CSV), also ``unmatched_accepted``,
  ``open_set_precision`` and ``open_set_recall`` (metrics.open_set_metrics);
* ``DIR/<name>.png``  — PR-AUC and recall@1 against the varied option, one line per method (a
  grouped bar chart when the first varied option is not numeric);
* ``DIR/<name>.json`` — the same numbers plus the full configuration of every point, the dataset
  and the weights hash, for reproducing a row;

and the table is printed. Interrupted (Ctrl-C), the command writes the points that finished and
exits with status 130.

Ablation file format (TOML)::

    name = "n_landmarks"                      # optional; default the file's stem. Names the outputs.
    description = "Landmarks per image"       # optional; plot title
    methods = ["landmarks"]                   # optional (default ["landmarks"]); eval method names:
                                              # landmarks, holistic, hog, pixels, bow, fusion
    [base]                                    # optional: RecognizerConfig options set at every point
    matching.shortlist = 0                    #   (dotted keys or nested tables, as in a config file)

    [grid]                                    # optional: dotted option -> list of values
    "proposals.n_landmarks" = [10, 25, 50]    #   quoted or bare dotted keys both work

Several ``[grid]`` keys give their cartesian product, the first key varying slowest (row-major,
like nested loops in file order). No ``[grid]`` (or an empty one) is a single point. Any leaf of
:class:`landmarks.config.RecognizerConfig` may be set, ``weights`` included, except
``matching.method`` (the ``methods`` list chooses that). An option may be in ``[base]`` or in
``[grid]``, not both. ``--weights`` sets the weights of every point unless the grid varies them.

Everything is checked before anything runs: unknown top-level keys, unknown or misspelled
options, values of the wrong type or range, empty or duplicated value lists. The error names the
file and the option, and the command exits with status 2 without a traceback.

Reuse. All points share one descriptor cache (``--cache-dir``, default
``descriptor_cache`` in the user cache, like ``python -m landmarks eval``; with ``--no-cache`` a
temporary folder for this run only), whose key covers the proposals and crops options and the
weights, so points differing only in matching options describe the images once. Beyond that, a
method whose result cannot depend on the varied options (``holistic`` and the baselines under a
matching-option grid; ``landmarks`` when only ``matching.fusion_weight`` or ``fusion_rule``
changes) is evaluated once and its row repeated, marked ``reused = true`` (timings are those of
the first evaluation).
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import itertools
import json
import math
import re
import sys
import tempfile
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calc_core.config import ConfigError, read_toml, resolve_path_option
from landmarks.config import RecognizerConfig

from .methods import ALL_METHODS, OPTIONAL_METHODS
from .metrics import PairedRecall, correct_at_k, paired_recall
from .run import DATASET_HELP, DATASETS, add_dataset_options, build_dataset, evaluate

TOP_LEVEL_KEYS = ("name", "description", "methods", "base", "grid")
METRICS = ("auc", "recall_at_100p", "recall_at_1", "recall_at_5", "recall_at_10")
TIMINGS = ("extract_ms_per_image", "query_ms")
FORBIDDEN_KEYS = {"matching.method": "the eval method is chosen by the 'methods' list, not by matching.method"}
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


# -- the ablation file ----------------------------------------------------------------------------
@dataclass
class Ablation:
    name: str
    description: str
    methods: list[str]
    base: dict[str, Any]           # dotted option -> value
    grid: dict[str, list[Any]]     # dotted option -> values, file order
    source: str = "ablation"

    @property
    def params(self) -> list[str]:
        return list(self.grid)

    def points(self) -> list[dict[str, Any]]:
        """Every grid point as {dotted option: value}; the first option varies slowest."""
        return expand_grid(self.grid)

    def config_dict(self, point: dict[str, Any], weights: str | None = None) -> dict:
        """Nested RecognizerConfig dict of one point: base, then --weights, then the point."""
        flat = dict(self.base)
        if weights is not None and "weights" not in self.grid:
            flat["weights"] = weights
        flat.update(point)
        return nest(flat)

    def config(self, point: dict[str, Any], weights: str | None = None, bing_dir: str | None = None,
               index: int | None = None, allow_download: bool = True) -> RecognizerConfig:
        """The validated RecognizerConfig of one point; ``bing_dir`` fills proposals.bing_dir
        unless the file sets it; ``allow_download`` False (--no-download, $LANDMARKS_NO_DOWNLOAD)
        forbids the BING fetch whatever the file says."""
        flat = self.config_dict(point, weights)
        if bing_dir is not None and "proposals.bing_dir" not in self.base and "proposals.bing_dir" not in self.grid:
            flat.setdefault("proposals", {})["bing_dir"] = bing_dir
        if not allow_download:
            flat.setdefault("proposals", {})["allow_download"] = False
        where = f"{self.source} [grid] point" + (f" {index}" if index is not None else "")
        return RecognizerConfig.from_dict(flat, source=f"{where} ({point_label(point) or 'base only'})")

    def configs(self, weights: str | None = None, bing_dir: str | None = None,
                allow_download: bool = True) -> list[RecognizerConfig]:
        return [self.config(p, weights, bing_dir, i, allow_download) for i, p in enumerate(self.points())]


MAX_GRID_POINTS = 1000   # each point evaluates the whole dataset; the largest shipped grid has 7


def expand_grid(grid: dict[str, list[Any]]) -> list[dict[str, Any]]:
    keys = list(grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]


def flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    """{"a": {"b": 1}, "c.d": 2} -> {"a.b": 1, "c.d": 2}."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def nest(flat: dict[str, Any]) -> dict:
    out: dict = {}
    for key, value in flat.items():
        *parents, leaf = key.split(".")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def _resolve_option(key: str) -> tuple[type, str]:
    """The dataclass that owns dotted option ``key``, and the leaf's name; a ValueError saying
    what is accepted when ``key`` is not a leaf option of RecognizerConfig."""
    cls: type = RecognizerConfig
    parts = key.split(".")
    for depth, part in enumerate(parts):
        fields = {f.name for f in dataclasses.fields(cls)}
        hints = typing.get_type_hints(cls)
        owner = ".".join(parts[:depth]) or "the recogniser config"
        if part not in fields:
            raise ValueError(f"'{key}' is not a recogniser option ({owner} accepts: {', '.join(sorted(fields))})")
        ann = hints[part]
        last = depth == len(parts) - 1
        if dataclasses.is_dataclass(ann):
            if last:
                sub = sorted(f.name for f in dataclasses.fields(ann))
                raise ValueError(f"'{key}' is a section, not an option; name one of its options "
                                 f"({', '.join(f'{key}.{s}' for s in sub)})")
            cls = ann
        elif not last:
            raise ValueError(f"'{key}' is not a recogniser option ('{'.'.join(parts[:depth + 1])}' is an option, "
                             f"not a section)")
        else:
            return cls, part
    raise AssertionError("unreachable")


def _check_value(key: str, value: Any, where: str) -> None:
    """Type- and range-check one option value alone (the rest at their defaults)."""
    cls, leaf = _resolve_option(key)
    from calc_core.config import from_dict

    from_dict(cls, {leaf: value}, source=f"{where} '{key}'")


def parse_ablation(data: dict, source: str = "ablation", default_name: str = "ablation",
                   folder: str | Path | None = None) -> Ablation:
    """Validate a parsed ablation TOML document; every problem is a ConfigError naming ``source``.
    ``folder``: the file's folder, which relative path options resolve against, as in any config."""
    def fail(msg: str):
        raise ConfigError(f"{source}: {msg}")

    unknown = sorted(set(data) - set(TOP_LEVEL_KEYS))
    if unknown:
        fail(f"unknown key(s) {', '.join(unknown)}; accepted: {', '.join(TOP_LEVEL_KEYS)}")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not _NAME_RE.match(name):
        fail(f"'name' = {name!r} must be a string usable as a file name (letters, digits, _ . -)")
    description = data.get("description", "")
    if not isinstance(description, str):
        fail(f"'description' = {description!r} must be a string")

    methods = data.get("methods", ["landmarks"])
    accepted = ALL_METHODS + OPTIONAL_METHODS
    if not isinstance(methods, list) or not methods or not all(isinstance(m, str) for m in methods):
        fail(f"'methods' = {methods!r} must be a non-empty list of method names ({', '.join(accepted)})")
    bad = [m for m in methods if m not in accepted]
    if bad:
        fail(f"'methods': unknown {', '.join(repr(m) for m in bad)}; accepted: {', '.join(accepted)}")
    if len(set(methods)) != len(methods):
        fail(f"'methods' lists a method twice: {methods!r}")

    tables = {}
    for section in ("base", "grid"):
        t = data.get(section, {})
        if not isinstance(t, dict):
            fail(f"'{section}' must be a table ([{section}]), got {type(t).__name__}")
        tables[section] = flatten(t)
    base, grid = tables["base"], tables["grid"]

    for section, flat in (("base", base), ("grid", grid)):
        for key in flat:
            if key in FORBIDDEN_KEYS:
                fail(f"[{section}] '{key}' cannot be set here: {FORBIDDEN_KEYS[key]}")
            try:
                _resolve_option(key)
            except ValueError as exc:
                fail(f"[{section}] {exc}")
    both = sorted(set(base) & set(grid))
    if both:
        fail(f"option(s) {', '.join(both)} in both [base] and [grid]; keep each in one")

    for key, value in base.items():
        _check_value(key, value, f"{source} [base]")
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            fail(f"[grid] '{key}' = {values!r} must be a non-empty list of values")
        reprs = [json.dumps(float(v)) if _is_number(v) else json.dumps(v) if not isinstance(v, (list, dict))
                 else repr(v) for v in values]   # 1 and 1.0 are one value
        if len(set(reprs)) != len(reprs):
            fail(f"[grid] '{key}' lists a value twice: {values!r}")
        for v in values:
            _check_value(key, v, f"{source} [grid]")

    def resolved(key: str, value: Any) -> Any:
        return resolve_path_option(*_resolve_option(key), value, folder)

    n_points = math.prod(len(values) for values in grid.values())
    if n_points > MAX_GRID_POINTS:   # each point is a full evaluation: refused before any is built
        fail(f"[grid] has {n_points:,} points (the product of its list lengths); at most {MAX_GRID_POINTS:,} "
             f"are run in one ablation")
    base = {k: resolved(k, v) for k, v in base.items()}
    grid = {k: [resolved(k, v) for v in values] for k, values in grid.items()}
    ab = Ablation(name=name, description=description, methods=list(methods), base=base, grid=grid, source=source)
    for i, point in enumerate(ab.points()):  # cross-option validation of every combination
        ab.config(point, index=i)
    return ab


def load_ablation(path: str | Path) -> Ablation:
    path = Path(path)
    data = read_toml(path, "ablation")
    return parse_ablation(data, source=str(path), default_name=path.stem, folder=path.parent)


# -- running ---------------------------------------------------------------------------------------
@dataclass
class Row:
    point: int
    params: dict[str, Any]
    method: str
    metrics: dict[str, float]          # METRICS + TIMINGS
    holistic_fallback_rate: float | None = None
    reused: bool = False
    config: dict = field(default_factory=dict)
    open_set: dict | None = None         # metrics.OpenSetMetrics as a dict, when some queries have no match
    correct_at_1: tuple[bool, ...] = ()  # per query with a true match: whether the best match is right


def _result_key(method: str, cfg: RecognizerConfig, weights_hash: str) -> str:
    """What a method's result can depend on; equal keys mean an identical result."""
    d = cfg.to_dict()
    relevant: dict[str, Any] = {"weights": weights_hash, "precision": d["precision"]}
    if method in ("landmarks", "fusion"):
        matching = {k: v for k, v in d["matching"].items() if k != "method"}
        if method == "landmarks":
            matching.pop("fusion_weight")
            matching.pop("fusion_rule")
        relevant.update(proposals=d["proposals"], crops=d["crops"], matching=matching,
                        verification=d["verification"])
    return method + ":" + json.dumps(relevant, sort_keys=True)


def run_ablation(ablation: Ablation, dataset, *, weights: str | None = None, bing_dir: str | None = None,
                 cache_dir: str, log=None, allow_download: bool = True) -> tuple[list[Row], dict]:
    """Evaluate every grid point; returns the rows (point-major, methods in file order) and run info."""
    from calc_core import CalcEncoder

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    points = ablation.points()
    configs = ablation.configs(weights, bing_dir, allow_download)

    encoders: dict[tuple, CalcEncoder] = {}
    done: dict[str, Row] = {}
    rows: list[Row] = []
    info: dict[str, Any] = {"weights_hash": set()}
    try:
        for i, (point, cfg) in enumerate(zip(points, configs)):
            _run_point(i, len(points), point, cfg, ablation, dataset, cache_dir, encoders, done, rows, info, log)
    except KeyboardInterrupt:   # the finished points are still written
        del rows[len(rows) - len(rows) % len(ablation.methods):]
        info["interrupted"] = f"after {len(rows) // len(ablation.methods)} of {len(points)} points"
        log(f"interrupted {info['interrupted']}")
    info["weights_hash"] = sorted(info["weights_hash"])
    return rows, info


def _run_point(i: int, n_points: int, point: dict, cfg: RecognizerConfig, ablation: Ablation, dataset,
               cache_dir: str, encoders: dict, done: dict, rows: list, info: dict, log) -> None:
    """Evaluate grid point i of n_points, appending one row per method (reused where nothing it
    depends on changed)."""
    from landmarks.recognizer import PlaceRecognizer

    t0 = time.perf_counter()
    ekey = (cfg.weights, cfg.holistic_weights, cfg.precision)
    if ekey not in encoders:   # both encoders loaded once per (weights, holistic weights, precision)
        loaded = PlaceRecognizer(cfg)
        encoders[ekey] = (loaded.encoder, loaded.holistic_encoder)
    recognizer = PlaceRecognizer(cfg, *encoders[ekey])
    info["weights_hash"].add(recognizer.weights_hash)
    keys = {m: _result_key(m, cfg, recognizer.weights_hash) for m in ablation.methods}
    todo = [m for m in ablation.methods if keys[m] not in done]
    fresh: dict[str, Row] = {}
    if todo:
        run = evaluate(dataset, recognizer, todo, cache_dir)
        info.setdefault("n_queries", len(run["queries"].images))
        info.setdefault("n_database", len(run["db"].images))
        info.setdefault("skipped_files", run["skipped"])
        for r in run["results"]:
            m = r.metrics
            fresh[r.name] = Row(i, point, r.name,
                                {"auc": m.auc, "recall_at_100p": m.recall_at_100p, "recall_at_1": m.recall_at_1,
                                 "recall_at_5": m.recall_at_5, "recall_at_10": m.recall_at_10,
                                 "extract_ms_per_image": r.extract_ms, "query_ms": r.query_ms},
                                r.extra.get("holistic_fallback_rate"), False, cfg.to_dict(),
                                dataclasses.asdict(m.open_set) if m.open_set else None,
                                tuple(correct_at_k(r.scores, run["ground_truth"], 1, run["has_match"]).tolist()))
            done[keys[r.name]] = fresh[r.name]
    for m in ablation.methods:
        if m in fresh:
            rows.append(fresh[m])
        else:
            prev = done[keys[m]]
            rows.append(dataclasses.replace(prev, point=i, params=point, reused=True, config=cfg.to_dict()))
    summary = ", ".join(f"{r.method}{'*' if r.reused else ''} AUC {r.metrics['auc']:.3f}"
                        for r in rows[-len(ablation.methods):])
    log(f"[{i + 1}/{n_points}] {point_label(point) or 'base'}: {summary}  "
        f"({time.perf_counter() - t0:.1f} s)")


# -- output ----------------------------------------------------------------------------------------
def format_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "none"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def point_label(point: dict[str, Any], sep: str = ", ") -> str:
    short = _short_names(list(point))
    return sep.join(f"{short[k]}={format_value(v)}" for k, v in point.items())


def _short_names(keys: list[str]) -> dict[str, str]:
    leaves = [k.rsplit(".", 1)[-1] for k in keys]
    return {k: (leaf if leaves.count(leaf) == 1 else k) for k, leaf in zip(keys, leaves)}


OPEN_SET_COLUMNS = ("unmatched_accepted", "open_set_precision", "open_set_recall")


def csv_columns(ablation: Ablation, open_set: bool = False) -> list[str]:
    return ["point", *ablation.params, "method", *METRICS, *TIMINGS, "holistic_fallback_rate", "reused",
            *(OPEN_SET_COLUMNS if open_set else ())]


def _open_set_cells(o: dict | None) -> list[str]:
    if o is None:
        return ["", "", ""]
    return [str(o["unmatched_accepted"]), "" if o["precision"] is None else f"{o['precision']:.6g}",
            f"{o['recall']:.6g}"]


def write_csv(path: Path, ablation: Ablation, rows: list[Row]) -> None:
    open_set = any(r.open_set for r in rows)   # queries without a true match: the relocaliser's counts too
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(csv_columns(ablation, open_set))
        for r in rows:
            w.writerow([r.point, *(format_value(r.params[k]) for k in ablation.params), r.method,
                        *(f"{r.metrics[k]:.6g}" for k in METRICS), *(f"{r.metrics[k]:.4g}" for k in TIMINGS),
                        "" if r.holistic_fallback_rate is None else f"{r.holistic_fallback_rate:.4g}",
                        format_value(r.reused), *(_open_set_cells(r.open_set) if open_set else ())])


def write_json(path: Path, ablation: Ablation, rows: list[Row], dataset, info: dict, args_info: dict) -> None:
    paired = paired_against_first(rows)
    out = {"ablation": ablation.name, "description": ablation.description, "source": ablation.source,
           "methods": ablation.methods, "base": ablation.base, "grid": ablation.grid,
           "dataset": dataset.name, "pair": dataset.pair, "tolerance": dataset.tolerance, **info, **args_info,
           "recall_convention": "recall = correct accepted / queries with a true match (Schubert et al.; not VPR-Bench)",
           "rows": [{"point": r.point, "params": r.params, "method": r.method, **r.metrics,
                     "holistic_fallback_rate": r.holistic_fallback_rate, "reused": r.reused,
                     **({"open_set": r.open_set} if r.open_set else {}),
                     **({"paired_recall_at_1_vs_first_point": dataclasses.asdict(paired[i])}
                        if i in paired else {}),
                     "config": r.config}
                    for i, r in enumerate(rows)]}
    path.write_text(json.dumps(out, indent=2))


def format_table(ablation: Ablation, rows: list[Row]) -> str:
    short = _short_names(ablation.params)
    heads = [short[k] for k in ablation.params]
    cells = [[format_value(r.params[k]) for k in ablation.params] for r in rows]
    widths = [max([len(h)] + [len(c[j]) for c in cells]) for j, h in enumerate(heads)]
    mw = max([6] + [len(r.method) + 1 for r in rows])
    head = " ".join(h.ljust(w) for h, w in zip(heads, widths))
    lines = [(head + " " if head else "") +
             f"{'method':{mw}s} {'PR-AUC':>7s} {'R@100P':>7s} {'R@1':>6s} {'R@5':>6s} {'R@10':>6s} "
             f"{'extract ms':>10s} {'query ms':>9s}"]
    for r, c in zip(rows, cells):
        params = " ".join(v.ljust(w) for v, w in zip(c, widths))
        m = r.metrics
        method = r.method + ("*" if r.reused else "")
        lines.append((params + " " if params else "") +
                     f"{method:{mw}s} {m['auc']:7.3f} {m['recall_at_100p']:7.3f} {m['recall_at_1']:6.3f} "
                     f"{m['recall_at_5']:6.3f} {m['recall_at_10']:6.3f} {m['extract_ms_per_image']:10.1f} "
                     f"{m['query_ms']:9.2f}")
    if any(r.reused for r in rows):
        lines.append("* result reused: this method cannot depend on what changed since its first evaluation")
    lines.append("recall = correct accepted / queries with a true match (curve ends at R@1)")
    lines.extend(paired_lines(rows, cells, widths, head, mw))
    open_set = [(r, c) for r, c in zip(rows, cells) if r.open_set]
    if open_set:
        n = open_set[0][0].open_set["n_unmatched"]
        lines.append(f"open set: {n} queries without a true match; threshold = lowest with 100 % precision "
                     "on the matched queries")
        lines.append((head + " " if head else "") + f"{'method':{mw}s} {'unmatched accepted':>19s} "
                     f"{'precision':>9s} {'recall':>7s}")
        for r, c in open_set:
            params = " ".join(v.ljust(w) for v, w in zip(c, widths))
            o = r.open_set
            precision = "-" if o["precision"] is None else f"{o['precision']:.3f}"   # None: nothing accepted
            lines.append((params + " " if params else "") + f"{r.method + ('*' if r.reused else ''):{mw}s} "
                         f"{o['unmatched_accepted']:>12d} of {n:<4d} {precision:>9s} {o['recall']:7.3f}")
    return "\n".join(lines)


def paired_against_first(rows: list[Row]) -> dict[int, PairedRecall]:
    """{index in rows: R@1 query by query against the first point's row of its method}, for the rows
    after the first point."""
    first = {r.method: r for r in rows if r.point == rows[0].point} if rows else {}
    return {i: paired_recall(r.correct_at_1, first[r.method].correct_at_1) for i, r in enumerate(rows)
            if r.point != rows[0].point and r.method in first and r.correct_at_1 and first[r.method].correct_at_1}


def paired_lines(rows: list[Row], cells: list[list[str]], widths: list[int], head: str, mw: int) -> list[str]:
    """The table's paired-comparison block: how far each point's R@1 difference from the first is chance."""
    paired = paired_against_first(rows)
    if not paired:
        return []
    lines = [f"R@1 query by query against the first point ({point_label(rows[0].params) or 'base'}) of the same "
             "method: queries only this point gets right / only the first does (exact sign test p; p > 0.05: the "
             "difference may be chance)",
             (head + " " if head else "") + f"{'method':{mw}s} {'only here':>9s} {'only first':>10s} {'p':>7s}"]
    for i, c in paired.items():
        params = " ".join(v.ljust(w) for v, w in zip(cells[i], widths))
        lines.append((params + " " if params else "") + f"{rows[i].method + ('*' if rows[i].reused else ''):{mw}s} "
                     f"{c.only_this:>9d} {c.only_other:>10d} {c.p_value:>7.2g}")
    return lines


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def plot_ablation(path: Path, ablation: Ablation, rows: list[Row], title: str = "") -> None:
    """Two panels (PR-AUC, recall@1). Numeric first option: lines over it, one per method (and per
    combination of the other options); otherwise grouped bars, one group per grid point."""
    from .plots import _pyplot

    plt = _pyplot()
    params = ablation.params
    numeric = bool(params) and len(ablation.grid[params[0]]) > 1 and all(_is_number(v) for v in ablation.grid[params[0]])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), dpi=120)
    n_points = len(ablation.points())
    for ax, metric, label in zip(axes, ("auc", "recall_at_1"), ("PR-AUC", "recall@1")):
        if numeric:
            x_key, others = params[0], params[1:]
            series: dict[tuple, list[Row]] = {}
            for r in rows:
                series.setdefault((r.method, tuple(format_value(r.params[k]) for k in others)), []).append(r)
            for (method, other), rs in series.items():
                rs = sorted(rs, key=lambda r: r.params[x_key])
                name = method + (f" ({point_label({k: r for k, r in zip(others, other)})})" if others else "")
                style = ("-", "--", ":", "-.")[len(ax.lines) % 4]  # identical series stay visible
                ax.plot([r.params[x_key] for r in rs], [r.metrics[metric] for r in rs], marker="o",
                        linestyle=style, label=name)
            values = sorted(ablation.grid[x_key])
            if values[0] > 0 and values[-1] / values[0] >= 10:
                ax.set_xscale("log")
            ax.set_xticks(values)
            ax.set_xticklabels([format_value(v) for v in values])
            ax.minorticks_off()
            ax.set_xlabel(x_key)
        else:
            n_m = len(ablation.methods)
            width = 0.8 / n_m
            for j, method in enumerate(ablation.methods):
                rs = sorted((r for r in rows if r.method == method), key=lambda r: r.point)
                xs = [r.point + (j - (n_m - 1) / 2) * width for r in rs]
                ys = [r.metrics[metric] for r in rs]
                bars = ax.bar(xs, ys, width=width * 0.95, label=method)
                ax.bar_label(bars, labels=[f"{y:.2f}" for y in ys], fontsize=6, padding=1)
            labels = ["\n".join(format_value(v) for v in p.values()) or "base" for p in ablation.points()]
            ax.set_xticks(range(n_points))
            ax.set_xticklabels(labels, fontsize=8, rotation=0 if n_points <= 8 else 45)
            ax.set_xlabel(" / ".join(params))
        ax.set_ylabel(label)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3, axis="y" if not numeric else "both")
        ax.set_title(label)
    handles, labels = axes[0].get_legend_handles_labels()
    axes[1].legend(handles, labels, fontsize=8, loc="best")
    fig.suptitle(title or ablation.name, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# -- command line -----------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.ablate",
                                description="Run an ablation grid (see the module docstring for the file format).")
    p.add_argument("ablation", help="ablation TOML, e.g. configs/ablations/n_landmarks.toml")
    p.add_argument("--dataset", required=True, choices=DATASETS, help=DATASET_HELP)
    add_dataset_options(p, pair_default="day_left:night_right")
    p.add_argument("--out", required=True, help="write <name>.csv, <name>.png and <name>.json here")
    p.add_argument("--weights", help="CALC weights file for every point (default: [base] weights, else bundled)")
    p.add_argument("--bing-dir", help="folder holding the BING model files (else $LANDMARKS_BING_DIR, cache)")
    p.add_argument("--cache-dir", help="descriptor cache (default: descriptor_cache in the user cache, "
                   "~/.cache/landmarks on Linux)")
    p.add_argument("--no-cache", action="store_true", help="use a temporary descriptor cache for this run only")
    return p


def preflight(configs: list[RecognizerConfig]) -> None:
    """Fail before the first point, not after an hour: weights files exist, BING models are found."""
    from calc_core import CalcEncoder
    from landmarks.proposals import find_bing_dir

    for w in sorted({w for c in configs for w in (c.weights, c.holistic_weights) if w}):
        path = Path(w).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"CALC weights file not found: {w}")
        # loaded as each point will load it (a FIFO, an oversized or a foreign file is a
        # WeightsError naming it): found now, not at its grid point
        CalcEncoder.from_file(path)
    for d, allow in sorted({(c.proposals.bing_dir or "", c.proposals.allow_download)
                            for c in configs if c.proposals.uses_bing}):
        find_bing_dir(d or None, allow)


def main(argv: list[str] | None = None) -> int:
    from calc_core import WeightsError, retain_freed_memory
    from landmarks.download import DownloadError

    from .datasets import downloads_allowed, ground_truth_notes
    from .run import _default_cache_dir, check_out_folder, usable_cache_dir, write_or_remove

    args = build_parser().parse_args(argv)
    retain_freed_memory()   # process-wide malloc policy, as the CLI sets it (calc_core/runtime.py)
    try:
        from landmarks.cli import refuse_empty_paths
        refuse_empty_paths(args, "weights", "bing_dir", "out", "cache_dir")
        ablation = load_ablation(args.ablation)
        allow_download = downloads_allowed(not args.no_download)   # the BING models as well as the data
        preflight(ablation.configs(args.weights, args.bing_dir, allow_download))
        dataset = build_dataset(args)
        for note in ground_truth_notes(dataset):   # as `eval` warns, before hours of grid points
            print(f"warning: {note}", file=sys.stderr)
        out_dir = Path(args.out)
        if out_dir.exists() and not out_dir.is_dir():   # found now, not after the last grid point
            raise NotADirectoryError(f"--out {out_dir} is a file, not a folder")
        check_out_folder(args.out, [dataset], note_stale_summary=False)
        tmp = tempfile.TemporaryDirectory(prefix="landmarks-ablate-") if args.no_cache else None
        cache_dir = tmp.name if tmp else usable_cache_dir(args.cache_dir or str(_default_cache_dir(args)))
    except (ConfigError, ValueError, OSError, DownloadError) as exc:   # OSError: e.g. a data root that is a file
        print(f"error: {exc}", file=sys.stderr)
        return 2

    t0 = time.perf_counter()
    try:
        rows, info = run_ablation(ablation, dataset, weights=args.weights, bing_dir=args.bing_dir, cache_dir=cache_dir,
                                  allow_download=allow_download)
    except (ConfigError, WeightsError, ValueError, OSError, DownloadError) as exc:   # ValueError: unreadable images
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        if tmp:
            tmp.cleanup()
    elapsed = time.perf_counter() - t0

    title = (f"{ablation.name}: {ablation.description}" if ablation.description else ablation.name) + \
        f"\n{dataset.name} {dataset.pair or ''}, {info.get('n_queries', '?')} queries x " \
        f"{info.get('n_database', '?')} database, weights {','.join(info['weights_hash'])}"
    print(f"{ablation.name}: {ablation.description}".rstrip(": "))
    truth = "ground truth CSV" if dataset.tolerance is None else f"tolerance {dataset.tolerance}"   # as eval says it
    print(f"dataset {dataset.name}  pair {dataset.pair}  {truth}  "
          f"queries {info.get('n_queries')}  database {info.get('n_database')}  "
          f"weights {','.join(info['weights_hash'])}  {len(ablation.points())} points  {elapsed:.1f} s")
    if not rows:
        print("error: interrupted before the first point finished; nothing written", file=sys.stderr)
        return 130
    print(format_table(ablation, rows))
    stem = out_dir / ablation.name
    try:
        # each through a temp file renamed into place: Ctrl-C leaves a whole old or new file
        write_or_remove(stem.with_suffix(".csv"), lambda p: write_csv(p, ablation, rows))
        write_or_remove(stem.with_suffix(".png"), lambda p: plot_ablation(p, ablation, rows, title))
        write_or_remove(stem.with_suffix(".json"), lambda p: write_json(
            p, ablation, rows, dataset, info, {"weights_file": args.weights, "elapsed_s": round(elapsed, 2)}))
    except OSError as exc:
        print(f"error: writing the results into {out_dir}: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {stem}.csv, {stem}.png, {stem}.json")
    if "interrupted" in info:
        print(f"interrupted {info['interrupted']}: the files hold the finished points only", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
