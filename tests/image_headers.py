"""Image headers as a decompression bomb carries them: a few bytes declaring a huge image and no
pixel data, for checks that must refuse a file from its header without decoding it."""
import struct


def tiff_declaring(order: str, width: int, height: int, bits: int, samples: int, big: bool = False) -> bytes:
    """A TIFF header and first IFD declaring width x height of ``samples`` ``bits``-bit samples,
    and no pixel data: the BitsPerSample values (SHORTs) lie past the IFD where they do not fit
    in an entry (classic TIFF with 2+ samples), so both layouts of a field are read."""
    mark = b"II" if order == "<" else b"MM"
    count_code, field_code = ("Q", "Q") if big else ("H", "I")
    field_size = struct.calcsize(field_code)
    ifd = 16 if big else 8
    entries = [(256, 4, 1, width), (257, 4, 1, height), (258, 3, samples, None), (277, 3, 1, samples)]
    bits_at = ifd + struct.calcsize(count_code) + len(entries) * (4 + 2 * field_size) + field_size
    body = b""
    for tag, kind, n, value in entries:
        if value is None:
            raw = struct.pack(f"{order}{n}H", *[bits] * n)
            field = raw.ljust(field_size, b"\0") if len(raw) <= field_size else struct.pack(order + field_code, bits_at)
        elif kind == 3:
            field = struct.pack(order + "H", value).ljust(field_size, b"\0")
        else:
            field = struct.pack(order + ("I" if not big else "Q"), value)
        body += struct.pack(order + "HH" + field_code, tag, kind, n) + field
    head = mark + (struct.pack(order + "HHHQ", 43, 8, 0, ifd) if big else struct.pack(order + "HI", 42, ifd))
    tail = struct.pack(order + field_code, 0) + struct.pack(f"{order}{samples}H", *[bits] * samples)
    return head + struct.pack(order + count_code, len(entries)) + body + tail


def bmp_declaring(width: int, height: int, bits: int, core: bool = False) -> bytes:
    """A BMP file header and a BITMAPINFOHEADER (or, with ``core``, a BITMAPCOREHEADER)."""
    dib = (struct.pack("<IHHHH", 12, width, height, 1, bits) if core
           else struct.pack("<IiiHHIIiiII", 40, width, height, 1, bits, 0, 0, 0, 0, 0, 0))
    return b"BM" + struct.pack("<IHHI", 14 + len(dib), 0, 0, 14 + len(dib)) + dib


def webp_declaring(chunk: bytes, width: int, height: int) -> bytes:
    """A RIFF WEBP file whose first chunk (VP8, VP8L or VP8X) declares width x height."""
    if chunk == b"VP8 ":
        body = b"\0\0\0\x9d\x01\x2a" + width.to_bytes(2, "little") + height.to_bytes(2, "little")
    elif chunk == b"VP8L":
        body = b"\x2f" + ((width - 1) | (height - 1) << 14).to_bytes(4, "little")
    else:
        body = b"\x10\0\0\0" + (width - 1).to_bytes(3, "little") + (height - 1).to_bytes(3, "little")
    body = body.ljust(16, b"\0")
    return b"RIFF" + (4 + 8 + len(body)).to_bytes(4, "little") + b"WEBP" + chunk + len(body).to_bytes(4, "little") + body
