"""Image folders in frame order (landmarks.images.list_images, natural_key)."""
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from image_headers import bmp_declaring, tiff_declaring, webp_declaring
from calc_core.preprocess import InvalidImageError
from landmarks.images import list_images, natural_key


def test_natural_sort_orders_numbers_by_value():
    names = ["img10.jpg", "img2.jpg", "img1.jpg", "Img3.jpg", "img20.jpg"]
    assert sorted(names, key=natural_key) == ["img1.jpg", "img2.jpg", "Img3.jpg", "img10.jpg",
                                              "img20.jpg"]


def test_natural_sort_handles_leading_zeros_and_plain_text():
    names = ["Image010.jpg", "Image002.jpg", "b.jpg", "a.jpg", "10.jpg", "9.jpg"]
    assert sorted(names, key=natural_key) == ["9.jpg", "10.jpg", "a.jpg", "b.jpg", "Image002.jpg",
                                              "Image010.jpg"]


def test_list_images_filters_and_sorts_naturally(tmp_path: Path):
    for name in ["10.jpg", "2.PNG", "1.jpeg", "3.tif", "4.webp"]:
        assert cv2.imwrite(str(tmp_path / name), np.full((8, 8, 3), 128, np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "._2.jpg").write_bytes(b"macOS metadata")
    (tmp_path / "sub.jpg").mkdir()
    assert [p.name for p in list_images(tmp_path)] == ["1.jpeg", "2.PNG", "3.tif", "4.webp", "10.jpg"]


def test_a_dangling_link_keeps_its_frame_slot_and_fails_by_name(tmp_path: Path):
    """Dropped from the listing, a broken link would shift every later frame by one and with it
    any frame-aligned ground truth; listed, it is read, refused by name, and skipped in place."""
    from landmarks.images import load_image

    for name in ["1.jpg", "3.jpg"]:
        assert cv2.imwrite(str(tmp_path / name), np.full((8, 8), 128, np.uint8))
    (tmp_path / "2.jpg").symlink_to(tmp_path / "gone" / "2.jpg")
    (tmp_path / "4.jpg").symlink_to(tmp_path / "5.jpg")      # a loop of links
    (tmp_path / "5.jpg").symlink_to(tmp_path / "4.jpg")
    assert [p.name for p in list_images(tmp_path)] == ["1.jpg", "2.jpg", "3.jpg", "4.jpg", "5.jpg"]
    for name in ["2.jpg", "4.jpg"]:
        with pytest.raises(InvalidImageError, match=re.escape(str(tmp_path / name))):
            load_image(tmp_path / name)


def test_list_images_names_a_missing_folder_and_a_file(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        list_images(tmp_path / "nowhere")
    (tmp_path / "a.jpg").write_bytes(b"x")
    with pytest.raises(NotADirectoryError, match="a.jpg is a file"):
        list_images(tmp_path / "a.jpg")


def test_db_add_and_eval_list_a_folder_the_same_way(tmp_path: Path):
    """One listing for every command: db add's keys come in the order eval and loops read frames."""
    from eval.datasets import list_images as eval_list_images
    from landmarks.cli import _image_files

    for name in ["10.png", "9.png", "._9.png"]:
        assert cv2.imwrite(str(tmp_path / name), np.zeros((8, 8), np.uint8))
    assert _image_files([str(tmp_path)]) == eval_list_images(tmp_path) == [tmp_path / "9.png", tmp_path / "10.png"]


CRAFTED_HEADERS = {   # name -> (header bytes, the (width, height, channels, bytes per sample) declared)
    "TIFF little-endian": (tiff_declaring("<", 14000, 14000, 16, 4), (14000, 14000, 4, 2)),
    "TIFF big-endian": (tiff_declaring(">", 14000, 14000, 16, 4), (14000, 14000, 4, 2)),
    "BigTIFF": (tiff_declaring("<", 14000, 14000, 16, 4, big=True), (14000, 14000, 4, 2)),
    "TIFF gray, bits inline": (tiff_declaring(">", 30000, 20000, 8, 1), (30000, 20000, 1, 1)),
    "BMP info header": (bmp_declaring(20000, -15000, 32), (20000, 15000, 4, 1)),
    "BMP core header": (bmp_declaring(65535, 65535, 24, core=True), (65535, 65535, 3, 1)),
    "WebP lossy": (webp_declaring(b"VP8 ", 16383, 16383), (16383, 16383, 4, 1)),
    "WebP lossless": (webp_declaring(b"VP8L", 16383, 16383), (16383, 16383, 4, 1)),
    "WebP extended": (webp_declaring(b"VP8X", 100000, 3000), (100000, 3000, 4, 1)),
}


@pytest.mark.parametrize("name", list(CRAFTED_HEADERS))
def test_crafted_headers_are_read_and_refused_before_decoding(name, monkeypatch):
    """A 14000^2 16-bit RGBA TIFF peaked at 3.3 GB when decoded before the size check; these
    few-byte headers must be refused from the header alone (decoding would fail the test)."""
    from landmarks import images

    data, size = CRAFTED_HEADERS[name]
    assert images.declared_size(data) == size
    monkeypatch.setattr(images.cv2, "imdecode", lambda *a: pytest.fail("decoded before checking the header"))
    with pytest.raises(images.InvalidImageError, match="exceed"):
        images.decode_image(data, "bomb")


@pytest.mark.parametrize("suffix, shape, dtype, params", [
    (".tif", (17, 23, 3), np.uint8, []), (".tif", (17, 23), np.uint16, []), (".tif", (17, 23, 4), np.uint16, []),
    (".bmp", (17, 23, 3), np.uint8, []), (".bmp", (17, 23, 4), np.uint8, []),
    (".webp", (17, 23, 3), np.uint8, [cv2.IMWRITE_WEBP_QUALITY, 80]), (".webp", (17, 23, 4), np.uint8, [])])
def test_header_sizes_agree_with_what_opencv_decodes(suffix, shape, dtype, params):
    """The header readers against OpenCV's own files: the same width and height, and no fewer
    bytes per pixel than the decoded image has (so the cap is never under-counted)."""
    from landmarks.images import declared_size

    data = cv2.imencode(suffix, np.zeros(shape, dtype), params)[1].tobytes()
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    width, height, channels, sample_bytes = declared_size(data)
    assert (height, width) == decoded.shape[:2]
    assert channels * sample_bytes >= (decoded.shape[2] if decoded.ndim == 3 else 1) * decoded.itemsize


GP_FRAME = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "GardensPoint" / "day_left" / "Image000.jpg"
needs_gp_frame = pytest.mark.skipif(not GP_FRAME.is_file(), reason=f"no Gardens Point frame at {GP_FRAME}")


@needs_gp_frame
def test_a_truncated_jpeg_is_refused_naming_the_file(tmp_path: Path, monkeypatch):
    from landmarks import InvalidImageError
    from landmarks.images import load_image

    data = GP_FRAME.read_bytes()
    half = tmp_path / "half.jpg"
    half.write_bytes(data[: len(data) // 2])
    # OpenCV 4 (the project takes >= 4.8) decodes the half file, with only libjpeg's warning
    # "Premature end of JPEG file" and grey lower rows; OpenCV 5 refuses it. Refused either way:
    frame = cv2.imread(str(GP_FRAME), cv2.IMREAD_UNCHANGED)
    with monkeypatch.context() as m:
        m.setattr(cv2, "imdecode", lambda buf, flags: frame.copy())
        with pytest.raises(InvalidImageError, match=f"{half}: truncated or damaged JPEG"):
            load_image(half)
    with pytest.raises(InvalidImageError, match=f"{half}: truncated or damaged JPEG"):
        load_image(half)
    padded = tmp_path / "padded.jpg"   # bytes after the end-of-image marker are common and harmless,
    padded.write_bytes(data + bytes(200 * 1024) + b"trailer")   # however many (a motion photo's video)
    assert np.array_equal(load_image(padded), frame)
    # a thumbnail's end marker in the header (an APP1 segment, as EXIF holds one) does not make a
    # cut-off image whole
    app1 = b"\xff\xe1" + (2 + 6).to_bytes(2, "big") + b"\xff\xd8\xff\xd9\x00\x00"
    thumbed = tmp_path / "thumbed.jpg"
    thumbed.write_bytes(data[:2] + app1 + data[2: len(data) // 2])
    with monkeypatch.context() as m:
        m.setattr(cv2, "imdecode", lambda buf, flags: frame.copy())
        with pytest.raises(InvalidImageError, match="thumbed.jpg: truncated or damaged JPEG"):
            load_image(thumbed)
    whole = tmp_path / "whole.jpg"
    whole.write_bytes(data[:2] + app1 + data[2:])
    assert np.array_equal(load_image(whole), frame)
