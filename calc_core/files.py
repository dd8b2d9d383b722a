"""Whether a path may be read whole: the one check every reader of user files makes first."""
from __future__ import annotations

import os
import stat
from pathlib import Path


def unreadable_reason(path: str | os.PathLike, max_bytes: int | None = None) -> str | None:
    """Why ``path`` must not be read into memory, or None when it may: "a folder", "not a regular
    file (a FIFO or device?)" (a FIFO would block forever, /dev/zero never end) or more than
    ``max_bytes``. A missing path raises the OSError of ``os.stat``."""
    st = os.stat(path)
    if stat.S_ISDIR(st.st_mode):
        return "a folder"
    if not stat.S_ISREG(st.st_mode):
        return "not a regular file (a FIFO or device?)"
    if max_bytes is not None and st.st_size > max_bytes:
        return f"{st.st_size:,} bytes, more than the {max_bytes:,}-byte limit"
    return None


def temp_path_beside(path: str | os.PathLike) -> Path:
    """A temp file for writing ``path`` then renaming it into place: in the same folder (a rename
    stays on one file system), named by this process (two runs never rename each other's
    half-written file) and ending as ``path`` does (np.savez, cv2.imwrite and matplotlib pick the
    format by it)."""
    path = Path(path)
    return path.with_name(f"{path.stem}.{os.getpid()}.tmp{path.suffix}")
