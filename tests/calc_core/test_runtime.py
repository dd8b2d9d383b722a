import ctypes

from calc_core.runtime import MMAP_THRESHOLD_MAX_MB, retain_freed_memory


def test_retain_freed_memory_applies_on_glibc_and_refuses_bad_values():
    libc = ctypes.CDLL(None)
    if not hasattr(libc, "mallopt"):        # not glibc: nothing to tune, and it says so
        assert retain_freed_memory() is False
        return
    assert retain_freed_memory() is True
    assert retain_freed_memory(mmap_mb=MMAP_THRESHOLD_MAX_MB + 1) is False   # glibc's 64-bit limit
    assert retain_freed_memory(trim_mb=1, mmap_mb=16) is False               # trim below mmap: pointless
    assert retain_freed_memory(mmap_mb=0) is False


def test_progress_is_silent_off_a_terminal(capsys):
    from calc_core.progress import progress

    assert list(progress([1, 2, 3], "counting")) == [1, 2, 3]   # pytest's stderr is not a terminal
    assert capsys.readouterr().err == ""


def test_progress_shows_a_bar_on_a_terminal(monkeypatch):
    import io
    import sys

    from calc_core.progress import progress

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    terminal = Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    assert list(progress([1, 2, 3], "counting")) == [1, 2, 3]
    assert "counting:" in terminal.getvalue() and "/3 " in terminal.getvalue()   # label and total
