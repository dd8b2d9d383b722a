"""A DBoW2-style vocabulary tree over binary ORB descriptors, for the bag-of-words baseline.

The tree is built by hierarchical k-majority clustering (k-medians on bits, as DBoW2 does for
binary descriptors): at each node the node's descriptors are split into ``branching`` clusters with
k-means++ seeding and Lloyd iterations under the Hamming distance, where the centre of a cluster is
the bitwise majority of its members. Splitting stops at ``depth`` levels below the root, at a node
whose descriptors are all identical, or at a node with at most ``branching`` descriptors (each of
its distinct descriptors becomes a leaf). The leaves are the words, so there are at most
``branching ** depth`` of them (10,000 with the defaults k=10, L=4).

Training data
-------------
The vocabulary is trained on ``../shared/data/train_images`` (never on evaluation images). To make
training take a minute or two on two slow cores, the clustering sees a subsample: up to
``per_image`` (default 150) ORB descriptors drawn at random from each training image's 500, capped
at ``max_descriptors`` in total (a random subset beyond that). The idf weights are then computed on
*all* the features of every training image: idf(w) = log(N / n_w), N the number of training images,
n_w the number of them with at least one feature quantised to word w (a word no training image
reaches, which can only happen through the subsampling, is given n_w = 1).

Everything is deterministic for a given ``seed`` and the sorted list of training files.

File format
-----------
``save`` writes an ``.npz`` (no pickles) with the arrays, ``format_version`` and a JSON string of
the training parameters; ``load`` refuses any other format version with :class:`VocabularyFormatError`.

CLI (the recipe): ``python -m eval.vocabulary [--train-dir DIR] [--out FILE]``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
import time
import warnings
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from calc_core.data import default_train_dir, list_images   # training photos, recursively, by path
from calc_core.preprocess import to_gray
from landmarks.download import user_cache_dir as default_cache_dir  # one cache for all downloads

FORMAT_VERSION = 1
DESCRIPTOR_BYTES = 32  # ORB: 256 bits

DEFAULT_BRANCHING = 10
DEFAULT_DEPTH = 4
DEFAULT_NFEATURES = 500
DEFAULT_PER_IMAGE = 150
DEFAULT_MAX_DESCRIPTORS = 1_000_000
DEFAULT_MAX_ITER = 10

_CHUNK = 65_536  # rows per block in the Hamming-distance computations (bounds temporary memory)


class VocabularyFormatError(ValueError):
    """A vocabulary file that this code cannot read (wrong format version or inconsistent arrays)."""


# ----------------------------------------------------------------------------- ORB and Hamming


def make_orb(nfeatures: int = DEFAULT_NFEATURES):
    """The ORB extractor used for training and for describing images (OpenCV defaults otherwise)."""
    return cv2.ORB_create(nfeatures=int(nfeatures))


def orb_descriptors(image: np.ndarray, orb=None, name: str = "image") -> np.ndarray:
    """ORB descriptors of any supported image as uint8 (n, 32); (0, 32) when there are none."""
    gray = to_gray(image, name)
    orb = make_orb() if orb is None else orb
    _, des = orb.detectAndCompute(gray, None)
    if des is None or len(des) == 0:
        return np.zeros((0, DESCRIPTOR_BYTES), np.uint8)
    return np.ascontiguousarray(des, dtype=np.uint8)


def _as_u64(desc: np.ndarray) -> np.ndarray:
    """(n, 32) uint8 -> (n, 4) uint64 view, for XOR + popcount Hamming distances."""
    desc = np.ascontiguousarray(desc, dtype=np.uint8)
    if desc.ndim != 2 or desc.shape[1] != DESCRIPTOR_BYTES:
        raise ValueError(f"expected binary descriptors of shape (n, {DESCRIPTOR_BYTES}), got {desc.shape}")
    return desc.view(np.uint64)


def _hamming(a64: np.ndarray, c64: np.ndarray) -> np.ndarray:
    """Hamming distances (n, k) int32 between packed rows a64 (n, 4) and c64 (k, 4)."""
    out = np.empty((a64.shape[0], c64.shape[0]), np.int32)
    for s in range(0, a64.shape[0], _CHUNK):
        x = a64[s:s + _CHUNK, None, :] ^ c64[None, :, :]
        out[s:s + _CHUNK] = np.bitwise_count(x).sum(axis=-1, dtype=np.int32)
    return out


def _majority(desc: np.ndarray) -> np.ndarray:
    """Bitwise majority (ties -> 1) of uint8 (m, 32) descriptors -> uint8 (32,)."""
    counts = np.unpackbits(desc, axis=1).sum(axis=0)
    return np.packbits((2 * counts >= desc.shape[0]).astype(np.uint8))


def _kmajority(desc: np.ndarray, k: int, rng: np.random.Generator, max_iter: int):
    """k-majority clustering of uint8 (n, 32) descriptors, n > k.

    k-means++ seeding (squared Hamming distance), then Lloyd iterations until the assignment stops
    changing or ``max_iter``. Empty clusters are dropped. Returns (centres uint8 (c, 32), labels (n,)),
    c <= k, where every label is the index of the member's nearest centre (first one on ties).
    """
    d64 = _as_u64(desc)
    n = desc.shape[0]
    centres = [desc[int(rng.integers(n))]]
    min_d = _hamming(d64, _as_u64(centres[0][None])).ravel().astype(np.float64)
    for _ in range(1, k):
        w = np.cumsum(min_d * min_d)
        if w[-1] <= 0:  # every descriptor already coincides with a centre
            break
        i = int(np.searchsorted(w, rng.random() * w[-1], side="right"))
        centres.append(desc[min(i, n - 1)])
        min_d = np.minimum(min_d, _hamming(d64, _as_u64(centres[-1][None])).ravel())
    centres = np.stack(centres)
    labels = np.argmin(_hamming(d64, _as_u64(centres)), axis=1)
    for _ in range(max_iter):
        order = np.argsort(labels, kind="stable")
        bounds = np.searchsorted(labels[order], np.arange(centres.shape[0] + 1))
        new = [_majority(desc[order[bounds[j]:bounds[j + 1]]])
               for j in range(centres.shape[0]) if bounds[j + 1] > bounds[j]]
        centres = np.stack(new)
        new_labels = np.argmin(_hamming(d64, _as_u64(centres)), axis=1)
        if np.array_equal(new_labels, labels):
            break
        labels = new_labels
    # here labels are the nearest-centre assignment under the final centres
    used = np.unique(labels)
    if used.size < centres.shape[0]:  # drop clusters nobody is nearest to; keeps argmin consistent
        remap = np.full(centres.shape[0], -1, np.int64)
        remap[used] = np.arange(used.size)
        centres, labels = centres[used], remap[labels]
    return centres, labels


# ----------------------------------------------------------------------------- the vocabulary


@dataclass
class Vocabulary:
    """A vocabulary tree in flat arrays; node 0 is the root (its centre is unused).

    centres: uint8 (n_nodes, 32), packed binary centre of each node.
    children: int32 (n_nodes, branching), child node ids filled from column 0, -1 where absent.
    word_of_node: int32 (n_nodes,), word id of a leaf, -1 for internal nodes.
    idf: float64 (n_words,), log(N_train_images / n_images_with_word).
    params: training parameters and statistics (JSON-serialisable).
    """

    centres: np.ndarray
    children: np.ndarray
    word_of_node: np.ndarray
    idf: np.ndarray
    branching: int
    depth: int
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        self.centres = np.ascontiguousarray(self.centres, dtype=np.uint8)
        self.children = np.ascontiguousarray(self.children, dtype=np.int32)
        self.word_of_node = np.ascontiguousarray(self.word_of_node, dtype=np.int32)
        self.idf = np.ascontiguousarray(self.idf, dtype=np.float64)
        self._check()

    def _check(self):
        n = self.centres.shape[0]
        problems = []
        if self.centres.ndim != 2 or self.centres.shape[1] != DESCRIPTOR_BYTES or n < 1:
            problems.append(f"centres shape {self.centres.shape}")
        if self.children.shape != (n, self.branching):
            problems.append(f"children shape {self.children.shape} for {n} nodes, branching {self.branching}")
        if self.word_of_node.shape != (n,):
            problems.append(f"word_of_node shape {self.word_of_node.shape}")
        if not problems:
            leaves = self.word_of_node >= 0
            if not np.array_equal(leaves, self.children[:, 0] < 0):
                problems.append("leaves must be exactly the nodes without children")
            if np.sort(self.word_of_node[leaves]).tolist() != list(range(int(leaves.sum()))):
                problems.append("word ids must be 0..n_words-1")
            if self.idf.shape != (int(leaves.sum()),):
                problems.append(f"idf shape {self.idf.shape} for {int(leaves.sum())} words")
            if self.children.size and self.children.max() >= n:
                problems.append("child index out of range")
        if problems:
            raise VocabularyFormatError("inconsistent vocabulary: " + "; ".join(problems))

    @property
    def n_words(self) -> int:
        return int(self.idf.shape[0])

    @property
    def n_nodes(self) -> int:
        return int(self.centres.shape[0])

    @property
    def fingerprint(self) -> str:
        """Short content hash of the tree and weights (e.g. for descriptor-cache keys)."""
        h = hashlib.sha1()
        for a in (self.centres, self.children, self.word_of_node, self.idf):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]

    def transform(self, descriptors: np.ndarray) -> np.ndarray:
        """Word id (int64, (n,)) of each uint8 (n, 32) descriptor: descend to the nearest child per level.

        Vectorised over the descriptors at each level (no Python loop over descriptors).
        """
        d64 = _as_u64(descriptors)
        n = d64.shape[0]
        c64 = self.centres.view(np.uint64)
        cur = np.zeros(n, np.int64)
        for _ in range(self.depth):
            ch = self.children[cur]
            active = np.flatnonzero(ch[:, 0] >= 0)
            if active.size == 0:
                break
            for s in range(0, active.size, _CHUNK):
                rows = active[s:s + _CHUNK]
                chs = ch[rows]
                valid = chs >= 0
                cc = c64[np.where(valid, chs, 0)]  # (m, k, 4)
                dist = np.bitwise_count(d64[rows, None, :] ^ cc).sum(axis=-1, dtype=np.int32)
                dist[~valid] = 8 * DESCRIPTOR_BYTES + 1
                cur[rows] = chs[np.arange(rows.size), np.argmin(dist, axis=1)]
        words = self.word_of_node[cur].astype(np.int64)
        if n and words.min() < 0:  # cannot happen for a tree that passed _check
            raise VocabularyFormatError("descent ended at an internal node")
        return words

    # ------------------------------------------------------------------ persistence

    def save(self, path: str | os.PathLike) -> Path:
        """Write an .npz (atomically: temp file then rename); returns the path written."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, format_version=np.int64(FORMAT_VERSION), centres=self.centres,
                         children=self.children, word_of_node=self.word_of_node, idf=self.idf,
                         branching=np.int64(self.branching), depth=np.int64(self.depth),
                         params=np.array(json.dumps(self.params, sort_keys=True)))
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Vocabulary":
        """Read a file written by :meth:`save`; refuses other format versions."""
        path = Path(path)
        try:
            z = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            if isinstance(e, FileNotFoundError):
                raise
            raise VocabularyFormatError(f"{path}: not a vocabulary .npz file ({e})") from e
        with z:
            if "format_version" not in z.files:
                raise VocabularyFormatError(f"{path}: no format_version; not a vocabulary file")
            version = int(z["format_version"])
            if version != FORMAT_VERSION:
                raise VocabularyFormatError(
                    f"{path}: vocabulary format version {version}, but this code reads version "
                    f"{FORMAT_VERSION}; rebuild it with `python -m eval.vocabulary`")
            missing = {"centres", "children", "word_of_node", "idf", "branching", "depth",
                       "params"} - set(z.files)
            if missing:
                raise VocabularyFormatError(f"{path}: missing arrays {sorted(missing)}")
            return cls(centres=z["centres"], children=z["children"], word_of_node=z["word_of_node"],
                       idf=z["idf"], branching=int(z["branching"]), depth=int(z["depth"]),
                       params=json.loads(str(z["params"])))


# ----------------------------------------------------------------------------- training


def build_tree(descriptors: np.ndarray, branching: int = DEFAULT_BRANCHING, depth: int = DEFAULT_DEPTH,
               seed: int = 0, max_iter: int = DEFAULT_MAX_ITER):
    """Hierarchical k-majority tree over uint8 (n, 32) descriptors, built breadth first.

    Returns (centres, children, word_of_node) as for :class:`Vocabulary`.
    """
    if branching < 2 or depth < 1:
        raise ValueError(f"need branching >= 2 and depth >= 1, got {branching}, {depth}")
    desc = np.ascontiguousarray(descriptors, dtype=np.uint8)
    _as_u64(desc)  # shape check
    if desc.shape[0] == 0:
        raise ValueError("no descriptors to train a vocabulary on")
    rng = np.random.default_rng(seed)
    centres = [np.zeros(DESCRIPTOR_BYTES, np.uint8)]
    children: list[list[int]] = [[]]
    queue = deque([(0, np.arange(desc.shape[0]), 0)])
    while queue:
        node, members, level = queue.popleft()
        sub = desc[members]
        if level >= depth or (sub == sub[0]).all():
            continue  # leaf
        if members.size <= branching:
            uniq = np.unique(sub, axis=0)  # each distinct descriptor becomes a leaf
            for c in uniq:
                children[node].append(len(centres))
                centres.append(c)
                children.append([])
            continue
        cen, labels = _kmajority(sub, branching, rng, max_iter)
        order = np.argsort(labels, kind="stable")
        bounds = np.searchsorted(labels[order], np.arange(cen.shape[0] + 1))
        for j in range(cen.shape[0]):
            child = len(centres)
            children[node].append(child)
            centres.append(cen[j])
            children.append([])
            queue.append((child, members[order[bounds[j]:bounds[j + 1]]], level + 1))
    n = len(centres)
    table = np.full((n, branching), -1, np.int32)
    for i, ch in enumerate(children):
        table[i, :len(ch)] = ch
    leaves = table[:, 0] < 0
    word_of_node = np.full(n, -1, np.int32)
    word_of_node[leaves] = np.arange(int(leaves.sum()), dtype=np.int32)
    return np.stack(centres), table, word_of_node


def compute_idf(vocab_or_transform, per_image_descriptors: Sequence[np.ndarray], n_words: int) -> np.ndarray:
    """idf(w) = log(N / n_w) over the given images (n_w clipped to >= 1)."""
    transform = getattr(vocab_or_transform, "transform", vocab_or_transform)
    df = np.zeros(n_words, np.int64)
    for d in per_image_descriptors:
        if len(d):
            df[np.unique(transform(d))] += 1
    n_images = max(len(per_image_descriptors), 1)
    return np.log(n_images / np.maximum(df, 1)).astype(np.float64)


def train_vocabulary(image_paths: Iterable[str | os.PathLike], branching: int = DEFAULT_BRANCHING,
                     depth: int = DEFAULT_DEPTH, max_descriptors: int = DEFAULT_MAX_DESCRIPTORS,
                     seed: int = 0, per_image: int | None = DEFAULT_PER_IMAGE,
                     nfeatures: int = DEFAULT_NFEATURES, max_iter: int = DEFAULT_MAX_ITER,
                     verbose: bool = False) -> Vocabulary:
    """Train a vocabulary on image files (see the module docstring for the subsampling).

    ``per_image=None`` uses every feature of every image (then only ``max_descriptors`` caps).
    Unreadable files are skipped with a warning and do not count towards N.
    """
    paths = [Path(p) for p in image_paths]
    rng = np.random.default_rng(seed)
    orb = make_orb(nfeatures)
    t0 = time.perf_counter()
    all_desc: list[np.ndarray] = []
    sample: list[np.ndarray] = []
    skipped = 0
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            skipped += 1
            warnings.warn(f"vocabulary training: cannot read {p}; skipped")
            continue
        d = orb_descriptors(img, orb, name=str(p))
        all_desc.append(d)
        if per_image is not None and len(d) > per_image:
            d = d[np.sort(rng.choice(len(d), per_image, replace=False))]
        sample.append(d)
    if not all_desc:
        raise ValueError("vocabulary training: no readable images")
    train = np.concatenate(sample) if sample else np.zeros((0, DESCRIPTOR_BYTES), np.uint8)
    if train.shape[0] > max_descriptors:
        train = train[np.sort(rng.choice(train.shape[0], max_descriptors, replace=False))]
    t1 = time.perf_counter()
    if verbose:
        print(f"ORB on {len(all_desc)} images: {t1 - t0:.1f} s; clustering {train.shape[0]} descriptors",
              file=sys.stderr, flush=True)
    centres, children, word_of_node = build_tree(train, branching, depth, seed=seed, max_iter=max_iter)
    t2 = time.perf_counter()
    n_words = int((word_of_node >= 0).sum())
    probe = Vocabulary(centres, children, word_of_node, np.zeros(n_words), branching, depth)
    idf = compute_idf(probe, all_desc, n_words)
    t3 = time.perf_counter()
    if verbose:
        print(f"tree: {t2 - t1:.1f} s, {n_words} words; idf on all features: {t3 - t2:.1f} s",
              file=sys.stderr, flush=True)
    params = dict(branching=branching, depth=depth, max_descriptors=int(max_descriptors), seed=seed,
                  per_image=per_image, nfeatures=nfeatures, max_iter=max_iter,
                  n_train_images=len(all_desc), n_skipped_images=skipped,
                  n_cluster_descriptors=int(train.shape[0]),
                  n_idf_descriptors=int(sum(len(d) for d in all_desc)))
    return Vocabulary(centres, children, word_of_node, idf, branching, depth, params)


# ----------------------------------------------------------------------------- default + cache




def cache_file_name(branching: int = DEFAULT_BRANCHING, depth: int = DEFAULT_DEPTH,
                    nfeatures: int = DEFAULT_NFEATURES, per_image: int | None = DEFAULT_PER_IMAGE,
                    max_descriptors: int = DEFAULT_MAX_DESCRIPTORS, seed: int = 0,
                    max_iter: int = DEFAULT_MAX_ITER) -> str:
    per = "all" if per_image is None else str(per_image)
    return (f"orb_vocab_v{FORMAT_VERSION}_k{branching}_L{depth}_f{nfeatures}_p{per}"
            f"_m{max_descriptors}_it{max_iter}_s{seed}.npz")


# `python -m eval.vocabulary --out eval/data/<cache file name>` rebuilt the shipped file (0.9 MB)
BUNDLED_DIR = Path(__file__).with_name("data")


def default_vocabulary(train_dir: str | os.PathLike | None = None,
                       cache_dir: str | os.PathLike | None = None, *,
                       branching: int = DEFAULT_BRANCHING, depth: int = DEFAULT_DEPTH,
                       nfeatures: int = DEFAULT_NFEATURES, per_image: int | None = DEFAULT_PER_IMAGE,
                       max_descriptors: int = DEFAULT_MAX_DESCRIPTORS, seed: int = 0,
                       max_iter: int = DEFAULT_MAX_ITER, verbose: bool = False) -> Vocabulary:
    """The cached vocabulary for these parameters, training (once) on the training images if needed.

    The cache key is the parameter set only (the file name); the training directory is recorded in
    the file's params but a cached file is reused even if ``train_dir`` differs.
    """
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    name = cache_file_name(branching, depth, nfeatures, per_image, max_descriptors, seed, max_iter)
    path = cache / name
    if path.is_file():
        return Vocabulary.load(path)
    if (BUNDLED_DIR / name).is_file():  # the default vocabulary ships with the package (built by main())
        return Vocabulary.load(BUNDLED_DIR / name)
    train_dir = Path(train_dir) if train_dir is not None else default_train_dir()
    images = list_images(train_dir) if train_dir.is_dir() else []
    if not images:
        raise FileNotFoundError(
            f"no cached vocabulary at {path} and no training images under {train_dir}; "
            "set LANDMARKS_TRAIN_DIR or run `python -m eval.vocabulary --train-dir DIR`")
    vocab = train_vocabulary(images, branching, depth, max_descriptors, seed, per_image, nfeatures,
                             max_iter, verbose=verbose)
    vocab.params["train_dir"] = str(train_dir.resolve())
    vocab.save(path)
    return vocab


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.vocabulary",
                                 description="Train the ORB bag-of-words vocabulary tree and save it.")
    ap.add_argument("--train-dir", type=Path, default=None,
                    help="training images (default: $LANDMARKS_TRAIN_DIR or ../shared/data/train_images)")
    ap.add_argument("--out", type=Path, default=None,
                    help="output .npz (default: the cache file that default_vocabulary() loads)")
    ap.add_argument("--branching", type=int, default=DEFAULT_BRANCHING,
                    help=f"children per node of the tree (default {DEFAULT_BRANCHING})")
    ap.add_argument("--depth", type=int, default=DEFAULT_DEPTH,
                    help=f"levels of the tree: up to branching^depth words (default {DEFAULT_DEPTH})")
    ap.add_argument("--nfeatures", type=int, default=DEFAULT_NFEATURES,
                    help=f"ORB features detected per image (default {DEFAULT_NFEATURES})")
    ap.add_argument("--per-image", type=int, default=DEFAULT_PER_IMAGE,
                    help=f"features sampled per image for clustering, 0 = all (default {DEFAULT_PER_IMAGE})")
    ap.add_argument("--max-descriptors", type=int, default=DEFAULT_MAX_DESCRIPTORS,
                    help=f"cap on the descriptors clustered, sampled at random (default {DEFAULT_MAX_DESCRIPTORS:,})")
    ap.add_argument("--max-iter", type=int, default=DEFAULT_MAX_ITER,
                    help=f"k-majority iterations per node at most (default {DEFAULT_MAX_ITER})")
    ap.add_argument("--seed", type=int, default=0,
                    help="random seed of the sampling and of the cluster starts (default 0)")
    args = ap.parse_args(argv)
    per_image = args.per_image if args.per_image > 0 else None
    train_dir = args.train_dir if args.train_dir is not None else default_train_dir()
    out = args.out if args.out is not None else default_cache_dir() / cache_file_name(
        args.branching, args.depth, args.nfeatures, per_image, args.max_descriptors, args.seed, args.max_iter)
    images = list_images(train_dir) if train_dir.is_dir() else []
    if not images:
        print(f"error: no images under {train_dir}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    vocab = train_vocabulary(images, args.branching, args.depth, args.max_descriptors, args.seed,
                             per_image, args.nfeatures, args.max_iter, verbose=True)
    vocab.params["train_dir"] = str(train_dir.resolve())
    elapsed = time.perf_counter() - t0
    vocab.save(out)
    print(f"trained on {vocab.params['n_train_images']} images in {elapsed:.1f} s: "
          f"{vocab.n_words} words, {vocab.n_nodes} nodes -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
