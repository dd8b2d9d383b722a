"""eval.bench.output: the printed table, its JSON, and the benchmark page made from that JSON."""
from __future__ import annotations

import json

from eval.bench.output import format_table, jsonable
from eval.bench.recall import recall_headline
from eval.bench_report import report
from landmarks import RecognizerConfig


def test_table_formats_every_field(tiny_run):
    res = tiny_run
    sets = res["recall_sets"]
    table = format_table(res)
    mini_row = table.split("[gardens_point_mini] recall@1")[1].split("\n")[0]
    assert ("(two-stage is exhaustive: shortlist 0 or >= size)" if sets["gardens_point_mini"]["exhaustive_hits"]
            else "(nothing that two-stage could lose)") in mini_row
    assert "shortlist 2: recall@1 two-stage" in table and "[harsh] two-stage recall@1 drop" in table
    assert "tone change 1.5, noise 0.05" in table and "{" not in table     # every field formatted
    assert "two-stage recall@1: largest net drop" in table
    assert "crops/s" in table and "query, 30 images [two-stage (5)]" in table and "points" in table
    assert "exhaustive landmark scoring, 10 images, float16" in table
    fewer_row = table.split("describe 640x480, 10 landmarks")[1].split("\n")[0]   # beside the run's 25
    assert f"x{res['describe_default_over_fewer']:.2f}" in fewer_row and "in turn with 25 (" in fewer_row
    assert "beside the plain port" not in table                           # no 1k database in this run
    unmeasured = dict(res, **recall_headline({"gardens_point_mini": sets["gardens_point_mini"]}))
    # the mini set alone cannot show a loss here: the headline row says so instead of a 0.0
    assert "not measured" in format_table(unmeasured).split("largest net drop")[1].split("\n")[0]


def test_benchmark_page_is_made_from_the_json(tiny_run):
    """Integer keys become strings in JSON; the page restores them and embeds the same table."""
    as_json = json.loads(json.dumps(jsonable(tiny_run)))
    assert as_json["query_ms"].keys() == {"10", "30"}
    page = report(as_json, "bench.json")
    assert page.startswith("# Benchmarks") and "do not edit by hand" in page
    assert format_table(tiny_run).splitlines()[2] in page
    # tiny_run's sizes are neither preset's: the page names the flag that set them
    assert "`python -m eval.bench --shortlist-sizes 300 --json bench.json`" in page
    quick = dict(as_json, quick=True, params=dict(as_json["params"], shortlist_scale_sizes=[10_000, 100_000]))
    assert "`python -m eval.bench --quick --json bench.json`" in report(quick, "bench.json")


def test_rows_beside_the_port_give_raw_ms_and_the_ratio(tiny_run):
    """One row per figure timed beside the plain port (nothing rescaled to another machine)."""
    ref = dict(tiny_run, reference_port_crops_per_s=400.0, reference_rounds=2, reference_port_crops=51,
               reference_port_ms=127.5, reference_ms={"describe": 60.0, "query_1k_exhaustive_int8": 14.0},
               ratio_to_port={"describe": 60.0 / 127.5, "query_1k_exhaustive_int8": 14.0 / 127.5})
    table = format_table(ref)
    lines = [x for x in table.splitlines() if x.startswith("beside the plain port")]
    assert len(lines) == 2 and "at the targets' speed" not in table
    assert "describe 640x480" in lines[0] and "60.0 ms" in lines[0] and "x0.47" in lines[0]
    assert "400 crops/s" in lines[0] and "127.5 ms" in lines[0]
    assert "int8" in lines[1] and "14.0 ms" in lines[1] and "x0.11" in lines[1]


def test_whitened_landmarks_are_timed_and_sized_beside_uncentred_ones(tiny_run):
    """The bundled crop weights whiten landmarks to 128 values: the default recogniser's map
    stores (1064 - 128) float16 values fewer per landmark slot than the uncentred one."""
    r = tiny_run
    assert r["whitened_landmark_dim"] == 128 and r["whitened_db_size"] == 10
    pad = r["params"]["n_landmarks"]        # both maps allocate the config's width
    assert r["whitened_bytes_per_image_unwhitened"] - r["whitened_bytes_per_image"] == pad * (1064 - 128) * 2
    assert r["whitened_query_ms_exhaustive"] > 0 and r["whitened_query_ms_exhaustive_unwhitened"] > 0
    table = format_table(r)
    row = table.split("default recogniser (whitened 128-D landmarks): query, 10 images exhaustive")[1].split("\n")[0]
    ratio = r["whitened_query_ms_exhaustive"] / r["whitened_query_ms_exhaustive_unwhitened"]
    assert f"-> x{ratio:.2f}" in row and "interleaved" in row
    assert "storage per image, whitened 128-D landmarks" in table
