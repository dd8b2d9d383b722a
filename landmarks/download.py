"""Download and unpack files (datasets, model files) so that a failure never leaves a trap behind.

The rules this module keeps:

* a file at ``dest`` is always complete: bytes go to ``dest + ".part"`` first, the checksum is
  verified on the partial file, and only then is it renamed onto ``dest`` with ``os.replace``
  (atomic on one file system). A leftover ``.part`` is never trusted and never resumed;
* every failure removes what it half-wrote and raises :class:`DownloadError`, whose message says
  what was being fetched, from where, and where the user can put the file by hand — so a machine
  without internet gets an actionable message rather than a traceback from ``urllib``;
* archives are checked member by member *before* anything is written (no absolute paths, no
  ``..``, no links, no device files), extracted into a temporary folder inside the destination and
  only then moved into place.
"""
from __future__ import annotations

import hashlib
import http.client
import os
import shutil
import socket
import stat
import tarfile
import tempfile
import urllib.error
import urllib.request
import zipfile
import zlib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path, PureWindowsPath
from typing import BinaryIO

from tqdm import tqdm

CHUNK_SIZE = 1 << 20  # 1 MiB: large enough to be fast, small enough for a smooth progress bar
DEFAULT_TIMEOUT_S = 30.0
SUPPORTED_DIGESTS = ("sha256", "md5")

# (path components, is a folder, opens the member's bytes): one archive member, zip or tar alike
ArchiveEntry = tuple[tuple[str, ...], bool, Callable[[], BinaryIO]]


class DownloadError(RuntimeError):
    """A file could not be fetched (or verified, or unpacked).

    The message always names *what* was being fetched, *from where*, and *where the user can put
    the file by hand* instead, because the usual reader is someone on an offline machine.
    """

    def __init__(self, what: str, source: str, manual_path: str | os.PathLike, reason: str,
                 hint: str | None = None):
        self.what = what
        self.source = source
        self.manual_path = Path(manual_path)
        self.reason = reason
        self.hint = hint
        lines = [f"Could not fetch {what} from {source}: {reason}",
                 f"To provide it by hand, put it at: {self.manual_path}"]
        if hint:
            lines.append(hint)
        super().__init__("\n".join(lines))


class UnsafeArchiveError(DownloadError, ValueError):
    """An archive member would escape the destination folder or is not a plain file/folder.

    A ``ValueError`` too, since the archive content (not the network) is what is wrong.
    """

    def __init__(self, archive: str | os.PathLike, dest_dir: str | os.PathLike, reason: str):
        super().__init__(
            what=f"the contents of {Path(archive).name}", source=str(archive),
            manual_path=dest_dir, reason=f"refusing to extract: {reason}",
            hint="Nothing was extracted. Inspect the archive; unpack it by hand if you trust it.")


# ----------------------------------------------------------------------------------------------
# checksums


def parse_checksum(expected: str) -> tuple[str, str]:
    """Split ``"sha256:<hex>"`` / ``"md5:<hex>"`` into (algorithm, lower-case hex digest).

    A malformed string is a programming error, so it raises ``ValueError`` before any network
    traffic rather than a DownloadError after it.
    """
    algorithm, sep, digest = expected.partition(":")
    algorithm, digest = algorithm.strip().lower(), digest.strip().lower()
    if not sep or algorithm not in SUPPORTED_DIGESTS:
        raise ValueError(f"checksum must look like 'sha256:<hex>' or 'md5:<hex>', got {expected!r}")
    expected_len = hashlib.new(algorithm).digest_size * 2
    if len(digest) != expected_len or any(c not in "0123456789abcdef" for c in digest):
        raise ValueError(f"{algorithm} checksum must be {expected_len} hex digits, "
                         f"got {expected!r}")
    return algorithm, digest


def file_digest(path: str | os.PathLike, algorithm: str) -> str:
    """Hex digest of a file, read in chunks so large archives do not fill memory."""
    h = hashlib.new(algorithm)
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(CHUNK_SIZE), b""):
            h.update(chunk)
    return h.hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    """SHA-256 of a file as lower-case hex (handy to print a checksum to paste into a constant)."""
    return file_digest(path, "sha256")


def verify_checksum(path: str | os.PathLike, expected: str) -> None:
    """Raise DownloadError naming the file, the expected and the actual digest if they differ."""
    algorithm, digest = parse_checksum(expected)
    actual = file_digest(path, algorithm)
    if actual != digest:
        raise DownloadError(
            what=Path(path).name, source=str(path), manual_path=path,
            reason=f"{algorithm} checksum mismatch for {path}: expected {digest}, got {actual}")


def checksum_matches(path: Path, expected: str) -> bool:
    try:
        verify_checksum(path, expected)
    except DownloadError:
        return False
    return True


# ----------------------------------------------------------------------------------------------
# download


def partial_path(dest: Path) -> Path:
    """Where the bytes of ``dest`` live while they are still arriving."""
    return dest.with_name(dest.name + ".part")


def _remove_quietly(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def _describe_network_error(url: str, err: BaseException) -> str:
    """One line a user can act on; offline machines are the common case, so say so."""
    if isinstance(err, urllib.error.HTTPError):
        return f"{url} answered HTTP {err.code} {err.reason}"
    if isinstance(err, (socket.timeout, TimeoutError)):
        return f"{url} timed out (are you offline or behind a firewall?)"
    if isinstance(err, urllib.error.URLError):
        return f"could not reach {url} ({err.reason}); are you offline?"
    if isinstance(err, (http.client.HTTPException, ConnectionError)):
        return f"the connection to {url} broke off ({err!r})"
    return f"{url}: {err}"


def _stream_to_file(response: BinaryIO, out: BinaryIO, total: int | None, label: str,
                    progress: bool) -> int:
    written = 0
    with tqdm(total=total, unit="B", unit_scale=True, unit_divisor=1024, desc=label,
              disable=not progress, leave=False) as bar:
        for chunk in iter(lambda: response.read(CHUNK_SIZE), b""):
            out.write(chunk)
            written += len(chunk)
            bar.update(len(chunk))
    return written


def _fetch_one(url: str, part: Path, timeout: float, progress: bool) -> None:
    """Copy ``url`` into ``part``; raise ``OSError``/``HTTPException`` on any failure."""
    with urllib.request.urlopen(url, timeout=timeout) as response:
        length = response.headers.get("Content-Length")
        total = int(length) if length and length.isdigit() else None
        with open(part, "wb") as out:
            label = part.name.removesuffix(".part")
            written = _stream_to_file(response, out, total, label, progress)
            out.flush()
            os.fsync(out.fileno())
    if total is not None and written != total:
        raise http.client.IncompleteRead(b"", total - written)


def _as_url_list(url: str | Sequence[str]) -> list[str]:
    urls = [url] if isinstance(url, str) else list(url)
    if not urls:
        raise ValueError("download() needs at least one URL")
    return urls


def download(url: str | Sequence[str], dest: str | os.PathLike, checksum: str | None = None,
             progress: bool = True, timeout: float = DEFAULT_TIMEOUT_S) -> Path:
    """Fetch ``url`` (or the first working URL of a mirror list) to ``dest`` and return ``dest``.

    An existing ``dest`` is returned untouched when it matches ``checksum`` — or when no checksum
    is given, since ``dest`` only ever appears complete (atomic rename, or put there by the user).
    A ``dest`` with the wrong checksum is fetched again. A mirror that fails or serves the wrong
    bytes is skipped; if all fail, DownloadError lists each mirror's reason.
    """
    urls = _as_url_list(url)
    dest = Path(dest)
    if checksum is not None:
        parse_checksum(checksum)  # fail on a malformed constant before touching the network
    if dest.is_file() and (checksum is None or checksum_matches(dest, checksum)):
        return dest

    dest.parent.mkdir(parents=True, exist_ok=True)
    part = partial_path(dest)
    failures: list[str] = []
    for candidate in urls:
        _remove_quietly(part)  # never resume or trust leftovers
        try:
            _fetch_one(candidate, part, timeout, progress)
            if checksum is not None:
                verify_checksum(part, checksum)
        except DownloadError as err:
            failures.append(f"{candidate}: {err.reason}")
        except (OSError, http.client.HTTPException, ValueError) as err:
            failures.append(_describe_network_error(candidate, err))
        else:
            os.replace(part, dest)
            return dest
        finally:
            _remove_quietly(part)  # a no-op after the successful rename
    raise DownloadError(what=dest.name, source=" or ".join(urls), manual_path=dest,
                        reason="; ".join(failures))


# ----------------------------------------------------------------------------------------------
# safe extraction


def _unsafe_name_reason(name: str) -> str | None:
    """Why an archive member name could land outside the destination, or None if it cannot."""
    if name.startswith(("/", "\\")) or PureWindowsPath(name).drive:
        return f"member {name!r} has an absolute path"
    parts = name.replace("\\", "/").split("/")
    if ".." in parts:
        return f"member {name!r} contains a '..' component"
    return None


def _zip_member_reason(info: zipfile.ZipInfo) -> str | None:
    reason = _unsafe_name_reason(info.filename)
    if reason:
        return reason
    mode = info.external_attr >> 16  # unix st_mode, when the zip was made on unix
    if stat.S_ISLNK(mode):
        return f"member {info.filename!r} is a symbolic link"
    if mode and stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):
        return f"member {info.filename!r} is not a regular file or folder"
    return None


def _tar_member_reason(member: tarfile.TarInfo) -> str | None:
    reason = _unsafe_name_reason(member.name)
    if reason:
        return reason
    if member.issym():
        return f"member {member.name!r} is a symbolic link (to {member.linkname!r})"
    if member.islnk():
        return f"member {member.name!r} is a hard link (to {member.linkname!r})"
    if member.isdev():
        return f"member {member.name!r} is a device file or FIFO"
    if not (member.isfile() or member.isdir()):
        return f"member {member.name!r} is not a regular file or folder"
    return None


def _relative_parts(name: str) -> tuple[str, ...]:
    """Path components of a checked member name, without empty and '.' components."""
    return tuple(p for p in name.replace("\\", "/").split("/") if p not in ("", "."))


def _zip_entries(zf: zipfile.ZipFile) -> Iterator[ArchiveEntry]:
    for info in zf.infolist():
        yield _relative_parts(info.filename), info.is_dir(), (lambda i=info: zf.open(i))


def _tar_entries(tf: tarfile.TarFile) -> Iterator[ArchiveEntry]:
    for member in tf.getmembers():
        yield _relative_parts(member.name), member.isdir(), (lambda m=member: tf.extractfile(m))


def _write_entries(entries: Iterator[ArchiveEntry], root: Path) -> None:
    """Create folders and copy files below ``root``; names were checked already."""
    for parts, is_dir, open_member in entries:
        if not parts:
            continue
        target = root.joinpath(*parts)
        if not target.resolve().is_relative_to(root.resolve()):  # belt and braces
            raise ValueError(f"{'/'.join(parts)!r} would land outside {root}")
        if is_dir:
            target.mkdir(parents=True, exist_ok=True)
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        with open_member() as src, open(target, "wb") as out:
            shutil.copyfileobj(src, out, CHUNK_SIZE)


def _check_and_write(archive: Path, dest_dir: Path, staging: Path) -> None:
    """Open the archive, check every member, then write them all into ``staging``."""
    if zipfile.is_zipfile(archive):
        with zipfile.ZipFile(archive) as zf:
            reasons = [_zip_member_reason(info) for info in zf.infolist()]
            _raise_first(archive, dest_dir, reasons)
            _write_entries(_zip_entries(zf), staging)
    elif tarfile.is_tarfile(archive):
        with tarfile.open(archive, "r:*") as tf:
            reasons = [_tar_member_reason(member) for member in tf.getmembers()]
            # tarfile stops reading at the tar end marker, before the gzip/bz2/xz trailer, so
            # the stream's checksum was never checked: read it to its end first
            while tf.fileobj.read(1 << 20):
                pass
            _raise_first(archive, dest_dir, reasons)
            _write_entries(_tar_entries(tf), staging)
    else:
        raise DownloadError(what=f"the contents of {archive.name}", source=str(archive),
                            manual_path=dest_dir,
                            reason="not a zip or tar archive (a truncated or wrong download?)")


def _raise_first(archive: Path, dest_dir: Path, reasons: list[str | None]) -> None:
    bad = [r for r in reasons if r]
    if bad:
        more = f" (and {len(bad) - 1} more unsafe members)" if len(bad) > 1 else ""
        raise UnsafeArchiveError(archive, dest_dir, bad[0] + more)


def _move_into_place(staging: Path, dest_dir: Path, archive: Path) -> list[Path]:
    """Move each top-level entry of ``staging`` into ``dest_dir``, refusing to overwrite."""
    tops = sorted(staging.iterdir())
    clashes = [p.name for p in tops if (dest_dir / p.name).exists()]
    if clashes:
        raise DownloadError(what=f"the contents of {archive.name}", source=str(archive),
                            manual_path=dest_dir,
                            reason=f"{', '.join(clashes)} already exist(s) in {dest_dir}; "
                                   "remove it first to extract again")
    files: list[Path] = []
    for top in tops:
        final = dest_dir / top.name
        os.replace(top, final)
        if final.is_file():
            files.append(final)
        else:
            files.extend(p for p in final.rglob("*") if p.is_file())
    return sorted(files)


def safe_extract(archive: str | os.PathLike, dest_dir: str | os.PathLike) -> list[Path]:
    """Unpack a zip or tar(.gz/.bz2/.xz) archive into ``dest_dir``; return the extracted files.

    Every member is checked before anything is written, so one bad member at the very end still
    means nothing is extracted. Extraction goes to a hidden temporary folder inside ``dest_dir``
    (same file system, so the final moves are renames) which is deleted on any failure.
    Existing entries in ``dest_dir`` are never overwritten.
    """
    archive, dest_dir = Path(archive), Path(dest_dir)
    if not archive.is_file():
        raise DownloadError(what=f"the contents of {archive.name}", source=str(archive), manual_path=dest_dir,
                            reason=f"the archive {archive} does not exist or is not a file")
    dest_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".extracting-", dir=dest_dir))
    try:
        _check_and_write(archive, dest_dir, staging)
        return _move_into_place(staging, dest_dir, archive)
    except DownloadError:
        raise
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError, RuntimeError, NotImplementedError,
            zlib.error) as err:   # CRC errors, encrypted or unsupported members, file/folder clashes
        raise DownloadError(what=f"the contents of {archive.name}", source=str(archive),
                            manual_path=dest_dir, reason=f"corrupt archive ({err})") from err
    finally:
        shutil.rmtree(staging, ignore_errors=True)
