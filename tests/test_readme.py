"""The README's Python example runs as printed (on the sample set, in a scratch folder)."""
import re
from pathlib import Path

import pytest

from shared_data import BING_DIR, GP_MINI, HAVE_BING

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_has_a_python_example():
    assert python_blocks()


@pytest.mark.skipif(not HAVE_BING or not (GP_MINI / "day").is_dir(), reason="needs BING and gardens_point_mini")
def test_readme_python_blocks_run(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("LANDMARKS_BING_DIR", str(BING_DIR.resolve()))   # as a user would, see Offline use
    monkeypatch.setenv("LANDMARKS_GP_MINI", str(GP_MINI.resolve()))
    monkeypatch.chdir(tmp_path)
    for block in python_blocks():
        exec(compile(block, "README.md", "exec"), {})
    printed = capsys.readouterr().out
    assert "Match(key=" in printed
    assert (tmp_path / "map.npz").is_file()


def test_relocalise_without_a_threshold_says_why():
    from calc_core import CalcEncoder
    from landmarks import PlaceDatabase, PlaceRecognizer

    db = PlaceDatabase(PlaceRecognizer(encoder=CalcEncoder.untrained(0, precision="fp32")))
    for bad in (None, float("nan")):
        with pytest.raises(ValueError, match="calibrate_threshold returns None"):
            db.relocalise(None, threshold=bad)
