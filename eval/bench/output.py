"""Output: the table printed (and embedded in docs/benchmarks.md by ``eval.bench_report``), one
row function per section, and the results made JSON-safe for ``--json``."""
from __future__ import annotations

from typing import Iterator

import numpy as np

Row = tuple[str, str, str]   # measurement, value, baseline / notes


def _fmt_size(n: int) -> str:
    return f"{n // 1000}k" if n >= 1000 and n % 1000 == 0 else str(n)


def encoder_rows(r: dict) -> Iterator[Row]:
    for bs, e in r["encoder_by_batch"].items():
        yield (f"encoder, batch {bs}: optimised ({r['machine']['precision']})", f"{e['crops_per_s']:.1f} crops/s",
               f"plain fp32 NCHW port {e['crops_per_s_fp32']:.1f} crops/s -> x{e['speedup_vs_fp32']:.2f}")
    yield "encoder: min cosine optimised vs fp32", f"{r['encoder_min_cosine']:.5f}", "target >= 0.99"
    if "fresh_process_encode_ms_retained" in r:
        b = r["fresh_process_batch"]
        yield (f"encoder, fresh process, batch {b}: freed memory retained",
               f"{b / r['fresh_process_encode_ms_retained'] * 1000:.1f} crops/s",
               f"glibc default {b / r['fresh_process_encode_ms_default'] * 1000:.1f} crops/s -> "
               f"x{r['fresh_process_retain_speedup']:.2f} (calc_core.retain_freed_memory, which the CLI calls)")


def onnx_rows(r: dict) -> Iterator[Row]:
    """Our encoder beside onnxruntime and OpenVINO (eval/bench/onnx.py); a skipped runtime says why."""
    if "onnxruntime_crops_per_s" not in r:
        if "onnx_note" in r:
            yield "encoder: onnxruntime / OpenVINO", "skipped", r["onnx_note"]
        return
    n, ours = r["onnx_batch"], r["onnx_torch_crops_per_s"]
    same = f"ours {ours:.1f} crops/s in the same rounds ({r['onnx_threads']} threads)"
    yield (f"encoder, batch {n}: onnxruntime {r['onnxruntime_version']} (fp32, opset {r['onnx_opset']})",
           f"{r['onnxruntime_crops_per_s']:.1f} crops/s",
           f"{same} -> x{r['onnx_vs_torch_ratio']:.2f}; min cosine to ours {r['onnxruntime_min_cosine']:.5f}")
    if "openvino_crops_per_s" in r:
        yield (f"encoder, batch {n}: OpenVINO {r['openvino_version'].split('-')[0]} ({r['openvino_precision']})",
               f"{r['openvino_crops_per_s']:.1f} crops/s",
               f"{same} -> x{r['openvino_vs_torch_ratio']:.2f}; min cosine to ours {r['openvino_min_cosine']:.5f}")
    else:
        yield "encoder: OpenVINO", "skipped", r.get("openvino_note", "")


def describe_rows(r: dict) -> Iterator[Row]:
    w, h = r["describe_image_size"]
    yield (f"describe {w}x{h}, {r['describe_n_landmarks']} landmarks: total", f"{r['describe_ms_median']:.1f} ms",
           f"median of {r['describe_runs']}")
    for k, v in r["describe_ms_by_stage"].items():
        yield f"  stage {k}", f"{v:.1f} ms", "median per stage"
    if "describe_fewer_ms" in r:
        n = r["describe_fewer_n_landmarks"]
        yield (f"describe {w}x{h}, {n} landmarks", f"{r['describe_fewer_ms']:.1f} ms",
               f"in turn with {r['describe_n_landmarks']} ({r['describe_default_ms_beside_fewer']:.1f} ms): "
               f"x{r['describe_default_over_fewer']:.2f} with more; boxes found {r['describe_fewer_boxes_found']} / "
               f"{r['describe_default_boxes_found']}")


def query_rows(r: dict) -> Iterator[Row]:
    sl = r["query_shortlist"]
    for n in r["query_ms_two_stage"]:
        exh = r["query_ms_exhaustive"].get(n)
        head = "exhaustive" if n <= 1_000 and exh is not None else f"two-stage ({sl})"
        note = (f"exhaustive {exh:.1f} ms" if exh is not None else "exhaustive not timed") + \
            f", two-stage {r['query_ms_two_stage'][n]:.1f} ms" + \
            (" (shortlist >= size: also exhaustive)" if n <= sl else "")
        if n in r.get("query_ms_exhaustive_int8", {}):
            note += (f"; int8 storage: exhaustive {r['query_ms_exhaustive_int8'][n]:.1f} ms, "
                     f"two-stage {r['query_ms_two_stage_int8'][n]:.1f} ms")
        yield f"query, {_fmt_size(n)} images [{head}]", f"{r['query_ms'][n]:.1f} ms", note
    if "scoring_ms_float16" in r:
        yield (f"  exhaustive landmark scoring, {_fmt_size(r['scoring_stages_db_size'])} images, float16",
               f"{r['scoring_ms_float16']:.1f} ms",
               f"timed apart, interleaved with: the same from a float32 copy (no widening) "
               f"{r['scoring_ms_float32_copy']:.1f} ms (max |score diff| "
               f"{r['scoring_float16_vs_float32_copy_max_abs_diff']:.1e}); the float32 similarity product alone "
               f"{r['scoring_ms_product_only']:.1f} ms")


def reference_rows(r: dict) -> Iterator[Row]:
    if "ratio_to_port" not in r:
        return
    cps, rounds = r["reference_port_crops_per_s"], r["reference_rounds"]
    w, h = r["describe_image_size"]
    names = {"describe": f"describe {w}x{h}", "query_1k_exhaustive_float16": "query, 1k exhaustive, float16",
             "query_1k_exhaustive_int8": "query, 1k exhaustive, int8"}
    for k, ratio in r["ratio_to_port"].items():
        yield (f"beside the plain port: {names.get(k, k)}", f"{r['reference_ms'][k]:.1f} ms",
               f"x{ratio:.2f} the plain fp32 port's time for {r['reference_port_crops']} crops "
               f"({r['reference_port_ms']:.1f} ms, {cps:.0f} crops/s) in the same {rounds} rounds, in turn")


def verification_rows(r: dict) -> Iterator[Row]:
    if "verify_ms_per_pair" in r:
        yield ("spatial verification", f"{r['verify_ms_per_pair']:.3f} ms per pair",
               f"two-stage query {r['verify_query_ms_off']:.1f} ms off, {r['verify_query_ms_on']:.1f} ms on "
               f"(interleaved), {r['verify_pairs_per_query']} pairs verified per query; every other query time "
               "includes it")


def recall_set_rows(r: dict, name: str, rs: dict) -> Iterator[Row]:
    """The rows of one recall set: two-stage against exhaustive, the shortlist sweep, int8 storage."""
    what = (f"{rs['recall_n_queries']} day queries vs {rs['recall_db_size']} images (night"
            + (" + distinct photos)" if rs['recall_db_size'] > rs['recall_n_queries'] else " only)")
            if name == "gardens_point_mini" else
            f"{rs['recall_n_queries']} warped queries, tone change {rs['tone_strength']:g}, noise "
            f"{rs['noise_sigma']:g}, vs {rs['recall_db_size']} images (held-back originals + distinct photos)")
    yield (f"[{name}] recall@1 exhaustive / two-stage ({rs['shortlist']})",
           f"{rs['recall_at_1_exhaustive'] * 100:.1f}% / {rs['recall_at_1_two_stage'] * 100:.1f}%",
           f"{what}; exhaustive finds {rs['exhaustive_hits']} of {rs['recall_n_queries']}"
           + ("" if rs["two_stage_measured"] else " (two-stage is exhaustive: shortlist 0 or >= size)"
              if rs["exhaustive_hits"] else " (nothing that two-stage could lose)")
           + f"; holistic alone {rs['recall_at_1_holistic'] * 100:.1f}%; true match in the holistic top "
           f"{rs['shortlist']}: {rs['shortlist_hit_rate'] * 100:.1f}%")
    yield (f"[{name}] two-stage recall@1 drop", f"{rs['two_stage_recall_drop']:.1f} points",
           f"exhaustive minus two-stage, % points; {rs['two_stage_lost']} queries lost "
           f"({rs['two_stage_lost_points']:.1f} points), {rs['two_stage_gained']} gained"
           + (" (the headline: the largest drop)" if name == r["recall_headline_set"] else ""))
    largest = max(r["query_ms_two_stage"])
    for k, v in rs["two_stage_by_shortlist"].items():
        ms = r.get("query_ms_largest_by_shortlist", {}).get(k)
        yield (f"  shortlist {k}: recall@1 two-stage", f"{v['recall_at_1'] * 100:.1f}%",
               f"true match in the holistic top {k}: {v['shortlist_hit_rate'] * 100:.1f}%"
               + (f"; query at {_fmt_size(largest)} images {ms:.1f} ms" if ms is not None else ""))
    yield (f"[{name}] int8 vs float16 storage: recall@1 drop", f"{rs['int8_recall_at_1_drop']:.1f} points",
           f"exhaustive, same images: float16 {rs['recall_at_1_exhaustive'] * 100:.1f}% -> int8 "
           f"{rs['recall_at_1_exhaustive_int8'] * 100:.1f}%; top-1 agrees for {rs['int8_top1_agreement'] * 100:.1f}% "
           f"of queries; |score diff| median {rs['int8_median_abs_score_diff']:.1e}, max "
           f"{rs['int8_max_abs_score_diff']:.1e}, {rs['int8_scores_changed_fraction'] * 100:.1f}% moved > 1e-3")


def recall_rows(r: dict) -> Iterator[Row]:
    for name, rs in r["recall_sets"].items():
        yield from recall_set_rows(r, name, rs)
    if r.get("two_stage_recall_measured"):
        yield ("two-stage recall@1: largest net drop", f"{r['two_stage_recall_drop']:.1f} points",
               f"[{r['recall_headline_set']}]; the most any set lost before its gains: "
               f"{r['two_stage_recall_lost_points']:.1f} points (over the sets that can show a loss)")
    elif "two_stage_recall_measured" in r:
        # a 0.0 here would read as a pass
        yield ("two-stage recall@1: largest net drop", "not measured",
               "no set can show a loss (each needs a shortlist shorter than its database and exhaustive hits)")


def memory_rows(r: dict) -> Iterator[Row]:
    parts = r["bytes_per_image_by_array"]
    rest = sum(v for k, v in parts.items() if k not in ("landmarks", "holistic"))
    yield ("storage per image", f"{r['bytes_per_image'] / 1024:.1f} KiB",
           f"landmarks {parts['landmarks'] / 1024:.1f} KiB (fp16, P={r['bytes_db_padding']}), "
           f"holistic {parts['holistic'] / 1024:.1f} KiB, rest {rest:.0f} B; "
           f"allocated {r['bytes_per_image_allocated'] / 1024:.1f} KiB")
    yield ("int8 storage per image", f"{r['bytes_per_image_int8'] / 1024:.1f} KiB",
           "8-bit codes + a float32 scale and an int32 code sum each (matching.storage = \"int8\")")
    yield "peak RSS", f"{r['peak_rss_mb']:.0f} MiB", f"largest db {_fmt_size(max(r['query_ms_two_stage']))} images"
    k = r["fp16_n_pairs"]
    lo, hi = r["fp16_score_range"]
    yield ("fp16 vs fp32 storage: max |score diff|", f"{r['fp16_max_abs_score_diff']:.2e}",
           f"{r['fp16_scores_changed_fraction'] * 100:.0f}% of {k}x{k} scores changed (range {lo:.3f}..{hi:.3f}); "
           f"fp16-rounded storage scored in fp32: {r['fp16_storage_only_max_abs_score_diff']:.2e}, "
           f"{r['fp16_storage_only_scores_changed_fraction'] * 100:.0f}% changed")
    yield ("fp16 storage recall@1 drop", f"{r['fp16_recall_at_1_diff']:.1f} points",
           f"fp32 {r['recall_at_1_fp32_storage'] * 100:.0f}% -> fp16 {r['recall_at_1_fp16_storage'] * 100:.0f}% "
           f"(fp16 storage + fp32 compute {r['recall_at_1_fp16_storage_fp32_compute'] * 100:.0f}%); "
           "fp32 minus fp16, % points")


def whitened_rows(r: dict) -> Iterator[Row]:
    """The default recogniser's whitened landmark descriptors against the uncentred 1,064-D ones
    that the other query and storage rows use (queries.bench_whitened_landmarks)."""
    if "whitened_query_ms_exhaustive" not in r:
        return
    n, d = _fmt_size(r["whitened_db_size"]), r["whitened_landmark_dim"]
    ms, base = r["whitened_query_ms_exhaustive"], r["whitened_query_ms_exhaustive_unwhitened"]
    yield (f"default recogniser (whitened {d}-D landmarks): query, {n} images exhaustive", f"{ms:.1f} ms",
           f"uncentred 1,064-D landmarks (the rows above) {base:.1f} ms, interleaved -> x{ms / base:.2f}")
    kib, base_kib = r["whitened_bytes_per_image"] / 1024, r["whitened_bytes_per_image_unwhitened"] / 1024
    yield (f"  storage per image, whitened {d}-D landmarks", f"{kib:.1f} KiB",
           f"1,064-D {base_kib:.1f} KiB -> x{kib / base_kib:.2f} (float16; maps of format 3)")


def _key_size(n) -> str:
    from .shortlist_scale import size_name

    return size_name(int(n))


def shortlist_scale_rows(r: dict) -> Iterator[Row]:
    """The holistic shortlist on synthetic maps (eval/bench/shortlist_scale.py): per size, FAISS
    HNSW and FAISS flat each beside numpy brute force timed in turn with it."""
    if "shortlist_scale" not in r:
        if "shortlist_scale_note" in r:
            yield "holistic shortlist at scale", "skipped", r["shortlist_scale_note"]
        return
    k = r["shortlist_scale_k"]
    for n, s in r["shortlist_scale"].items():
        yield (f"shortlist of {k}, {_fmt_size(n)} synthetic images: faiss_hnsw", f"{s['faiss_hnsw_ms']:.2f} ms",
               f"numpy brute force {s['numpy_ms']:.2f} ms in turn -> x{s['hnsw_ratio_to_numpy']:.3f}; recall@{k} "
               f"{s['hnsw_recall'] * 100:.1f}% of the exact shortlist; index built in {s['hnsw_build_s']:.1f} s")
        for ef, e in sorted((int(a), b) for a, b in s.get("hnsw_by_ef_search", {}).items()):
            mark = " (headline)" if ef == r.get(f"shortlist_{_key_size(n)}_ef_search") else ""
            yield f"  faiss_hnsw, efSearch {ef}{mark}", f"{e['ms']:.2f} ms", f"recall@{k} {e['recall'] * 100:.1f}%; " \
                  "the efSearch values searched in turn on the same graph"
        yield ("  faiss_flat (exact)", f"{s['faiss_flat_ms']:.2f} ms",
               f"numpy brute force {s['numpy_ms_beside_flat']:.2f} ms in turn -> x{s['flat_ratio_to_numpy']:.2f}; "
               f"same shortlist for {s['flat_same_shortlist'] * 100:.0f}% of queries; built in {s['flat_build_s']:.1f} s")
    stats = r["shortlist_descriptor_stats"]
    yield ("  synthetic maps: mean cosine / participation ratio",
           f"{stats['mean_cosine']:.2f} / {stats['participation_ratio']:.0f}",
           f"real CALC on Gardens Point 0.82 / 18; HNSW M {r['shortlist_scale_hnsw_m']}, efSearch "
           f"{r['shortlist_scale_hnsw_ef_search']}; medians of {r['shortlist_scale_queries']} queries per size")
    yield (f"  HNSW recall@{k}, isotropic random vectors, {_fmt_size(r['shortlist_isotropic_size'])} images",
           f"{r['shortlist_isotropic_recall'] * 100:.1f}%", "a graph index's worst case: no structure to follow")
    if r.get("shortlist_1m_query_ms") is None:
        yield "  shortlist at 1M images", "not run", r.get("shortlist_1m_note", "")


def sharded_rows(r: dict) -> Iterator[Row]:
    """A sharded map queried from a fresh process (eval/bench/sharded.py)."""
    if r.get("sharded_query_peak_rss_mib") is None:
        yield "sharded map query", "not run", r.get("sharded_note", "")
        return
    yield (f"sharded map, {_fmt_size(r['sharded_images'])} images: query peak RSS",
           f"{r['sharded_query_peak_rss_mib']:.0f} MiB",
           f"map on disk {r['sharded_data_mib']:.0f} MiB ({r['sharded_landmark_data_mib']:.0f} MiB landmarks, "
           f"shards of {r['sharded_shard_size']}); its peak before opening the map (imports, encoders) "
           f"{r['sharded_rss_before_open_mib']:.0f} MiB")
    yield ("  sharded map: query, shortlist " + str(r["sharded_shortlist"]), f"{r['sharded_query_ms']:.1f} ms",
           f"same map in memory {r['sharded_in_memory_query_ms']:.1f} ms (parent process) -> "
           f"x{r['sharded_query_ms'] / r['sharded_in_memory_query_ms']:.2f}; same top-5 for "
           f"{'all' if r['sharded_same_results'] else 'NOT all'} {r['sharded_n_queries']} queries; "
           f"written in {r['sharded_write_s']:.1f} s")


def build_rows(r: dict) -> Iterator[Row]:
    """A sharded map built from real photos on Ray workers and in one process (eval/bench/build.py)."""
    if r.get("ray_build_speedup") is None:
        yield "map build on Ray", "not run", r.get("ray_build_note", "")
        return
    yield (f"map build, {r['ray_build_images']} photos: Ray, {r['ray_build_workers']} workers",
           f"{r['ray_build_start_s'] + r['ray_build_s']:.1f} s",
           f"one process {r['ray_build_local_s']:.1f} s -> x{r['ray_build_speedup']:.2f} (Ray's start "
           f"{r['ray_build_start_s']:.1f} s included; x{r['ray_build_speedup_after_start']:.2f} without it); "
           f"shards of {r['ray_build_shard_size']}; same bytes: {'yes' if r['ray_build_same_bytes'] else 'NO'}")


SECTIONS = (encoder_rows, onnx_rows, describe_rows, query_rows, reference_rows, verification_rows, recall_rows,
            memory_rows, whitened_rows, shortlist_scale_rows, sharded_rows, build_rows)


def header_line(r: dict) -> str:
    m = r["machine"]
    return (f"landmarks benchmark{' (--quick)' if r.get('quick') else ''} | {m['cpu']}, "
            f"{m['logical_cpus']} logical CPUs, load {m['load_avg_1_5_15min']} | torch {m['torch']}, "
            f"{m['torch_threads']} threads | bf16 {'used' if m['bf16_used'] else 'not used'} "
            f"(AMX-BF16 {'yes' if m['amx_bf16'] else 'no'}) | freed memory "
            f"{'retained' if m.get('freed_memory_retained') else 'returned (glibc default)'} | weights {r['weights']}")


def format_table(r: dict) -> str:
    """The results of ``runner.run`` (or their JSON with integer keys restored) as the printed table."""
    rows = [row for section in SECTIONS for row in section(r)]
    header = header_line(r)
    w1 = max(len(x[0]) for x in rows + [("measurement", "", "")])
    w2 = max(len(x[1]) for x in rows + [("", "value", "")])
    lines = [header, "-" * min(len(header), 140), f"{'measurement':<{w1}}  {'value':>{w2}}  baseline / notes"]
    lines.append("-" * (w1 + w2 + 20))
    lines += [f"{a:<{w1}}  {b:>{w2}}  {c}" for a, b, c in rows]
    lines.append(f"total benchmark time {r['runtime_s']:.1f} s wall, {r['cpu_s']:.1f} s CPU "
                 f"({r['cpu_per_wall']:.2f} CPU-s per wall-s with {r['machine']['torch_threads']} torch threads; "
                 "much below that = other processes held the cores); all timings are wall-clock medians on this "
                 "machine")
    return "\n".join(lines)


def jsonable(x):
    """``x`` with numpy scalars as Python numbers and dict keys as strings (JSON turns int keys into strings)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x
