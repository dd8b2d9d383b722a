"""Training photos as calc_core.data reads them: what OpenCV cannot read is skipped, and said."""
import struct
import zlib

import cv2
import numpy as np

from calc_core.data import load_gray


def _png_declaring(width: int, height: int) -> bytes:
    """A PNG header declaring width x height gray pixels and a cut-off IDAT: OpenCV refuses more
    than its pixel cap from the header with a cv2.error (40000^2 is above its default cap too)."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(bytes(4096)))[:40]


def test_photos_opencv_refuses_or_cannot_read_are_skipped_with_one_warning_line(tmp_path, capsys):
    good, huge, empty, text = (tmp_path / name for name in ("a.png", "b_huge.png", "c_empty.png", "d_text.png"))
    cv2.imwrite(str(good), np.full((240, 640), 128, np.uint8))
    huge.write_bytes(_png_declaring(40000, 40000))   # was a bare cv2.error traceback
    empty.write_bytes(b"")
    text.write_text("not an image")
    photos = load_gray([good, huge, empty, text], 320, label="loading training photos")
    assert [p.shape for p in photos] == [(120, 320)]   # the readable one, shrunk to max_side
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert warnings == [f"warning: loading training photos: skipped 3 unreadable photo(s) of 4 (first: {huge})"]


def test_readable_photos_load_without_a_warning(tmp_path, capsys):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((10, 10), np.uint8))
    assert len(load_gray([tmp_path / "a.png"], 320)) == 1
    assert "warning" not in capsys.readouterr().err
