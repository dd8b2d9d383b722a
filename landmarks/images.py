"""Reading image files into the arrays the pipeline accepts, with one documented error type."""
from __future__ import annotations

import os
import re
import struct
from pathlib import Path

import cv2
import numpy as np

from calc_core.data import IMAGE_SUFFIXES
from calc_core.files import unreadable_reason
from calc_core.preprocess import InvalidImageError, to_uint8

MAX_PIXELS = 200_000_000  # refuse absurd sizes (decompression bombs); calc_core sets OpenCV's own cap
MAX_FILE_BYTES = 512 * 2**20   # no image file of a camera comes near this
# decoded size cap: a 200-megapixel 8-bit BGRA frame is 800 MB, while a 14000 x 14000 16-bit RGBA
# PNG (196 MP, under MAX_PIXELS) would take 1.6 GB, and more again in the conversion to 8 bits
MAX_DECODED_BYTES = 2**30
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_CHANNELS = {0: 1, 2: 3, 3: 4, 4: 2, 6: 4}   # by colour type; a palette may expand to BGRA


def _png_size(data: bytes) -> tuple[int, int, int, int] | None:
    if data[:8] != PNG_SIGNATURE or data[12:16] != b"IHDR" or len(data) < 26:
        return None
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    return width, height, PNG_CHANNELS.get(colour, 4), 2 if depth == 16 else 1


def _jpeg_size(data: bytes) -> tuple[int, int, int, int] | None:
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 4 <= len(data) and data[i] == 0xFF:   # JPEG markers up to the first frame header (SOFn)
        marker = data[i + 1]
        if marker == 0xFF:   # a fill byte
            i += 1
        elif marker == 0x01 or 0xD0 <= marker <= 0xD7:   # TEM, RSTn: markers without a length
            i += 2
        elif 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):   # SOFn, not DHT/JPG/DAC
            if i + 10 > len(data):
                return None
            precision, height, width, channels = struct.unpack(">BHHB", data[i + 4:i + 10])
            return width, height, channels, 2 if precision > 8 else 1
        elif marker in (0xD9, 0xDA):   # end of image or start of scan before any frame header
            return None
        else:
            i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    return None


# TIFF field types that hold the integers read here: BYTE, SHORT, LONG, LONG8 -> struct code
TIFF_INTEGER_TYPES = {1: "B", 3: "H", 4: "I", 16: "Q"}
TIFF_PALETTE = 3   # PhotometricInterpretation of a palette image, which OpenCV expands to BGR


def _tiff_size(data: bytes) -> tuple[int, int, int, int] | None:
    """The first IFD's ImageWidth (256), ImageLength (257), BitsPerSample (258, the largest),
    SamplesPerPixel (277) and PhotometricInterpretation (262): the page OpenCV decodes. Classic
    TIFF and BigTIFF, either byte order; None where a field is missing or out of the data."""
    order = {b"II": "<", b"MM": ">"}.get(data[:2])
    if order is None or len(data) < 16:
        return None
    version = struct.unpack(order + "H", data[2:4])[0]
    if version == 42:      # entry: tag, type, count (4 bytes), value or offset (4 bytes)
        ifd, count_code, field_code = struct.unpack(order + "I", data[4:8])[0], "H", "I"
    elif version == 43:    # BigTIFF: 8-byte entry counts, counts and offsets
        ifd, count_code, field_code = struct.unpack(order + "Q", data[8:16])[0], "Q", "Q"
    else:
        return None
    count_bytes, field_size = struct.calcsize(count_code), struct.calcsize(field_code)
    entry_size = 4 + 2 * field_size
    if ifd + count_bytes > len(data):
        return None
    n_entries = struct.unpack(order + count_code, data[ifd:ifd + count_bytes])[0]
    fields = {}
    for k in range(min(n_entries, 4096)):
        at = ifd + count_bytes + k * entry_size
        if at + entry_size > len(data):
            return None
        tag, kind = struct.unpack(order + "HH", data[at:at + 4])
        n = struct.unpack(order + field_code, data[at + 4:at + 4 + field_size])[0]
        code = TIFF_INTEGER_TYPES.get(kind)
        if tag not in (256, 257, 258, 262, 277) or code is None or not 0 < n <= 64:
            continue
        values_at = at + 4 + field_size
        size = n * struct.calcsize(code)
        if size > field_size:   # the values are elsewhere; the field holds their offset
            values_at = struct.unpack(order + field_code, data[values_at:values_at + field_size])[0]
        if values_at + size > len(data):
            return None
        fields[tag] = struct.unpack(f"{order}{n}{code}", data[values_at:values_at + size])
    if 256 not in fields or 257 not in fields:
        return None
    samples = fields.get(277, (1,))[0]
    channels = max(samples, 4) if fields.get(262, (0,))[0] == TIFF_PALETTE else samples
    bits = max(fields.get(258, (1,)))
    return fields[256][0], fields[257][0], max(channels, 1), max(1, -(-bits // 8))


def _bmp_size(data: bytes) -> tuple[int, int, int, int] | None:
    """BITMAPCOREHEADER (12 bytes) or BITMAPINFOHEADER and its successors (40+): OpenCV decodes
    to BGR, or BGRA from 32 bits per pixel; a negative height means top-down rows."""
    if data[:2] != b"BM" or len(data) < 26:
        return None
    header_size = struct.unpack("<I", data[14:18])[0]
    if header_size == 12:
        width, height, _, bits = struct.unpack("<HHHH", data[18:26])
    elif header_size >= 40 and len(data) >= 30:
        width, height, _, bits = struct.unpack("<iiHH", data[18:30])
    else:
        return None
    return abs(width), abs(height), 4 if bits == 32 else 3, 1


def _webp_size(data: bytes) -> tuple[int, int, int, int] | None:
    """The first chunk of a RIFF WEBP file: lossy VP8 (14-bit sizes after the start code),
    lossless VP8L (14-bit sizes minus one) or extended VP8X (24-bit canvas sizes minus one).
    Counted as BGRA, since OpenCV keeps an alpha channel where there is one."""
    if data[:4] != b"RIFF" or data[8:12] != b"WEBP" or len(data) < 30:
        return None
    chunk, body = data[12:16], data[20:]
    if chunk == b"VP8 " and body[3:6] == b"\x9d\x01\x2a":
        width, height = struct.unpack("<HH", body[6:10])
        return width & 0x3FFF, height & 0x3FFF, 4, 1
    if chunk == b"VP8L" and body[0] == 0x2F:
        bits = int.from_bytes(body[1:5], "little")
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1, 4, 1
    if chunk == b"VP8X":
        return int.from_bytes(body[4:7], "little") + 1, int.from_bytes(body[7:10], "little") + 1, 4, 1
    return None


HEADER_READERS = (_png_size, _jpeg_size, _tiff_size, _bmp_size, _webp_size)


def declared_size(data: bytes) -> tuple[int, int, int, int] | None:
    """(width, height, channels, bytes per sample) that a PNG, JPEG, TIFF, BMP or WebP header
    declares, or None (another format, or no usable header found): read before decoding, because
    OpenCV's own pixel cap (calc_core sets it) is ignored when the application imported cv2 first,
    and OpenCV offers no way to read an image's size from memory without decoding it."""
    for read in HEADER_READERS:
        if (size := read(data)) is not None:
            return size
    return None


def check_image_size(name: str, width: int, height: int, channels: int, sample_bytes: int) -> None:
    """InvalidImageError naming ``name`` for more than MAX_PIXELS pixels or MAX_DECODED_BYTES bytes."""
    if width * height > MAX_PIXELS:
        raise InvalidImageError(f"{name}: {width}x{height} pixels exceeds the {MAX_PIXELS:,} limit")
    if width * height * channels * sample_bytes > MAX_DECODED_BYTES:
        raise InvalidImageError(f"{name}: {width}x{height} pixels of {channels} {8 * sample_bytes}-bit channels "
                                f"exceed the {MAX_DECODED_BYTES:,}-byte limit of a decoded image")


def _jpeg_has_end(data: bytes) -> bool:
    """Whether a JPEG's image data reaches its end-of-image marker. libjpeg decodes a cut-off file
    with only a warning (grey lower rows). The header segments are skipped by their lengths, since
    an EXIF thumbnail inside them has an end marker of its own; after the first scan's start the
    marker may sit anywhere, as data after it (padding, a motion photo's video) is common. A
    header this walk does not follow is left to the decoder."""
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return True
        marker = data[i + 1]
        if marker == 0xFF or marker == 0x01 or 0xD0 <= marker <= 0xD8:   # fill byte, markers without a length
            i += 1 if marker == 0xFF else 2
            continue
        if marker == 0xD9:
            return True
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if marker == 0xDA:   # start of scan: entropy-coded data, then (eventually) the end marker
            return data.find(b"\xff\xd9", i + 2 + length) != -1
        i += 2 + length
    return False


def decode_image(data: bytes, name: str = "image") -> np.ndarray:
    """Encoded bytes -> uint8 gray (H, W), BGR (H, W, 3) or BGRA (H, W, 4).

    16-bit images keep their top 8 bits; palette images arrive expanded to BGR(A).
    Raises InvalidImageError naming ``name`` for anything OpenCV cannot decode, and for a JPEG
    without its end-of-image marker (truncated), which OpenCV would decode.
    """
    if not data:
        raise InvalidImageError(f"{name}: empty file")
    declared = declared_size(data)
    if declared:   # formats without a parsed header rely on OpenCV's cap and the check after decoding
        check_image_size(name, *declared)
    if data[:2] == b"\xff\xd8" and not _jpeg_has_end(data):
        raise InvalidImageError(f"{name}: truncated or damaged JPEG (no end-of-image marker)")
    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        image = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise InvalidImageError(f"{name}: cannot decode image ({exc.msg.strip() if hasattr(exc, 'msg') else exc})") from None
    if image is None or image.size == 0:
        raise InvalidImageError(f"{name}: not a readable image (unknown format, truncated or corrupt)")
    check_image_size(name, image.shape[1], image.shape[0], image.shape[2] if image.ndim == 3 else 1, image.itemsize)
    if image.ndim == 3 and image.shape[2] == 2:  # gray + alpha
        image = image[:, :, 0]
    return to_uint8(image, name)


def load_image(path: str | Path) -> np.ndarray:
    """Read an image file; raises InvalidImageError naming the file when it is missing or bad."""
    path = Path(path)
    try:
        problem = unreadable_reason(path, MAX_FILE_BYTES)
        if problem:
            raise InvalidImageError(f"{path}: {problem}")
        data = path.read_bytes()
    except OSError as exc:
        raise InvalidImageError(f"{path}: cannot read file ({exc.strerror or exc})") from None
    return decode_image(data, str(path))


def natural_key(name: str | os.PathLike) -> tuple:
    """Sort key that orders digit runs by value, so "img2" < "img10" (case-insensitive).

    Splitting on digit runs always yields text at even and numbers at odd positions, so keys of
    different names compare element by element without mixing str and int.
    """
    text = str(name)
    parts = re.split(r"(\d+)", text)
    return tuple(int(p) if i % 2 else p.casefold() for i, p in enumerate(parts)), text


def list_images(directory: str | os.PathLike) -> list[Path]:
    """Image files directly in ``directory``, in natural order ("2.jpg" before "10.jpg"): the
    order of a camera's frames, used by ``db add``, ``loops`` and every evaluation set.

    Hidden files are skipped: archives made on macOS carry "._name.jpg" metadata files that
    would otherwise shift every index by one. Every other entry with an image suffix but a folder
    is listed, a dangling link too: reading it then fails and names it, and the frames after it
    keep their places.
    """
    directory = Path(directory)
    if not directory.is_dir():
        if directory.exists():
            raise NotADirectoryError(f"expected a folder of images, but {directory} is a file")
        raise FileNotFoundError(f"image folder {directory} does not exist")
    images = [p for p in directory.iterdir()
              if not p.is_dir() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")]
    return sorted(images, key=lambda p: natural_key(p.name))


def subfolder_note(directory: str | os.PathLike) -> str:
    """The clause to add to "holds no images" for a folder that holds folders (list_images does
    not look one level down, which is where such a folder's images may be), else ""."""
    directory = Path(directory)
    below = directory.is_dir() and any(p.is_dir() for p in directory.iterdir())
    return "; its subfolders are not searched" if below else ""
