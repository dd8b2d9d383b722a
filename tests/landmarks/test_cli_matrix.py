"""Every subcommand x missing, invalid and oversized inputs: exit 2, one 'error:' line, no traceback."""
import os
from pathlib import Path

import numpy as np
import pytest

from landmarks.cli import main


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bad")
    garbage = root / "garbage.jpg"
    garbage.write_bytes(os.urandom(2048))
    folder = root / "a-folder.jpg"
    folder.mkdir()
    fifo = root / "fifo.jpg"
    os.mkfifo(fifo)
    huge = root / "huge.jpg"
    with open(huge, "wb") as f:           # sparse: 600 MB declared, nothing written
        f.truncate(600 * 2**20)
    return {"missing": root / "missing.jpg", "garbage": garbage, "folder": folder, "fifo": fifo, "huge": huge}


COMMANDS = {
    "describe": lambda x: ["describe", x],
    "match": lambda x: ["match", x, x],
    "db query": lambda x: ["db", "query", x, x],
    "db info": lambda x: ["db", "info", x],
    "relocalise": lambda x: ["relocalise", x, x, "--threshold", "0.5"],
    "loops": lambda x: ["loops", x],
    "eval folders": lambda x: ["eval", "folders", "--database", x, "--queries", x, "--tolerance", "0",
                               "--methods", "pixels", "--no-cache"],
    "config": lambda x: ["describe", x, "--config", x],
    "weights": lambda x: ["describe", x, "--weights", x],
}


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("kind", ["missing", "garbage", "folder", "fifo", "huge"])
def test_bad_input_gives_one_error_line(command, kind, bad_inputs, capsys):
    if command == "loops" and kind == "folder":
        pytest.skip("an empty folder is a valid (frameless) stream, tested in test_loops")
    args = [str(a) for a in COMMANDS[command](bad_inputs[kind])]
    try:
        rc = main(args)
    except SystemExit as exc:           # argparse
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, (args, err)
    assert "Traceback" not in err and err.count("error:") == 1, err
    assert err.startswith("error:") or "\nerror:" in err, err
