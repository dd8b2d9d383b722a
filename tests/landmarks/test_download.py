"""Tests for landmarks.download: everything is local (file:// URLs, a server on 127.0.0.1)."""
from __future__ import annotations

import hashlib
import http.server
import io
import stat
import sys
import tarfile
import threading
import time
import zipfile
from pathlib import Path

import pytest

from landmarks.download import (
    DownloadError,
    UnsafeArchiveError,
    download,
    partial_path,
    safe_extract,
    sha256_file,
    user_cache_dir,
    verify_checksum,
)
from zip_headers import ENCRYPTED_FLAG, WINZIP_AES_METHOD, set_zip_field

PAYLOAD = b"landmarks test payload\n" * 1000
UNREACHABLE = "http://127.0.0.1:9/nothing-listens-here.zip"  # port 9 (discard) is closed


def sha256_spec(data: bytes) -> str:
    return "sha256:" + hashlib.sha256(data).hexdigest()


def md5_spec(data: bytes) -> str:
    return "md5:" + hashlib.md5(data).hexdigest()


@pytest.fixture
def source_file(tmp_path: Path) -> Path:
    src = tmp_path / "served" / "payload.bin"
    src.parent.mkdir()
    src.write_bytes(PAYLOAD)
    return src


@pytest.fixture
def dest(tmp_path: Path) -> Path:
    return tmp_path / "downloads" / "payload.bin"


# ----------------------------------------------------------------------------------------------
# a tiny HTTP server in a thread


class _Handler(http.server.BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802 (http.server's naming)
        if self.path == "/payload.bin":
            self.send_response(200)
            self.send_header("Content-Length", str(len(PAYLOAD)))
            self.end_headers()
            self.wfile.write(PAYLOAD)
        elif self.path == "/truncated.bin":  # promises more bytes than it sends
            self.send_response(200)
            self.send_header("Content-Length", str(len(PAYLOAD) * 2))
            self.end_headers()
            self.wfile.write(PAYLOAD)
        else:
            self.send_error(404, "not here")

    def log_message(self, *args):  # keep the test output quiet
        pass


@pytest.fixture
def http_url():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05},
                              daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


# ----------------------------------------------------------------------------------------------
# checksums


def test_sha256_file_matches_hashlib(source_file: Path):
    assert sha256_file(source_file) == hashlib.sha256(PAYLOAD).hexdigest()


def test_verify_checksum_accepts_sha256_and_md5(source_file: Path):
    verify_checksum(source_file, sha256_spec(PAYLOAD))
    verify_checksum(source_file, md5_spec(PAYLOAD).upper().replace("MD5", "md5"))


def test_verify_checksum_mismatch_names_file_expected_and_actual(source_file: Path):
    wrong = "0" * 64
    with pytest.raises(DownloadError) as info:
        verify_checksum(source_file, "sha256:" + wrong)
    message = str(info.value)
    assert str(source_file) in message
    assert wrong in message
    assert hashlib.sha256(PAYLOAD).hexdigest() in message


@pytest.mark.parametrize("spec", ["abc", "sha1:" + "0" * 40, "sha256:123", "md5:" + "z" * 32])
def test_malformed_checksum_is_a_value_error(source_file: Path, spec: str):
    with pytest.raises(ValueError):
        verify_checksum(source_file, spec)


@pytest.mark.skipif(sys.platform != "linux", reason="platformdirs' cache folder differs by OS")
def test_user_cache_dir_follows_xdg_and_ignores_a_relative_value(monkeypatch, tmp_path: Path):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert user_cache_dir() == tmp_path / "xdg" / "landmarks"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/cache")   # invalid by the XDG spec
    assert user_cache_dir() == tmp_path / "home" / ".cache" / "landmarks"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert user_cache_dir() == tmp_path / "home" / ".cache" / "landmarks"


def test_user_cache_dir_keeps_the_folder_earlier_versions_filled(monkeypatch, tmp_path: Path):
    """Before platformdirs every OS cached in ~/.cache/landmarks: while that holds the downloads
    and the OS's own cache folder does not exist yet, nothing is fetched again."""
    import landmarks.download as dl

    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    native = tmp_path / "Library" / "Caches" / "landmarks"
    monkeypatch.setattr(dl.platformdirs, "user_cache_path", lambda *a, **k: native)
    assert user_cache_dir() == native                       # a new user: the OS's place
    (tmp_path / "home" / ".cache" / "landmarks").mkdir(parents=True)
    assert user_cache_dir() == tmp_path / "home" / ".cache" / "landmarks"   # an earlier user's cache
    native.mkdir(parents=True)
    assert user_cache_dir() == native                       # once the OS's folder exists, it wins


# ----------------------------------------------------------------------------------------------
# download


def test_download_file_url_with_correct_checksum(source_file: Path, dest: Path):
    result = download(source_file.as_uri(), dest, sha256_spec(PAYLOAD), progress=False)
    assert result == dest
    assert dest.read_bytes() == PAYLOAD
    assert not partial_path(dest).exists()


def test_download_with_md5_and_progress_bar(source_file: Path, dest: Path):
    download(source_file.as_uri(), dest, md5_spec(PAYLOAD), progress=True)
    assert dest.read_bytes() == PAYLOAD


def test_checksum_mismatch_leaves_no_dest_and_no_part(source_file: Path, dest: Path):
    with pytest.raises(DownloadError) as info:
        download(source_file.as_uri(), dest, "sha256:" + "0" * 64, progress=False)
    assert not dest.exists()
    assert not partial_path(dest).exists()
    message = str(info.value)
    assert "checksum mismatch" in message
    assert str(dest) in message  # where to put the file by hand


def test_garbage_part_file_is_not_trusted(source_file: Path, dest: Path):
    dest.parent.mkdir(parents=True)
    partial_path(dest).write_bytes(b"garbage from an interrupted run")
    download(source_file.as_uri(), dest, None, progress=False)
    assert dest.read_bytes() == PAYLOAD
    assert not partial_path(dest).exists()


def test_part_file_alone_is_never_taken_for_a_complete_download(dest: Path):
    dest.parent.mkdir(parents=True)
    partial_path(dest).write_bytes(PAYLOAD)  # even with the right bytes
    with pytest.raises(DownloadError):
        download(UNREACHABLE, dest, sha256_spec(PAYLOAD), progress=False, timeout=5)
    assert not dest.exists()
    assert not partial_path(dest).exists()


def test_existing_dest_with_right_checksum_is_returned_without_network(dest: Path):
    dest.parent.mkdir(parents=True)
    dest.write_bytes(PAYLOAD)
    assert download(UNREACHABLE, dest, sha256_spec(PAYLOAD), progress=False) == dest
    assert dest.read_bytes() == PAYLOAD


def test_existing_dest_with_wrong_checksum_is_fetched_again(source_file: Path, dest: Path):
    dest.parent.mkdir(parents=True)
    dest.write_bytes(b"stale")
    download(source_file.as_uri(), dest, sha256_spec(PAYLOAD), progress=False)
    assert dest.read_bytes() == PAYLOAD


def test_unreachable_url_fails_quickly_with_offline_message(dest: Path):
    start = time.monotonic()
    with pytest.raises(DownloadError) as info:
        download(UNREACHABLE, dest, None, progress=False, timeout=5)
    assert time.monotonic() - start < 5
    message = str(info.value)
    assert UNREACHABLE in message
    assert "offline" in message
    assert str(dest) in message
    assert not dest.exists() and not partial_path(dest).exists()


def test_mirrors_are_tried_in_turn(source_file: Path, dest: Path, tmp_path: Path):
    missing = (tmp_path / "no-such-file.bin").as_uri()
    download([UNREACHABLE, missing, source_file.as_uri()], dest, sha256_spec(PAYLOAD),
             progress=False, timeout=5)
    assert dest.read_bytes() == PAYLOAD


def test_all_mirrors_failing_lists_each(dest: Path, tmp_path: Path):
    missing = (tmp_path / "no-such-file.bin").as_uri()
    with pytest.raises(DownloadError) as info:
        download([UNREACHABLE, missing], dest, None, progress=False, timeout=5)
    assert UNREACHABLE in str(info.value) and missing in str(info.value)


def test_a_leftover_part_folder_is_deleted_not_trusted(dest: Path):
    """An interrupted download leaves pooch's file inside the .part folder, even with the right
    bytes; pooch alone would return such a file without fetching."""
    partial_path(dest).mkdir(parents=True)
    (partial_path(dest) / dest.name).write_bytes(PAYLOAD)
    with pytest.raises(DownloadError, match="offline"):
        download(UNREACHABLE, dest, sha256_spec(PAYLOAD), progress=False, timeout=5)
    assert not dest.exists() and not partial_path(dest).exists()


def test_a_failed_download_leaves_no_folder_it_made(tmp_path: Path):
    dest = tmp_path / "cache" / "landmarks" / "bing" / "model.yml.gz"
    with pytest.raises(DownloadError):
        download(UNREACHABLE, dest, None, progress=False, timeout=5)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "mine.txt").write_text("the user's")
    with pytest.raises(DownloadError):
        download(UNREACHABLE, dest, None, progress=False, timeout=5)
    assert [p.name for p in (tmp_path / "cache").iterdir()] == ["mine.txt"]   # only what it made goes


def test_progress_bar_only_on_a_terminal_and_no_pooch_log_lines(http_url: str, dest: Path, capsys,
                                                                monkeypatch):
    import logging

    import pooch

    logged: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = logged.append
    pooch.get_logger().addHandler(handler)
    try:
        download(f"{http_url}/payload.bin", dest, sha256_spec(PAYLOAD), progress=True)
        assert capsys.readouterr().err == ""          # stderr is no terminal here
        dest.unlink()
        monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
        download(f"{http_url}/payload.bin", dest, sha256_spec(PAYLOAD), progress=True)
        assert "100%" in capsys.readouterr().err
        dest.unlink()
        download(f"{http_url}/payload.bin", dest, sha256_spec(PAYLOAD), progress=False)
        assert capsys.readouterr().err == ""
    finally:
        pooch.get_logger().removeHandler(handler)
    assert logged == []   # pooch's "Downloading data from ... to file <.part folder>" is silenced


def test_download_over_http(http_url: str, dest: Path):
    download(f"{http_url}/payload.bin", dest, sha256_spec(PAYLOAD), progress=False)
    assert dest.read_bytes() == PAYLOAD


def test_http_404_is_a_download_error(http_url: str, dest: Path):
    with pytest.raises(DownloadError, match="404"):
        download(f"{http_url}/missing.bin", dest, None, progress=False)
    assert not dest.exists() and not partial_path(dest).exists()


def test_truncated_http_body_is_a_download_error(http_url: str, dest: Path):
    with pytest.raises(DownloadError):
        download(f"{http_url}/truncated.bin", dest, None, progress=False, timeout=5)
    assert not dest.exists() and not partial_path(dest).exists()


# ----------------------------------------------------------------------------------------------
# safe_extract: archives crafted in tmp_path


def make_zip(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def add_tar_file(tf: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    tf.addfile(info, io.BytesIO(data))


def add_tar_special(tf: tarfile.TarFile, name: str, kind: bytes, linkname: str = "") -> None:
    info = tarfile.TarInfo(name)
    info.type = kind
    info.linkname = linkname
    tf.addfile(info)


def test_good_zip_is_extracted(tmp_path: Path):
    archive = make_zip(tmp_path / "good.zip", {"top/a.txt": b"a", "top/sub/b.txt": b"b",
                                                "c.txt": b"c"})
    out = tmp_path / "out"
    files = safe_extract(archive, out)
    assert sorted(files) == sorted([out / "top" / "a.txt", out / "top" / "sub" / "b.txt",
                                    out / "c.txt"])
    assert (out / "top" / "sub" / "b.txt").read_bytes() == b"b"
    assert sorted(p.name for p in out.iterdir()) == ["c.txt", "top"]  # no staging folder left


def test_good_tar_gz_is_extracted(tmp_path: Path):
    archive = tmp_path / "good.tar.gz"
    with tarfile.open(archive, "w:gz") as tf:
        add_tar_file(tf, "./data/x.bin", b"xyz")
    files = safe_extract(archive, tmp_path / "out")
    assert files == [tmp_path / "out" / "data" / "x.bin"]
    assert files[0].read_bytes() == b"xyz"


@pytest.mark.parametrize("bad_name", ["../evil.txt", "ok/../../evil.txt", "/abs/evil.txt",
                                      "..\\evil.txt"])
def test_zip_escaping_paths_are_rejected(tmp_path: Path, bad_name: str):
    archive = make_zip(tmp_path / "bad.zip", {"fine.txt": b"fine", bad_name: b"evil"})
    out = tmp_path / "deep" / "out"
    with pytest.raises(UnsafeArchiveError) as info:
        safe_extract(archive, out)
    assert isinstance(info.value, ValueError) and isinstance(info.value, DownloadError)
    assert list(out.iterdir()) == []  # not even the good member
    assert not list(tmp_path.rglob("evil.txt"))


def test_zip_symlink_is_rejected(tmp_path: Path):
    archive = tmp_path / "link.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        info = zipfile.ZipInfo("link")
        info.external_attr = (stat.S_IFLNK | 0o777) << 16
        zf.writestr(info, "/etc/passwd")
    with pytest.raises(UnsafeArchiveError, match="symbolic link"):
        safe_extract(archive, tmp_path / "out")
    assert list((tmp_path / "out").iterdir()) == []


@pytest.mark.parametrize("kind,linkname,expected", [
    (tarfile.SYMTYPE, "/etc/passwd", "symbolic link"),
    (tarfile.LNKTYPE, "data/a.txt", "hard link"),
    (tarfile.CHRTYPE, "", "device"),
    (tarfile.FIFOTYPE, "", "FIFO"),
])
def test_tar_links_and_devices_are_rejected(tmp_path: Path, kind: bytes, linkname: str,
                                            expected: str):
    archive = tmp_path / "bad.tar"
    with tarfile.open(archive, "w") as tf:
        add_tar_file(tf, "data/a.txt", b"a")  # a good member first: it must not be extracted
        add_tar_special(tf, "data/special", kind, linkname)
    out = tmp_path / "out"
    with pytest.raises(UnsafeArchiveError, match=expected):
        safe_extract(archive, out)
    assert list(out.iterdir()) == []


def test_tar_absolute_path_is_rejected(tmp_path: Path):
    archive = tmp_path / "abs.tar"
    with tarfile.open(archive, "w") as tf:
        add_tar_file(tf, "/tmp/evil.txt", b"evil")
    with pytest.raises(UnsafeArchiveError, match="absolute"):
        safe_extract(archive, tmp_path / "out")


def test_existing_entries_are_not_overwritten(tmp_path: Path):
    archive = make_zip(tmp_path / "good.zip", {"top/a.txt": b"new"})
    out = tmp_path / "out"
    (out / "top").mkdir(parents=True)
    (out / "top" / "a.txt").write_bytes(b"old")
    with pytest.raises(DownloadError, match="already exist"):
        safe_extract(archive, out)
    assert (out / "top" / "a.txt").read_bytes() == b"old"
    assert sorted(p.name for p in out.iterdir()) == ["top"]


def test_not_an_archive_is_a_download_error(tmp_path: Path):
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"this is an HTML error page, not a zip")
    with pytest.raises(DownloadError, match="not a zip or tar"):
        safe_extract(junk, tmp_path / "out")
    assert list((tmp_path / "out").iterdir()) == []


def test_tar_gz_with_a_damaged_byte_is_refused_by_its_crc(tmp_path: Path):
    """tarfile stops at the tar end marker, before gzip's CRC: a flipped data byte used to
    extract 'successfully' with the wrong content."""
    import gzip

    payload = bytes(range(256)) * 64
    archive = tmp_path / "data.tar.gz"
    with tarfile.open(archive, "w:gz") as tf:
        add_tar_file(tf, "data/x.bin", payload)
    raw = bytearray(gzip.decompress(archive.read_bytes()))
    raw[512 + 100] ^= 0xFF                               # a byte of x.bin's content
    good_crc_trailer = archive.read_bytes()[-8:]         # keep the original CRC and size
    damaged = bytearray(gzip.compress(bytes(raw)))
    damaged[-8:] = good_crc_trailer
    archive.write_bytes(bytes(damaged))
    with pytest.raises(DownloadError, match="corrupt archive"):
        safe_extract(archive, tmp_path / "out")
    assert not (tmp_path / "out" / "data").exists()


@pytest.mark.parametrize("field,value,expected", [
    ("method", WINZIP_AES_METHOD, r"'b\.txt' uses compression method 99 \(WinZip AES encryption\)"),
    ("method", 7, r"'b\.txt' uses compression method 7, which cannot be read"),
    ("flags", ENCRYPTED_FLAG, r"'b\.txt' is encrypted"),
])
def test_zip_with_an_encrypted_or_unknown_method_member_is_one_clear_error(tmp_path: Path, field: str,
                                                                           value: int, expected: str):
    archive = make_zip(tmp_path / "odd.zip", {"a.txt": b"hello", "b.txt": b"world"})
    set_zip_field(archive, "b.txt", field, value)
    out = tmp_path / "out"
    with pytest.raises(UnsafeArchiveError, match=expected) as info:
        safe_extract(archive, out)
    assert "odd.zip" in str(info.value)
    assert list(out.iterdir()) == []          # not even a.txt, which comes first and is fine


@pytest.mark.parametrize("members", [
    {"a": b"file", "a/b.txt": b"inside"},          # the file first: writing a/b.txt would fail
    {"a/b.txt": b"inside", "a": b"file"},          # the folder first: writing a would fail
    {"a/": b"", "a": b"file"},                     # an explicit folder entry
    {"top/a": b"file", "top/a/deep/b.txt": b"x"},  # deeper down
])
def test_zip_member_that_is_both_file_and_folder_is_refused_before_writing(tmp_path: Path,
                                                                           members: dict[str, bytes]):
    archive = make_zip(tmp_path / "clash.zip", {"first.txt": b"fine", **members})
    clash = "top/a" if "top/a" in members else "a"
    out = tmp_path / "out"
    with pytest.raises(UnsafeArchiveError) as info:
        safe_extract(archive, out)
    message = str(info.value)
    assert f"member {clash!r} is a file, but member" in message and "clash.zip" in message
    assert list(out.iterdir()) == []


def test_tar_member_that_is_both_file_and_folder_is_refused(tmp_path: Path):
    archive = tmp_path / "clash.tar"
    with tarfile.open(archive, "w") as tf:
        add_tar_file(tf, "data/a", b"file")
        add_tar_file(tf, "data/a/b.txt", b"inside")
    with pytest.raises(UnsafeArchiveError, match=r"'data/a' is a file, but member 'data/a/b\.txt'"):
        safe_extract(archive, tmp_path / "out")
    assert list((tmp_path / "out").iterdir()) == []


def test_same_folder_named_twice_is_no_clash(tmp_path: Path):
    archive = make_zip(tmp_path / "ok.zip", {"a/": b"", "a/b.txt": b"b", "a/c/": b"", "a/c/d.txt": b"d"})
    assert safe_extract(archive, tmp_path / "out") == [tmp_path / "out" / "a" / "b.txt",
                                                       tmp_path / "out" / "a" / "c" / "d.txt"]
