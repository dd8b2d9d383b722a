"""Download and unpack files (datasets, model files) so that a failure never leaves a trap behind.

pooch does the transfer and the checksum (sha256 or md5): it writes to a temporary file and moves
it into place only once the checksum matches. Around it this module keeps these rules:

* a file at ``dest`` is always complete: pooch downloads inside ``dest + ".part"`` (a folder) and
  the verified file is then renamed onto ``dest`` with ``os.replace`` (atomic on one file
  system). A leftover ``.part`` is never trusted and never resumed, only deleted;
* mirrors are tried in turn; every failure removes what it half-wrote (folders it created
  included) and raises :class:`DownloadError`, whose message says what was being fetched, from
  where, and where the user can put the file by hand — so a machine without internet gets an
  actionable line rather than a traceback from ``requests``;
* ``file://`` URLs (a mirror on a local disk or share) work too, which pooch does not offer;
* archives are checked member by member *before* anything is written (no absolute paths, no
  ``..``, no links or device files, no member that is both a file and a folder, nothing
  encrypted or unreadable), extracted into a temporary folder inside the destination and only
  then moved into place. pooch's Unzip/Untar check none of this, so :func:`safe_extract` is ours.
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shutil
import stat
import sys
import tarfile
import tempfile
import urllib.parse
import urllib.request
import zipfile
import zlib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path, PureWindowsPath
from typing import BinaryIO

import platformdirs
import pooch
import requests

CHUNK_SIZE = 1 << 20  # 1 MiB: large enough to be fast, small enough for a smooth progress bar
DEFAULT_TIMEOUT_S = 30.0
SUPPORTED_DIGESTS = ("sha256", "md5")
# what zipfile can decompress; anything else (99 is WinZip's AES encryption) fails mid-extraction
READABLE_ZIP_METHODS = frozenset({zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2,
                                  zipfile.ZIP_LZMA})

# (path components, is a folder, opens the member's bytes): one archive member, zip or tar alike
ArchiveEntry = tuple[tuple[str, ...], bool, Callable[[], BinaryIO]]


NO_DOWNLOAD_ENV = "LANDMARKS_NO_DOWNLOAD"   # "1"/"true"/"yes"/"on": fetch nothing, whatever the command


def downloads_vetoed() -> bool:
    """Whether $LANDMARKS_NO_DOWNLOAD forbids every download (datasets and model files alike)."""
    return os.environ.get(NO_DOWNLOAD_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def user_cache_dir() -> Path:
    """The per-user cache for what is fetched once (datasets, BING models, vocabularies):
    ``$XDG_CACHE_HOME/landmarks`` where that is set, else the operating system's place for it
    (platformdirs: ``~/.cache/landmarks`` on Linux), or ``~/.cache/landmarks`` on other systems
    while that still holds what earlier versions fetched there. Not created here."""
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    if os.path.isabs(xdg):  # honoured on every OS, as before; relative values are invalid (XDG spec)
        return Path(xdg) / "landmarks"
    legacy = Path.home() / ".cache" / "landmarks"   # where every OS cached before platformdirs
    native = platformdirs.user_cache_path("landmarks", appauthor=False)
    return legacy if legacy.is_dir() and not native.is_dir() else native


def one_line(text: str) -> str:
    """``text`` with its line breaks turned into "; ": a CLI prints an error as one ``error:``
    line, and a reason quoted from an exception may span several."""
    return "; ".join(line.strip() for line in str(text).splitlines() if line.strip())


class DownloadError(RuntimeError):
    """A file could not be fetched (or verified, or unpacked).

    The message always names *what* was being fetched, *from where*, and *where the user can put
    the file by hand* instead, because the usual reader is someone on an offline machine; all on
    one line, as the CLI prints one ``error:`` line.
    """

    def __init__(self, what: str, source: str, manual_path: str | os.PathLike, reason: str,
                 hint: str | None = None):
        self.what = what
        self.source = source
        self.manual_path = Path(manual_path)
        self.reason = reason
        self.hint = hint
        self.failure = one_line(f"could not fetch {what} from {source}: {reason}")
        parts = [self.failure, f"put it by hand at {self.manual_path}"]
        if hint:
            parts.append(hint)
        super().__init__(one_line("; ".join(parts)))


class UnsafeArchiveError(DownloadError, ValueError):
    """An archive member that cannot be extracted safely: it would escape the destination folder,
    is not a plain file/folder, is both a file and a folder, or cannot be read (encrypted, an
    unknown compression method). Raised before anything is written.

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


def sha256_file(path: str | os.PathLike) -> str:
    """SHA-256 of a file as lower-case hex (handy to print a checksum to paste into a constant)."""
    return pooch.file_hash(str(path), alg="sha256")


def verify_checksum(path: str | os.PathLike, expected: str) -> None:
    """Raise DownloadError naming the file, the expected and the actual digest if they differ."""
    algorithm, digest = parse_checksum(expected)
    actual = pooch.file_hash(str(path), alg=algorithm)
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
    """Where the bytes of ``dest`` arrive: a folder pooch downloads into, so that an interrupted
    download leaves only this one name behind, which the next try deletes."""
    return dest.with_name(dest.name + ".part")


def _remove_quietly(path: Path) -> None:
    """Delete a file or folder if it is there (a ``.part`` of an older version is a file)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def missing_folders(folder: Path) -> list[Path]:
    """``folder`` and those of its parents that do not exist yet, deepest first."""
    missing = []
    while not folder.exists() and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    return missing


def remove_empty(folders: list[Path]) -> None:
    for folder in folders:  # deepest first; rmdir refuses a folder that holds anything
        with contextlib.suppress(OSError):
            folder.rmdir()


def _innermost_words(err: BaseException) -> str:
    """The words of the exception at the bottom of the chain: requests wraps e.g. "Connection
    refused" in three layers of pool and retry errors."""
    while err.__context__ is not None:
        err = err.__context__
    return getattr(err, "strerror", None) or str(err)


def _describe_failure(url: str, err: BaseException) -> str:
    """One line a user can act on; offline machines are the common case, so say so."""
    if isinstance(err, requests.HTTPError) and err.response is not None:
        return f"{url} answered HTTP {err.response.status_code} {err.response.reason}"
    if isinstance(err, requests.Timeout):
        return f"{url} timed out (are you offline or behind a firewall?)"
    if isinstance(err, requests.ConnectionError):
        return f"could not reach {url} ({_innermost_words(err)}: are you offline?)"
    if isinstance(err, requests.RequestException):  # a body cut short, a URL requests cannot use
        return f"{url}: {_innermost_words(err)}"
    if isinstance(err, ValueError):  # pooch's checksum check; its advice after the figures is not ours
        return f"{url}: checksum mismatch: {str(err).partition(' Deleted download')[0]}"
    return f"{url}: {err}"


def _copy_local_file(url: str, output_file: str, _pooch=None) -> None:
    """A pooch downloader for ``file://`` URLs, which pooch does not support itself."""
    shutil.copyfile(urllib.request.url2pathname(urllib.parse.urlparse(url).path), output_file)


def _downloader(url: str, timeout: float, progress: bool):
    if urllib.parse.urlparse(url).scheme == "file":
        return _copy_local_file
    # a bar only where someone watches: in a log file it would be a wall of carriage returns
    return pooch.HTTPDownloader(progressbar=progress and sys.stderr.isatty(), chunk_size=CHUNK_SIZE,
                                timeout=timeout)


@contextlib.contextmanager
def _pooch_quiet():
    """pooch logs "Downloading data from ... to file <the .part folder>" at INFO level to stderr;
    our own messages say what matters."""
    logger = pooch.get_logger()
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(level)


def _flush_to_disk(path: Path) -> None:
    """pooch does not fsync: without it a power cut after the rename could leave a
    complete-looking file of zeros at ``dest``."""
    with open(path, "r+b") as f:
        os.fsync(f.fileno())


def _fetch_verified(url: str, dest: Path, checksum: str | None, timeout: float, progress: bool) -> None:
    """Fetch ``url`` with pooch inside ``dest``'s ``.part`` folder, then rename it onto ``dest``.

    Raises ``OSError`` (requests' errors are OSErrors) or ``ValueError`` (checksum mismatch).
    """
    part = partial_path(dest)
    _remove_quietly(part)  # never resume or trust leftovers
    try:
        with _pooch_quiet():
            fetched = Path(pooch.retrieve(url, checksum, fname=dest.name, path=part,
                                          downloader=_downloader(url, timeout, progress)))
        _flush_to_disk(fetched)
        os.replace(fetched, dest)
    finally:
        _remove_quietly(part)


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
    bytes is skipped; if all fail, DownloadError lists each mirror's reason, and the folders made
    for ``dest`` are removed again. ``progress``: a progress bar, when stderr is a terminal.
    """
    urls = _as_url_list(url)
    dest = Path(dest)
    if checksum is not None:
        checksum = ":".join(parse_checksum(checksum))  # a malformed constant fails before the network
    if dest.is_file() and (checksum is None or checksum_matches(dest, checksum)):
        return dest

    made_for_dest = missing_folders(dest.parent)
    failures: list[str] = []
    for candidate in urls:
        try:
            _fetch_verified(candidate, dest, checksum, timeout, progress)
            return dest
        except (OSError, ValueError) as err:
            failures.append(_describe_failure(candidate, err))
    remove_empty(made_for_dest)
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
    if info.flag_bits & 0x1:  # general-purpose flag bit 0 (APPNOTE.TXT 4.4.4): zipfile needs a password
        return f"member {info.filename!r} is encrypted"
    if info.compress_type not in READABLE_ZIP_METHODS:
        return (f"member {info.filename!r} uses compression method {info.compress_type}"
                f"{' (WinZip AES encryption)' if info.compress_type == 99 else ''}, which cannot be read")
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


def _file_folder_clash(entries: list[ArchiveEntry]) -> str | None:
    """A name that one member makes a file and another a folder (``a`` and ``a/b.txt``): it cannot
    be extracted, and finding that out halfway would be an OSError."""
    files = {parts for parts, is_dir, _ in entries if parts and not is_dir}
    for parts, is_dir, _ in entries:
        folders = parts if is_dir else parts[:-1]
        clash = next((folders[:i] for i in range(1, len(folders) + 1) if folders[:i] in files), None)
        if clash:
            return (f"member {'/'.join(clash)!r} is a file, but member "
                    f"{'/'.join(parts) + ('/' if is_dir else '')!r} needs a folder of that name")
    return None


def _write_entries(entries: list[ArchiveEntry], root: Path) -> None:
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
            entries = list(_zip_entries(zf))
            _refuse_unsafe(archive, dest_dir, [_zip_member_reason(info) for info in zf.infolist()], entries)
            _write_entries(entries, staging)
    elif tarfile.is_tarfile(archive):
        with tarfile.open(archive, "r:*") as tf:
            entries = list(_tar_entries(tf))
            # tarfile stops reading at the tar end marker, before the gzip/bz2/xz trailer, so
            # the stream's checksum was never checked: read it to its end first
            while tf.fileobj.read(1 << 20):
                pass
            _refuse_unsafe(archive, dest_dir, [_tar_member_reason(m) for m in tf.getmembers()], entries)
            _write_entries(entries, staging)
    else:
        raise DownloadError(what=f"the contents of {archive.name}", source=str(archive),
                            manual_path=dest_dir,
                            reason="not a zip or tar archive (a truncated or wrong download?)")


def _refuse_unsafe(archive: Path, dest_dir: Path, member_reasons: list[str | None],
                   entries: list[ArchiveEntry]) -> None:
    """Raise UnsafeArchiveError naming the first bad member, if any (before anything is written)."""
    bad = [r for r in member_reasons + [_file_folder_clash(entries)] if r]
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
            zlib.error) as err:   # CRC errors, truncated streams: what no check before writing sees
        raise DownloadError(what=f"the contents of {archive.name}", source=str(archive),
                            manual_path=dest_dir, reason=f"corrupt archive ({err})") from err
    finally:
        shutil.rmtree(staging, ignore_errors=True)
