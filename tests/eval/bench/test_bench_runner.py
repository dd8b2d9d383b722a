"""eval.bench.runner: the whole benchmark on real data at tiny sizes gives every measurement."""
from __future__ import annotations

import pytest


def test_run_gives_every_measurement(tiny_run):
    res = tiny_run
    for key in ("encoder_crops_per_s", "encoder_speedup_vs_fp32", "encoder_min_cosine", "describe_ms_median",
                "describe_ms_by_stage", "query_ms", "query_ms_exhaustive", "query_ms_two_stage",
                "two_stage_recall_drop", "bytes_per_image", "peak_rss_mb", "fp16_max_abs_score_diff",
                "fp16_recall_at_1_diff", "machine", "runtime_s", "cpu_s", "cpu_per_wall"):
        assert key in res, key
    assert res["describe_image_size"] == [640, 480]
    assert set(res["describe_ms_by_stage"]) >= {"proposals", "crops", "encode"}
    # the same image at 10 landmarks, in turn with the run's 25: fewer boxes, the same BING ranking
    assert res["describe_fewer_n_landmarks"] == 10 and res["describe_n_landmarks"] == 25
    assert res["describe_fewer_boxes_found"] == min(10, res["describe_default_boxes_found"])
    assert res["describe_default_over_fewer"] == res["describe_default_ms_beside_fewer"] / res["describe_fewer_ms"]
    assert set(res["query_ms"]) == {10, 30} and 30 not in res["query_ms_exhaustive"]
    assert res["scoring_float16_vs_float32_copy_max_abs_diff"] < 1e-5   # the same numbers, widened or not
    # db_sizes (10, 30) hold no 1k database: nothing is timed beside the port
    assert "reference_ms" not in res
    assert "fresh_process_encode_ms_retained" not in res                 # fresh_process_rounds = 0
    assert set(res["shortlist_scale"]) == {300} and res["shortlist_1m_query_ms"] is None   # synthetic, last
    # the sharded map, queried from a fresh process, answers as the in-memory one
    assert res["sharded_images"] == 40 and res["sharded_same_results"] and res["sharded_n_queries"] == 1
    assert 0 < res["sharded_landmark_data_mib"] < res["sharded_data_mib"]
    assert res["sharded_query_peak_rss_mib"] >= res["sharded_rss_before_open_mib"] > 0
    # the map build: Ray and one process write the same bytes (times are not asserted)
    if res["ray_build_speedup"] is not None:
        assert res["ray_build_same_bytes"] and res["ray_build_images"] + res["ray_build_skipped"] <= 6
    else:
        assert "Ray" in res["ray_build_note"] or "photos" in res["ray_build_note"]


def test_run_hides_every_recall_set_among_the_same_photos(tiny_run):
    res = tiny_run
    sets = res["recall_sets"]
    assert list(sets) == ["gardens_point_mini", "mild", "harsh"]
    # every set hides its true matches among the same 4 distinct photos
    assert sets["gardens_point_mini"]["recall_n_queries"] == 1 and sets["gardens_point_mini"]["recall_db_size"] == 5
    assert set(sets["gardens_point_mini"]["two_stage_by_shortlist"]) == {2}
    assert set(res["query_ms_largest_by_shortlist"]) == {8}
    for name, strength in (("mild", 0.5), ("harsh", 1.5)):
        held = sets[name]
        assert held["recall_n_queries"] == 3 and held["recall_db_size"] == 7 and set(held["two_stage_by_shortlist"]) == {2}
        assert held["tone_strength"] == strength
        assert held["two_stage_lost_points"] == pytest.approx(held["two_stage_lost"] / 3 * 100)
    drops = res["two_stage_recall_drop_by_set"]
    assert drops.keys() == sets.keys() and drops["harsh"] == sets["harsh"]["two_stage_recall_drop"]
    # a set can show a loss only with a real shortlist (5 < its size) and exhaustive hits
    for v in sets.values():
        assert v["two_stage_measured"] == (v["exhaustive_hits"] > 0 and v["recall_db_size"] > 5)
    assert not sets["gardens_point_mini"]["two_stage_measured"]          # 5 images, shortlist 5
    assert res["two_stage_recall_measured"] == any(v["two_stage_measured"] for v in sets.values())
    if res["two_stage_recall_measured"]:
        assert sets[res["recall_headline_set"]]["two_stage_measured"]


class _StopAfterDescribing(Exception):
    pass


def test_run_describes_through_the_progress_bar_and_says_what_lacks_training_photos(mini_dir, bing_dir, tmp_path,
                                                                                     monkeypatch):
    import eval.bench.inputs as inputs
    import eval.bench.runner as runner
    from eval.bench.params import BenchParams

    labels, logged = [], []
    monkeypatch.setattr(inputs, "progress", lambda items, label, **kw: labels.append(label) or iter(items))

    def stop(*args):
        raise _StopAfterDescribing

    monkeypatch.setattr(runner, "real_crops", stop)                  # the first section after describing
    with pytest.raises(_StopAfterDescribing):
        runner.run(BenchParams(n_pairs=1, n_train_images=2), mini_root=mini_dir, train_root=tmp_path / "absent",
                   bing_dir=bing_dir, log=logged.append)
    assert labels == ["night images", "day images", "training images"]
    assert any("without training photos" in m and "absent" in m and "--train-dir" in m for m in logged)
