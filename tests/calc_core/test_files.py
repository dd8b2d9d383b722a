"""unreadable_reason: the check images, configs, weights and maps make before reading a file."""
import os

import pytest

from calc_core.files import unreadable_reason


def test_unreadable_reason_by_kind(tmp_path):
    ok = tmp_path / "ok.bin"
    ok.write_bytes(b"12345")
    assert unreadable_reason(ok) is None and unreadable_reason(ok, max_bytes=5) is None
    assert unreadable_reason(ok, max_bytes=4) == "5 bytes, more than the 4-byte limit"
    assert unreadable_reason(tmp_path) == "a folder"
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    assert unreadable_reason(fifo) == "not a regular file (a FIFO or device?)"
    with pytest.raises(FileNotFoundError):
        unreadable_reason(tmp_path / "missing")
