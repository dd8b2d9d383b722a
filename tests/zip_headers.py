"""Zips as other tools write them: Python's zipfile can write neither an encrypted member nor
compression method 99 (WinZip AES), so tests patch the headers of a zip it wrote."""
import zipfile
from pathlib import Path

# (local header, central directory header) offsets of a member's general-purpose flags and
# compression method, from each header's signature (APPNOTE.TXT 4.3.7 and 4.3.12)
ZIP_FIELD_OFFSETS = {"flags": (6, 8), "method": (8, 10)}
ENCRYPTED_FLAG = 0x1
WINZIP_AES_METHOD = 99


def set_zip_field(archive: Path, member: str, field: str, value: int) -> None:
    """Overwrite one 2-byte field of ``member`` in both of its headers."""
    with zipfile.ZipFile(archive) as zf:
        local = zf.getinfo(member).header_offset
    data = bytearray(archive.read_bytes())
    central = data.rindex(member.encode()) - 46   # the name follows the 46-byte central header
    assert data[central:central + 4] == b"PK\x01\x02" and data[local:local + 4] == b"PK\x03\x04"
    for start, offset in zip((local, central), ZIP_FIELD_OFFSETS[field]):
        data[start + offset:start + offset + 2] = value.to_bytes(2, "little")
    archive.write_bytes(bytes(data))
