"""Building a sharded map from image files: in this process, or on Ray workers.

    python -m landmarks db build MAP FOLDER... [--engine local|ray] [--workers N] [--address ADDR]

The images are cut, in order, into chunks of ``shard_size``; each chunk becomes one shard. Workers
describe whole chunks (each loads the recogniser once), and this process writes the shards in
chunk order as their descriptions come back, so every engine and worker count writes the same
map, byte for byte (describing is deterministic: the same image gives the same bytes whatever
the number of torch threads). A chunk's shard is written atomically (shards.py), so a killed
build keeps its finished shards, and running it again describes only the images the map lacks
(a chunk whose images were all unreadable is tried again each time).

Ray (``pip install ray``): a local instance with ``workers`` CPUs, or the cluster at ``address``.
Each worker uses one CPU and one torch thread.
"""
from __future__ import annotations

import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Literal, Sequence

from .config import RecognizerConfig
from .database import ConfigChangeError, PlaceDatabase
from .recognizer import ImageDescription, PlaceRecognizer
from .shards import DEFAULT_SHARD_SIZE, ShardedMap, append_shards, is_sharded_map

Engine = Literal["local", "ray"]
RAY_HINT = "pip install ray (or the 'scale' extra)"


class BuildError(RuntimeError):
    """A build that cannot start (no Ray)."""

Chunk = list[tuple[str, str]]                       # (key, image path) pairs of one shard
Described = tuple[list[tuple[str, ImageDescription]], list[tuple[str, str]]]   # described, (path, why) skipped


@dataclass
class BuildReport:
    added: int = 0
    shards_written: int = 0
    shards_before: int = 0                           # shards the map held already (an earlier, interrupted build)
    skipped: list[tuple[str, str]] = field(default_factory=list)   # (image path, why)


def chunked(items: Sequence[tuple[str, str]], shard_size: int) -> list[Chunk]:
    """(key, path) pairs in order, cut into chunks of ``shard_size`` (the last may be shorter)."""
    if shard_size < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    return [list(items[i:i + shard_size]) for i in range(0, len(items), shard_size)]


def describe_chunk(recognizer: PlaceRecognizer, chunk: Chunk) -> Described:
    """Describe one chunk; an image that cannot be read is skipped with its reason."""
    from calc_core import InvalidImageError

    described, skipped = [], []
    for key, path in chunk:
        try:
            described.append((key, recognizer.describe(path)))
        except InvalidImageError as exc:
            skipped.append((path, str(exc)))
    return described, skipped


class ChunkDescriber:
    """What a worker holds: one recogniser, made once from the config dict."""

    def __init__(self, config: dict, torch_threads: int | None = None):
        if torch_threads:
            import torch

            torch.set_num_threads(torch_threads)
        from calc_core import retain_freed_memory

        retain_freed_memory()
        self.recognizer = PlaceRecognizer(RecognizerConfig.from_dict(config, "build config"))

    def describe(self, chunk: Chunk) -> Described:
        return describe_chunk(self.recognizer, chunk)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise BuildError(f"--engine ray needs Ray: {RAY_HINT}") from None
    return ray


def check_ray_address(address: str, timeout: float = 5.0) -> None:
    """Refuse a HOST:PORT (or ray://HOST:PORT) cluster address that nothing answers at: Ray itself
    retries an unreachable address for minutes. "auto" and other forms are left to Ray."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host:
        return
    if not (port.isascii() and port.isdigit() and 1 <= int(port) <= 65535):
        raise BuildError(f"--address {address}: the port must be a number from 1 to 65535")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise BuildError(f"--address {address}: no Ray cluster answers there ({exc.strerror or exc})") from None


def _ray_results(config: RecognizerConfig, chunks: list[Chunk], workers: int, address: str | None):
    """Described chunks from Ray actors, yielded in chunk order (as ``ActorPool.map`` returns them)."""
    ray = _import_ray()
    from ray.util import ActorPool

    started = not ray.is_initialized()
    if started:
        if address:
            check_ray_address(address)
        kw = {"address": address} if address else {"num_cpus": workers, "object_store_memory": 200 * 2**20}
        ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False, **kw)
    try:
        actor = ray.remote(num_cpus=1)(ChunkDescriber)
        pool = ActorPool([actor.remote(config.to_dict(), 1) for _ in range(workers)])
        yield from pool.map(lambda a, chunk: a.describe.remote(chunk), chunks)
    finally:
        if started:
            ray.shutdown()


@dataclass(frozen=True)
class EarlierBuild:
    """What a build needs of the map already in its folder: its keys (in order), shard names and
    stored landmark descriptor length (None: the recogniser's; 1,064 in an older map that held
    whitened ones zero-padded)."""

    keys: list[str]
    shard_names: list[str]
    landmark_dim: int | None = None


def earlier_build(folder: str | Path, recognizer: PlaceRecognizer) -> EarlierBuild:
    """The map at ``folder`` (opened, so checked against ``recognizer``), or an empty one when
    there is none; its descriptors are not kept."""
    if not is_sharded_map(folder):
        return EarlierBuild([], [])
    try:
        opened = ShardedMap.open(folder, recognizer)
    except ConfigChangeError as exc:   # its advice, --allow-config-change, is db add's: a build keeps one config
        raise ConfigChangeError(f"{exc}; db build has no such option: continue the build with the config it began "
                                f"with") from None
    return EarlierBuild(list(opened.keys), [s["name"] for s in opened.shards], opened.landmark_dim)


def build_map(config: RecognizerConfig, items: Sequence[tuple[str, str | Path]], folder: str | Path, *,
              engine: Engine = "local", workers: int = 2, shard_size: int = DEFAULT_SHARD_SIZE,
              address: str | None = None, recognizer: PlaceRecognizer | None = None,
              progress: Callable[[Iterator[Described], int], Iterator[Described]] = lambda it, total: it,
              earlier: EarlierBuild | None = None) -> BuildReport:
    """Describe (key, image path) pairs into the sharded map ``folder`` (module docstring).

    ``progress(results, n_chunks)`` may wrap the described chunks (a progress bar); ``recognizer``
    (local engine) saves loading one when the caller has it. A map already at ``folder`` must come from the same
    recogniser options; chunks with a key in it are not described again. ``earlier``:
    :func:`earlier_build` of ``folder`` when the caller has it (opening a map checks the SHA-256
    of its in-memory files: once is enough)."""
    if engine not in ("local", "ray"):
        raise ValueError(f"unknown engine {engine!r}; accepted: 'local', 'ray'")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    folder = Path(folder)
    recognizer = recognizer or PlaceRecognizer(config)
    pairs = [(key, str(path)) for key, path in items]
    seen: set[str] = set()
    if twice := [k for k, _ in pairs if k in seen or seen.add(k)]:
        raise ValueError(f"key {twice[0]!r} is given to more than one image")
    chunks = chunked(pairs, shard_size)
    earlier = earlier if earlier is not None else earlier_build(folder, recognizer)   # checked, keys kept
    keys, names = set(earlier.keys), list(earlier.shard_names)
    report = BuildReport()
    # per key: a chunk an earlier build wrote is skipped whole, and the keys of a chunk it wrote
    # only in part (other items or another shard size this time) are described again
    todo = [rest for c in chunks if (rest := [(k, p) for k, p in c if k not in keys])]
    report.shards_before = len(names)
    if engine == "ray" and todo:
        _import_ray()   # a missing Ray is said before anything is described
        results = _ray_results(config, todo, workers, address)
    else:
        results = (describe_chunk(recognizer, chunk) for chunk in todo)
    for described, skipped in progress(iter(results), len(todo)):
        report.skipped.extend(skipped)
        if described:
            batch = PlaceDatabase(recognizer, landmark_dim=earlier.landmark_dim)
            for key, desc in described:
                batch.add(key, desc)
            names = [s["name"] for s in append_shards(folder, batch, shard_size, names)]
            report.added += len(batch)
            report.shards_written += 1
    return report
