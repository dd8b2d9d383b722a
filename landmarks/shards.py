"""Maps larger than RAM: a folder of fixed-size shards whose landmark data stays on disk.

Layout of a sharded map folder::

    MAP/manifest.json          format, version, storage, weights, config, and per shard its
                               image count and every file's size and SHA-256
    MAP/shards/00000/*.npy     one plain .npy per array (as database._layout), keys.json

A query needs every holistic descriptor (the shortlist ranks them all), so those, the keys and
the landmark counts are read into memory when the map is opened (about 4 KiB per image). The
per-landmark arrays (descriptors, box sizes and boxes: in float16 about 14 KiB per image with the
bundled whitened crop descriptors of 128 values, 110 KiB with unwhitened ones of 1,064) are
read from the shard files only for the images a query scores, with positioned reads of the
rows needed (no memory mapping, which would count whole files against an address-space limit).
Scoring is :class:`~landmarks.database.PlaceDatabase`'s own, so results equal the in-memory map's.

Integrity: opening checks the manifest, every file's size and .npy header, and the SHA-256 of
the small arrays it reads whole; :meth:`ShardedMap.verify_data` streams the SHA-256 of the large
ones (``db info --verify``). Rows read at query time are checked for NaN and infinity.

Growing: :meth:`ShardedMap.append` writes new shards under a temporary name, renames each into
place, then replaces the manifest atomically; a crash leaves the previous map as it was (an
unfinished shard folder is not in the manifest and is removed by the next append).
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from calc_core import DESCRIPTOR_DIM

from .database import (MAX_PAD, PER_LANDMARK, DatabaseError, MapWriteError, PlaceDatabase, _layout, _merged, _merged_options,
                       _Snapshot, check_compatible, check_image_sizes, check_provenance_records, fsync_dir,
                       header_landmark_dim, is_positive_int, map_lock, off_unit_norms, read_npy_header,
                       recorded_describing, recorded_precisions, replace_atomically, stored_landmark_dim, umask_mode)
from .recognizer import ImageDescription, PlaceRecognizer

SHARDED_FORMAT = "landmarks-sharded-map"
# version 2: landmark descriptors shorter than 1,064 (manifest "landmark_dim"; whitened crops), which
# version 1 held zero-padded to 1,064; written only for such maps, so older readers keep reading the rest
SHARDED_VERSION = 1
SHARDED_VERSION_DIM = 2
MANIFEST = "manifest.json"
DEFAULT_SHARD_SIZE = 1000          # images per shard: about 14 MB of float16 landmark data (110 MB unwhitened)
IN_MEMORY = ("holistic", "counts", "image_size")   # read whole at open; the rest is read by rows


def is_sharded_map(path: str | Path) -> bool:
    """Whether ``path`` is a sharded map folder (it holds a manifest)."""
    return (Path(path) / MANIFEST).is_file()


def holds_other_files(folder: Path) -> bool:
    """Whether the folder ``folder`` holds anything besides a map's lock and temporary manifest
    files (what a new sharded map may be made in: nothing else)."""
    return any(not p.name.startswith(f".{MANIFEST}") for p in folder.iterdir())


def _sha256(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class _RowFile:
    """One shard's .npy file of one array: rows of ``row_shape`` starting at byte ``offset``."""
    path: Path
    offset: int
    n: int
    row_shape: tuple
    dtype: np.dtype

    @property
    def row_bytes(self) -> int:
        return int(np.prod(self.row_shape, dtype=np.int64)) * self.dtype.itemsize


def _npy_rows(path: Path, n: int, row_shape: tuple, dtype, size: int) -> _RowFile:
    """Check a .npy file's header against the manifest (shape, dtype, C order, exact size)."""
    try:
        with open(path, "rb") as f:
            shape, fortran, got = read_npy_header(f, str(path))
            offset = f.tell()
    except (ValueError, SyntaxError, EOFError, TypeError) as exc:   # numpy's header parser on damage
        raise DatabaseError(f"{path}: not a readable .npy header (corrupt shard: {exc})") from None
    want = np.dtype(dtype)
    if fortran or got != want or tuple(shape) != (n, *row_shape):
        raise DatabaseError(f"{path}: holds {got} {tuple(shape)}, the manifest says {want} {(n, *row_shape)} "
                            f"(corrupt shard)")
    rows = _RowFile(path, offset, n, tuple(row_shape), want)
    if offset + n * rows.row_bytes != size:
        raise DatabaseError(f"{path}: {size:,} bytes, but its header declares {offset + n * rows.row_bytes:,} "
                            f"(truncated or corrupt shard)")
    return rows


def _all_finite(block: np.ndarray) -> bool:
    """No NaN or infinity in ``block`` (integer arrays always pass)."""
    return block.dtype.kind != "f" or bool(np.isfinite(block).all())


class RowReader:
    """One per-landmark array over all shards, read by rows on indexing (``reader[rows]``).

    Indexing takes an int, a slice or an integer array and returns a numpy array, as indexing
    the in-memory array would; consecutive rows of one shard are read with one call."""

    def __init__(self, name: str, files: list[_RowFile], row_shape: tuple, dtype):
        self.name = name
        self.files = files
        self.row_shape = tuple(row_shape)
        self.dtype = np.dtype(dtype)
        self.starts = np.cumsum([0] + [f.n for f in files])
        self.shape = (int(self.starts[-1]), *self.row_shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index) -> np.ndarray:
        if isinstance(index, (int, np.integer)):
            return self[np.array([index])][0]
        rows = np.arange(len(self))[index] if isinstance(index, slice) else np.asarray(index, np.int64).reshape(-1)
        if len(rows) and (rows.min() < 0 or rows.max() >= len(self)):
            raise IndexError(f"rows out of range for {len(self)} images")
        order = np.argsort(rows, kind="stable")
        ordered = rows[order]
        out = np.empty((len(rows), *self.row_shape), self.dtype)
        shard_of = np.searchsorted(self.starts, ordered, side="right") - 1
        at = 0
        for s in np.unique(shard_of):
            f = self.files[s]
            local = ordered[shard_of == s] - self.starts[s]
            # runs of consecutive rows, each one read
            breaks = np.flatnonzero(np.diff(local) != 1) + 1
            with open(f.path, "rb", buffering=0) as fh:
                for run in np.split(local, breaks):
                    block = out[at:at + len(run)]
                    fh.seek(f.offset + int(run[0]) * f.row_bytes)
                    view, got = memoryview(block).cast("B"), 0
                    while got < block.nbytes:   # one read returns at most ~2 GiB on Linux
                        n = fh.readinto(view[got:])
                        if not n:
                            raise DatabaseError(f"{f.path}: shorter than its header says (truncated shard)")
                        got += n
                    if not _all_finite(block):
                        raise DatabaseError(f"{f.path}: {self.name} contain NaN or infinity (corrupt shard; "
                                            f"check it with `db info --verify`)")
                    at += len(run)
        if not np.array_equal(order, np.arange(len(rows))):
            back = np.empty_like(out)
            back[order] = out
            out = back
        return out


class ShardedMap(PlaceDatabase):
    """A :class:`PlaceDatabase` stored as shards (module docstring): query, relocalise and
    describe as the in-memory map does, with equal results; grow it with :meth:`append`.

    Open one with :meth:`open`; make one with :func:`write_sharded` or :meth:`append`."""

    def __init__(self, recognizer: PlaceRecognizer, folder: str | Path, storage: str | None = None,
                 landmark_dim: int | None = None):
        super().__init__(recognizer, storage, landmark_dim)
        self.folder = Path(folder)
        self.shards: list[dict] = []
        self._pad = recognizer.config.proposals.n_landmarks
        self._allow_config_change = False   # what open was told: appends are checked the same way
        self._attach([])   # an empty map until shards are attached

    # -- opening ----------------------------------------------------------------------------
    @classmethod
    def open(cls, folder: str | Path, recognizer: PlaceRecognizer, allow_config_change: bool = False
             ) -> "ShardedMap":
        """Open a sharded map folder; refuses what :meth:`PlaceDatabase.load` refuses (and warns
        of what it warns of), and shards whose files are missing or differ from the manifest
        (DatabaseError naming the file). ``allow_config_change`` holds for :meth:`append` too."""
        folder = Path(folder)
        manifest = _read_manifest(folder)
        n = sum(s["n_images"] for s in manifest["shards"])
        stored = check_compatible(folder, manifest, recognizer, allow_config_change, n)
        # an older map's zero-padded whitened descriptors stay as they are on disk: queries are padded
        # to them; an empty one takes the recogniser's length (its first shards are written so)
        db = cls(recognizer, folder, storage=manifest["storage"],
                 landmark_dim=stored_landmark_dim(folder, manifest, recognizer) if n else None)
        db.stored_config = stored
        db._allow_config_change = allow_config_change
        db._pad = manifest["pad"]
        db._attach(manifest["shards"])
        db._take_provenance(folder, manifest, n)
        return db

    @property
    def pad(self) -> int:
        """The most landmarks per image its shards hold (fixed when the map was made)."""
        return self._pad

    def check_width(self, n_landmarks: int) -> None:
        """Refuse (DatabaseError) to grow a map that holds shards with images of up to
        ``n_landmarks`` landmarks, more than its shards hold: before any image is described."""
        if self.shards and n_landmarks > self._pad:
            raise DatabaseError(f"{self.folder}: its shards hold up to {self._pad} landmarks per image and cannot "
                                f"widen, but the recogniser makes up to {n_landmarks} ([proposals] n_landmarks): "
                                f"use n_landmarks <= {self._pad} for this map, or make a new one")

    def _attach(self, shards: list[dict]) -> None:
        """Take the manifest's shard records: the ones not attached yet are checked and read (the
        attached ones are the manifest's first ones; a map only ever grows by appended shards)."""
        layout = _layout(self.storage, self._pad, self.landmark_dim)
        if not shards or [s["name"] for s in shards[:len(self.shards)]] != [s["name"] for s in self.shards]:
            self.shards, self._keys = [], []    # (re)start from the first shard
            self._files = {name: [] for name in layout if name in PER_LANDMARK}
            self._parts = {name: [] for name in IN_MEMORY}
        new = shards[len(self.shards):]
        files = {name: list(parts) for name, parts in self._files.items()}
        parts = {name: list(p) for name, p in self._parts.items()}
        new_files, new_parts, new_keys = _read_shards(self.folder, self.storage, self._pad, self.landmark_dim, new,
                                                         set(self._keys))
        for name in files:
            files[name].extend(new_files[name])
        for name in parts:
            parts[name].extend(new_parts[name])
        keys = list(self._keys) + new_keys
        arrays = {name: (np.concatenate(p) if p else np.zeros((0, *layout[name][0]), layout[name][1]))
                  for name, p in parts.items()}
        readers = {name: RowReader(name, p, *layout[name]) for name, p in files.items()}
        with self._lock:   # a query running meanwhile takes its snapshot before or after, never between
            self.shards = list(shards)
            self._files, self._parts = files, {name: [arrays[name]] for name in arrays}
            self._readers = readers
            self._memory = arrays
            self._keys = keys
            self._index = {k: i for i, k in enumerate(keys)}
            self._n = len(keys)
            self._holistic_index = None

    def verify_data(self) -> None:
        """Stream the SHA-256 of every shard file and compare it with the manifest (DatabaseError
        naming the first file that differs)."""
        _verify_hashes(self.folder, self.storage, self.shards)

    # -- what PlaceDatabase's scoring reads ---------------------------------------------------
    def _snapshot(self) -> _Snapshot:
        with self._lock:
            r, m, n, keys = self._readers, self._memory, self._n, list(self._keys)
        return _Snapshot(n, keys, holistic=m["holistic"], landmarks=r["landmarks"], sizes=r["sizes"],
                         counts=m["counts"], boxes=r["boxes"], image_size=m["image_size"],
                         scales=r.get("scales"), code_sums=r.get("code_sums"))

    def description(self, key: str) -> ImageDescription:
        if key not in self._index:
            raise KeyError(f"no image {key!r} in the map {self.folder}")
        i = self._index[key]
        snap = self._snapshot()
        n = int(snap.counts[i])
        stored = snap.stored_landmarks[np.array([i])]
        stored = stored.dequantize() if hasattr(stored, "dequantize") else stored.astype(np.float32)
        w, h = snap.image_size[i]
        return ImageDescription(boxes=snap.boxes[i][:n].copy(), landmarks=self.as_described(stored[0, :n]),
                                holistic=snap.holistic[i].copy(), image_size=(int(w), int(h)))

    @property
    def data_bytes(self) -> int:
        """Bytes of the shard files on disk."""
        return sum(rec["bytes"] for shard in self.shards for rec in shard["files"].values())

    # -- growing --------------------------------------------------------------------------------
    def add(self, key: str, item) -> ImageDescription:
        raise DatabaseError(f"{self.folder}: a sharded map grows by whole shards: use append([(key, image), ...])")

    def save(self, path: str | Path) -> None:
        raise DatabaseError(f"{self.folder}: a sharded map is written shard by shard (append); it has no save")

    def append(self, items, shard_size: int = DEFAULT_SHARD_SIZE, allow_config_change: bool | None = None) -> int:
        """Add (key, image or ImageDescription) pairs as new shards; returns how many were added.
        Each is checked as :meth:`PlaceDatabase.add` checks it before anything is written, and
        one with more landmarks than the map's shards hold is refused before the next is
        described. ``allow_config_change`` (default: what :meth:`open` was told): a map whose
        manifest another writer changed meanwhile is checked against the recogniser as open
        checks it; allowed other options are recorded as a mix in the manifest."""
        allow = self._allow_config_change if allow_config_change is None else allow_config_change
        pairs = "append takes (key, image or ImageDescription) pairs"
        if isinstance(items, (dict, ImageDescription)):
            raise TypeError(pairs + ("; for a dict pass its .items()" if isinstance(items, dict) else ""))
        batch = PlaceDatabase(self.recognizer, storage=self.storage, landmark_dim=self.landmark_dim)
        for pair in items:   # one at a time: a stream of images is not held in memory
            if not (isinstance(pair, (tuple, list)) and len(pair) == 2):
                raise TypeError(pairs)
            key, item = pair
            if key in self._index:
                raise DatabaseError(f"key {key!r} is already in the map {self.folder}")
            desc = batch.add(key, item)
            if self.shards and desc.n_landmarks > self._pad:
                raise DatabaseError(f"{self.folder}: {key!r} has {desc.n_landmarks} landmarks, more than the "
                                    f"{self._pad} per image this map's shards hold (nothing was written)")
        if len(batch):
            manifest = _append_shards(self.folder, batch, shard_size, [s["name"] for s in self.shards], allow)
            self._pad = manifest["pad"]   # a new map's width is set by its first append
            self._attach(manifest["shards"])
            self._take_provenance(self.folder, manifest, len(self))
        return len(batch)


def _shard_files(storage: str) -> list[str]:
    """The file names of one shard of this storage."""
    return [f"{name}.npy" for name in _layout(storage, 1, 1)] + ["keys.json"]


def _read_keys(path: Path, record, n: int) -> list[str]:
    _checked_size(path, record)
    _check_hash(path, record)
    try:
        keys = json.loads(path.read_bytes().decode("utf-8"))
    except (ValueError, RecursionError):   # UnicodeDecodeError, JSONDecodeError, a 4,300-digit int
        keys = None
    if not (isinstance(keys, list) and len(keys) == n and all(isinstance(k, str) and k for k in keys)):
        raise DatabaseError(f"{path}: not a list of {n} keys (corrupt shard)")
    return keys


def _checked_size(path: Path, record) -> int:
    if not isinstance(record, dict) or not isinstance(record.get("bytes"), int):
        raise DatabaseError(f"{path}: not listed in the manifest (corrupt map)")
    try:
        size = path.stat().st_size
    except (FileNotFoundError, NotADirectoryError):   # gone, or a file where its folder should be
        raise DatabaseError(f"{path}: missing (the map's manifest lists it)") from None
    if size != record["bytes"]:
        raise DatabaseError(f"{path}: {size:,} bytes, the manifest says {record['bytes']:,} (truncated or "
                            f"changed shard)")
    return size


def _check_hash(path: Path, record: dict) -> None:
    if _sha256(path) != record.get("sha256"):
        raise DatabaseError(f"{path}: its SHA-256 differs from the manifest's (corrupt shard)")


def _verify_hashes(folder: Path, storage: str, shards: list[dict]) -> None:
    for shard in shards:
        for fname in _shard_files(storage):   # only the files a shard has: never a listed path
            _check_hash(folder / "shards" / shard["name"] / fname, shard["files"][fname])


def _read_shards(folder: Path, storage: str, pad: int, landmark_dim: int, shards: list[dict], seen: set
                 ) -> tuple[dict, dict, list]:
    """Check the files of the manifest's shard records ``shards`` (sizes, .npy headers, the
    SHA-256 of the small files, keys not in ``seen``; holistic descriptors and landmark counts
    valid) and read the small arrays: (per-landmark name -> row files, in-memory name -> arrays,
    keys), one entry per shard."""
    layout = _layout(storage, pad, landmark_dim)
    files = {name: [] for name in layout if name in PER_LANDMARK}
    parts = {name: [] for name in IN_MEMORY}
    keys: list[str] = []
    seen = set(seen)
    for shard in shards:
        base = folder / "shards" / shard["name"]
        n = shard["n_images"]
        listed = shard["files"]
        for name, (tail, dtype) in layout.items():
            path = base / f"{name}.npy"
            record = listed.get(f"{name}.npy")
            size = _checked_size(path, record)
            if name in IN_MEMORY:
                _check_hash(path, record)
                _npy_rows(path, n, tail, dtype, size)     # header and size as the manifest says
                parts[name].append(np.load(path, allow_pickle=False))
            else:
                files[name].append(_npy_rows(path, n, tail, dtype, size))
        shard_keys = _read_keys(base / "keys.json", listed.get("keys.json"), n)
        if seen.intersection(shard_keys) or len(set(shard_keys)) != n:
            raise DatabaseError(f"{base}: keys also in another shard or twice in this one (corrupt map)")
        seen.update(shard_keys)
        keys.extend(shard_keys)
    if parts["holistic"]:
        holistic = np.concatenate(parts["holistic"])
        if not np.isfinite(holistic).all() or len(off_unit_norms(holistic)):
            raise DatabaseError(f"{folder}: holistic descriptors not finite and L2-normalised (corrupt map)")
        counts = np.concatenate(parts["counts"])
        if len(counts) and (counts.min() < 0 or counts.max() > pad):
            raise DatabaseError(f"{folder}: landmark counts outside 0..{pad} (corrupt map)")
        check_image_sizes(folder, np.concatenate(parts["image_size"]), "corrupt map")
    return files, parts, keys


def inspect_sharded_map(folder: str | Path, verify: bool = False) -> dict:
    """What a sharded map says of itself, with no recogniser (``db info``): its manifest, image
    count and first keys, from the manifest and the first shards' key files. ``verify``: every
    shard checked as :meth:`ShardedMap.open` checks it, and every file's SHA-256."""
    folder = Path(folder)
    manifest = _read_manifest(folder)
    shards = manifest["shards"]
    check_provenance_records(folder, manifest)
    if verify:
        _read_shards(folder, manifest["storage"], manifest["pad"], manifest_landmark_dim(folder, manifest), shards, set())
        _verify_hashes(folder, manifest["storage"], shards)
    keys: list[str] = []
    for shard in shards:
        if len(keys) >= 10:
            break
        keys.extend(_read_keys(folder / "shards" / shard["name"] / "keys.json", shard["files"]["keys.json"],
                               shard["n_images"]))
    return {"header": manifest, "n_images": sum(s["n_images"] for s in shards), "keys_head": keys[:10],
            "shards": [s["n_images"] for s in shards],
            "data_bytes": sum(rec["bytes"] for s in shards for rec in s["files"].values())}


SHARD_NAME = re.compile(r"[0-9]{5}", re.ASCII)


def _records_ok(files, storage: str) -> bool:
    """A shard's file records: exactly its files, each with an int size and a hex SHA-256."""
    return (isinstance(files, dict) and sorted(files) == sorted(_shard_files(storage))
            and all(isinstance(r, dict) and isinstance(r.get("bytes"), int) and not isinstance(r["bytes"], bool)
                    and r["bytes"] >= 0 and isinstance(r.get("sha256"), str) and len(r["sha256"]) == 64
                    for r in files.values()))


def _read_manifest(folder: Path) -> dict:
    path = folder / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatabaseError(f"{folder}: not a sharded map (no {MANIFEST})") from None
    except (OSError, ValueError, RecursionError) as exc:   # ValueError: bad UTF-8 or JSON, huge ints
        raise DatabaseError(f"{path}: not a readable manifest ({type(exc).__name__})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != SHARDED_FORMAT:
        raise DatabaseError(f"{path}: not a sharded landmarks map")
    version = manifest.get("version")
    if version not in (SHARDED_VERSION, SHARDED_VERSION_DIM) or isinstance(version, bool):
        raise DatabaseError(f"{path}: sharded map version {version!r}; this version of "
                            f"landmarks reads versions {SHARDED_VERSION} and {SHARDED_VERSION_DIM}")
    manifest_landmark_dim(path, manifest)
    shards, pad = manifest.get("shards"), manifest.get("pad")
    storage = manifest.get("storage")
    ok = (storage in ("float16", "int8") and isinstance(pad, int) and 0 < pad <= MAX_PAD and isinstance(shards, list)
          and all(isinstance(s, dict) and isinstance(s.get("name"), str) and SHARD_NAME.fullmatch(s["name"])
                  and isinstance(s.get("n_images"), int) and s["n_images"] > 0 and _records_ok(s.get("files"), storage)
                  for s in shards)
          and len({s["name"] for s in shards}) == len(shards))
    if not ok:
        raise DatabaseError(f"{path}: corrupt manifest")
    return manifest


def manifest_landmark_dim(path, manifest: dict) -> int:
    """The manifest's ``landmark_dim`` (1,064 in version 1), checked as a map file's header is."""
    return header_landmark_dim(path, manifest, manifest.get("version") == SHARDED_VERSION_DIM)


def manifest_version(landmark_dim: int) -> int:
    """The version a manifest of ``landmark_dim`` long descriptors is written as."""
    return SHARDED_VERSION if landmark_dim == DESCRIPTOR_DIM else SHARDED_VERSION_DIM


def _write_shard(folder: Path, snap: _Snapshot, storage: str, pad: int) -> dict:
    """Write one shard's files into ``folder`` (fsynced); returns their manifest record."""
    files = {}
    for name in _layout(storage, pad, 1):   # the names only
        array = getattr(snap, name)
        if name == "code_sums" and array is None:
            continue
        if name in PER_LANDMARK:   # padded to the map's width
            full = np.zeros((snap.n, pad, *array.shape[2:]), array.dtype)
            width = min(pad, array.shape[1])   # columns past every count are padding
            full[:, :width] = array[:, :width]
            array = full
        files[f"{name}.npy"] = array
    records = {}
    for fname, array in files.items():
        path = folder / fname
        with open(path, "wb") as f:
            np.save(f, np.ascontiguousarray(array), allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
    with open(folder / "keys.json", "w", encoding="utf-8") as f:
        json.dump(list(snap.keys), f)
        f.flush()
        os.fsync(f.fileno())
    fsync_dir(folder)   # the files' names too, before the folder is renamed into the map
    for fname in [*files, "keys.json"]:
        path = folder / fname
        records[fname] = {"bytes": path.stat().st_size, "sha256": _sha256(path)}
    return {"n_images": snap.n, "files": records}


def _write_manifest(folder: Path, manifest: dict) -> None:
    """Replace the manifest atomically, readable as the umask allows."""
    manifest["n_images"] = sum(s["n_images"] for s in manifest["shards"])
    replace_atomically(folder / MANIFEST, lambda f: f.write(json.dumps(manifest, indent=1).encode()),
                       umask_mode(0o666), f"cannot write the map {folder}")


def append_shards(folder: str | Path, batch: PlaceDatabase, shard_size: int = DEFAULT_SHARD_SIZE,
                  expect_shards: list[str] | None = None, allow_config_change: bool = False) -> list[dict]:
    """Write the in-memory map ``batch`` as new shards of the sharded map ``folder`` (made if it
    is new or empty) and return the manifest's shard records. ``expect_shards``: the shard names
    the caller last saw; if the map has others, another writer changed it (DatabaseError). A key
    the map already holds is refused before anything is written. A map made with other
    describing options is refused unless ``allow_config_change``; then the manifest records
    that the map mixes them (``describing_configs``)."""
    return _append_shards(folder, batch, shard_size, expect_shards, allow_config_change)["shards"]


def _pad_for(provenance: dict, snap: _Snapshot, batch: PlaceDatabase) -> int:
    """A new sharded map's width: its images' most landmarks, and at least the most that their
    describing options make (not a recogniser's other options)."""
    widths = [w for s in provenance["describing_configs"] if isinstance(w := s.get("proposals.n_landmarks"), int)
              and not isinstance(w, bool) and 0 < w <= MAX_PAD]
    return max(1, int(snap.counts.max(initial=0)), *(widths or [batch._arrays["landmarks"].shape[1]]))


def _append_shards(folder: str | Path, batch: PlaceDatabase, shard_size: int, expect_shards: list[str] | None,
                   allow_config_change: bool) -> dict:
    """:func:`append_shards`, returning the whole manifest written."""
    folder = Path(folder)
    if not is_positive_int(shard_size):
        raise ValueError(f"shard_size must be a positive integer, got {shard_size!r}")
    folder.mkdir(parents=True, exist_ok=True)
    snap = batch._snapshot()
    # a new map holds the recogniser's length, also when the batch is an older map's zero-padded
    # rows (write_sharded(ShardedMap.open(older), new) thus compacts it)
    made = dict(batch.provenance(), landmark_dim=batch.recognizer.landmark_dim)
    with map_lock(folder / MANIFEST):
        if is_sharded_map(folder):
            manifest = _read_manifest(folder)
            check_compatible(folder, manifest, batch.recognizer, allow_config_change)
            if manifest["storage"] != batch.storage:
                raise DatabaseError(f"{folder}: the map stores {manifest['storage']}, not {batch.storage}")
            if manifest["shards"] and (stored := manifest_landmark_dim(folder, manifest)) != batch.landmark_dim:
                raise DatabaseError(f"{folder}: the map stores landmark descriptors of {stored} values, the images "
                                    f"to add {batch.landmark_dim} (ShardedMap.open(...).append fits them to a map "
                                    f"from before version 2, whose whitened ones are zero-padded)")
            if expect_shards is not None and [s["name"] for s in manifest["shards"]] != list(expect_shards):
                raise DatabaseError(f"{folder}: another writer changed this map after it was opened here; open it "
                                    f"again and repeat the additions")
            if not manifest["shards"]:   # it holds nothing yet: it records what describes these images
                manifest.update(made, pad=_pad_for(made, snap, batch), version=manifest_version(made["landmark_dim"]))
            elif snap.n:   # what described these images joins what described the map's
                manifest["describing_configs"] = _merged_options(recorded_describing(folder, manifest),
                                                                 made["describing_configs"])
                manifest["encoder_precisions"] = _merged(recorded_precisions(folder, manifest),
                                                         made["encoder_precisions"])
        else:
            if holds_other_files(folder):
                raise DatabaseError(f"{folder}: not empty and not a sharded map; choose a new folder")
            manifest = {"format": SHARDED_FORMAT, "version": manifest_version(made["landmark_dim"]), **made,
                        "pad": _pad_for(made, snap, batch), "shards": []}
            # a map with no shards first: a first append killed midway leaves a map to retry, not debris
            _write_manifest(folder, manifest)
        for stale in folder.glob(f".{MANIFEST}.*.tmp"):   # under the lock: nobody is writing them
            stale.unlink(missing_ok=True)
        pad, dim = manifest["pad"], manifest_landmark_dim(folder, manifest)
        if int(snap.counts.max(initial=0)) > pad:
            raise DatabaseError(f"{folder}: images with more than the map's {pad} landmarks per image")
        if expect_shards is None:   # the caller knows nothing of the map: check its keys here
            held = {k for s in manifest["shards"]
                    for k in _read_keys(folder / "shards" / s["name"] / "keys.json", s["files"]["keys.json"],
                                        s["n_images"])}
            if clash := sorted(held.intersection(snap.keys)):
                raise DatabaseError(f"{folder}: key {clash[0]!r} is already in the map")
        shard_root = folder / "shards"
        shard_root.mkdir(exist_ok=True)
        os.chmod(shard_root, umask_mode(0o777))
        listed = {s["name"] for s in manifest["shards"]}
        for stale in shard_root.iterdir():    # left by a killed append: not in the manifest
            if stale.name not in listed:
                shutil.rmtree(stale, ignore_errors=True)
        next_index = 1 + max((int(s["name"]) for s in manifest["shards"]), default=-1)
        kept = sum(s["n_images"] for s in manifest["shards"])
        for start in range(0, snap.n, shard_size):
            part = snap.rows(np.arange(start, min(start + shard_size, snap.n)))
            if part.landmarks.shape[-1] != dim:   # an older map's padded rows into a compact one
                part = replace(part, landmarks=part.landmarks[..., :dim])
            tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=shard_root))
            try:
                os.chmod(tmp, umask_mode(0o777))   # mkdtemp's folder is private; the map's readers need it
                record = _write_shard(tmp, part, batch.storage, pad)
            except OSError as exc:   # numpy's short write on a full disk names neither file nor cause
                shutil.rmtree(tmp, ignore_errors=True)
                why = exc.strerror or f"{exc} (the disk full?)"
                kept_note = f"; it keeps the {kept} images it held before" if kept else ""
                raise MapWriteError(f"cannot write the map {folder}: {why}{kept_note}") from None
            name = f"{next_index:05d}"
            next_index += 1
            os.replace(tmp, shard_root / name)
            manifest["shards"].append({"name": name, **record})
        fsync_dir(shard_root)
        _write_manifest(folder, manifest)
    return manifest


def write_sharded(db: PlaceDatabase, folder: str | Path, shard_size: int = DEFAULT_SHARD_SIZE) -> None:
    """Write an in-memory map as a new sharded map folder (``folder`` must be new or empty)."""
    folder = Path(folder)

    def check_new() -> None:
        if not is_positive_int(shard_size):
            raise ValueError(f"shard_size must be a positive integer, got {shard_size!r}")
        if is_sharded_map(folder):
            raise DatabaseError(f"{folder}: already a sharded map; append to it instead")
        if folder.is_dir() and holds_other_files(folder):
            raise DatabaseError(f"{folder}: not empty and not a sharded map; choose a new folder")

    check_new()   # first without the lock, which would leave its file in a folder refused here
    # then under the map's lock (append_shards takes it again, reentrantly): the check that the
    # map is new, the write and a failed write's clean-up are one step for any other writer
    with map_lock(folder / MANIFEST):
        check_new()
        try:
            append_shards(folder, db, shard_size)
        except BaseException:
            # a new map that failed midway (a full disk, Ctrl-C) is no map: remove what it wrote,
            # so that the same command can be run again (the lock file stays, as for any map)
            _remove_new_map(folder)
            raise


def _remove_new_map(folder: Path) -> None:
    """Remove a failed new map's own files (the caller holds its lock and made it)."""
    for p in (folder / "shards", folder / MANIFEST, *folder.glob(f".{MANIFEST}.*.tmp")):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
