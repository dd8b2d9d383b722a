"""Speed, memory and accuracy-cost benchmark of the recogniser, on this machine, in one table.

    python -m eval.bench [--quick] [--json FILE] [--threads N]

Every number is measured next to its baseline in the same process, so a busy machine slows both
alike and the ratios stay meaningful:

1. encoder throughput (crops/s) of the deployed ``CalcEncoder`` (precision "auto": bf16 autocast,
   channels_last and the convolution LRN where the CPU has native bf16) against the plain fp32
   port (``CalcEncoder3(fast_lrn=False)``, NCHW, same weights) on the same batch of real crops
   cut at BING boxes of gardens_point_mini, plus the lowest cosine between the two descriptors;
2. ``PlaceRecognizer.describe`` of a 640x480 real image (the default's landmark count), total and per stage, and
   in turn with the same at 50 landmarks (configs/realtime.toml's);
3. query time against databases of 100 / 1k / 10k / 30k images, exhaustive and two-stage
   (holistic shortlist of 100, then landmark re-ranking), the databases made of real
   descriptions replicated with small perturbations; at 1k images, where the exhaustive time
   goes (scoring from float16 storage, from a float32 copy, the similarity product alone);
4. recall@1 lost by the two-stage query on three sets, each hiding its true matches among the
   same 1,000 distinct real photos (described at the set's own resolution): gardens_point_mini
   day queries against their night images (real day->night change, but only 10 queries), and
   the model card's held-back synthetic check (200 photos never trained on, each queried by a
   homography-warped, tone-changed, noisy copy) at its own strength and at a strength beyond
   CALC's training augmentations, with 0.5-point steps; ``two_stage_recall_drop`` is the
   largest net drop, ``two_stage_recall_lost_points`` the most any set lost before its gains,
   both over the sets that can show a loss (a shortlist shorter than the database, and queries
   that exhaustive matching gets right), and None (``two_stage_recall_measured`` false) if none can;
5. bytes stored per image, peak RSS, and what float16 storage costs in score and recall@1;
6. the same for int8 storage (``matching.storage = "int8"``): query times beside float16 up to
   ``exhaustive_max`` images, bytes per image, recall@1 and score changes against float16 on
   every recall set;
7. describe and the exhaustive 1k query (float16 and int8) called in turn with the plain port
   encoding one image's crops: raw ms and each one's ratio to the port's time in the same rounds
   (``ratio_to_port``);
8. the encoder on one image's crops in other runtimes, in turn with ours: the graph of ``python -m
   calc_core export-onnx`` in onnxruntime (``onnxruntime_crops_per_s``, ``onnx_vs_torch_ratio``:
   its crops/s over ours) and in OpenVINO where it is installed (``openvino_crops_per_s``);
9. the holistic shortlist alone on synthetic CALC-like maps of 10k, 100k and 1M images (``--quick``:
   10k and 100k): per-query ms of FAISS HNSW and FAISS flat, each in turn with numpy brute force
   (raw ms and the ratio), HNSW's recall of the exact shortlist and build times
   (``shortlist_1m_query_ms``, ``shortlist_1m_recall``; None with a note when 1M is not run);
10. a sharded map (6,000 images; ``--quick``: 2,000) queried from a fresh process: its peak RSS
   (``sharded_query_peak_rss_mib``) beside the map's size on disk (``sharded_data_mib``), and its
   query time beside the same map in memory;
11. a sharded map built from 1,000 training photos on 2 Ray workers and in one
   process (``ray_build_speedup``: the one-process wall time over Ray's, its start included), and
   whether both wrote the same bytes.
   Nothing is rescaled to another machine.

``--quick`` uses small sizes and few repeats (about a minute on a busy 2-core machine, plus
~2 minutes for section 9, mostly its HNSW build at 100k images).

One module per section: ``encoder`` (1), ``describe`` (2), ``queries`` (3, and 6's query times),
``recall`` (4, and 6's recall), ``memory`` (5), ``reference`` (7), ``onnx`` (8), ``shortlist_scale`` (9), ``sharded`` (10), ``build`` (11); ``databases`` makes the
perturbed databases, ``timing`` the interleaved medians, ``inputs`` the recogniser and photos,
``params`` the sizes, ``runner`` the whole run, ``output`` the table and JSON, ``__main__`` the
command line. ``python -m eval.bench_report`` turns the ``--json`` file into docs/benchmarks.md.
"""

