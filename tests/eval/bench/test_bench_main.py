"""``python -m eval.bench``: its flags, and one error line when its data is missing."""
from __future__ import annotations

import subprocess
import sys

import pytest

from eval.bench.__main__ import main
from shared_data import REPO


def test_bench_without_its_data_is_one_error_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("LANDMARKS_GP_MINI", str(tmp_path / "nowhere"))
    assert main(["--quick"]) == 2
    err = capsys.readouterr().err
    assert "error: gardens_point_mini not found" in err and "Traceback" not in err


def test_bench_finds_the_mini_set_by_its_own_options(monkeypatch, tmp_path, capsys):
    import eval.datasets as ds

    monkeypatch.delenv("LANDMARKS_GP_MINI", raising=False)
    assert main(["--quick", "--mini-dir", str(tmp_path / "nowhere")]) == 2
    assert capsys.readouterr().err == (f"error: gardens_point_mini not found at {tmp_path / 'nowhere'}: that folder "
                                       "must hold night/ and day/ image folders (0.jpg..9.jpg)\n")
    monkeypatch.setattr(ds, "REPO_ROOT", tmp_path / "repo")          # no ../shared beside it
    monkeypatch.setenv("LANDMARKS_NO_DOWNLOAD", "1")
    assert main(["--quick", "--data-root", str(tmp_path / "root")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: gardens_point_mini not found in {tmp_path / 'root' / 'gardens_point_mini'} or ")
    assert "($LANDMARKS_NO_DOWNLOAD=1)" in err and err.count("\n") == 1


def test_python_dash_m_runs_the_package():
    r = subprocess.run([sys.executable, "-m", "eval.bench", "--help"], capture_output=True, text=True, cwd=REPO,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: python -m eval.bench")
    for flag in ("--quick", "--json FILE", "--threads THREADS", "--default-malloc", "--mini-dir DIR", "--data-root DIR",
                 "--train-dir DIR"):
        assert flag in r.stdout
    assert "Speed, memory and accuracy-cost benchmark" in r.stdout


def test_shortlist_sizes_reach_the_run_and_bad_ones_are_refused(monkeypatch, capsys):
    import eval.bench.__main__ as bench_main

    seen = {}

    def fake_run(p, **kw):
        seen["sizes"] = p.shortlist_scale_sizes
        raise ValueError("stop here")

    monkeypatch.setattr(bench_main, "run", fake_run)
    assert main(["--quick", "--shortlist-sizes", "10_000,1000000"]) == 2
    assert seen["sizes"] == (10_000, 1_000_000)
    for bad in ("ten", "0,5", ""):
        try:
            main(["--shortlist-sizes", bad])
        except SystemExit as exc:
            assert exc.code == 2
        assert "--shortlist-sizes" in capsys.readouterr().err


def test_n_landmarks_reaches_the_run_with_its_image_batch_and_bad_ones_are_refused(monkeypatch, capsys):
    import eval.bench.__main__ as bench_main

    seen = {}

    def fake_run(p, **kw):
        seen["params"] = p
        raise ValueError("stop here")

    monkeypatch.setattr(bench_main, "run", fake_run)
    assert main(["--n-landmarks", "50"]) == 2
    p = seen["params"]
    # one image's encoder batch (its landmarks and the whole image) follows; the headline 256 stays
    assert p.n_landmarks == 50 and p.encoder_batches == (256, 51)
    with pytest.raises(SystemExit) as exc:
        main(["--n-landmarks", "0"])
    assert exc.value.code == 2 and "--n-landmarks must be >= 1, got 0" in capsys.readouterr().err
