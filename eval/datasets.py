"""Evaluation datasets: a database and a query image list plus a boolean ground-truth matrix.

Three ways to get one:

* :func:`folders` — any two image folders, with ground truth from an index tolerance (for
  aligned traversals) or from a CSV of ``query_filename,database_filename`` rows;
* :func:`gardens_point_mini` — ten day/night pairs kept next to the repository, so that the whole
  pipeline can be checked offline in seconds;
* :func:`gardens_point` — the Gardens Point Walking benchmark (3 traversals x 200 images),
  downloaded once into the data root when it is missing.

``ground_truth[i, j]`` is True when query ``i`` and database image ``j`` show the same place.
"""
from __future__ import annotations

import csv
import os
import shutil
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calc_core.data import IMAGE_SUFFIXES
from landmarks.images import list_images, natural_key, subfolder_note   # noqa: F401  (part of this module's API)
from landmarks.download import (NO_DOWNLOAD_ENV, DownloadError, checksum_matches, download, downloads_vetoed,
                                missing_folders, remove_empty, safe_extract, user_cache_dir)


REPO_ROOT = Path(__file__).resolve().parents[1]


def beside_repo_data() -> Path:
    """A development checkout's data folder, ../shared/data beside the repository."""
    return REPO_ROOT.parent / "shared" / "data"


ENV_DATA_ROOT = "LANDMARKS_DATA_ROOT"
ENV_GP_MINI = "LANDMARKS_GP_MINI"
ENV_NO_DOWNLOAD = NO_DOWNLOAD_ENV  # "1"/"true"/"yes"/"on": never download (landmarks.download)
GP_MINI_NAME = "gardens_point_mini"

# Gardens Point Walking (Sünderhauf et al.): the same campus walk three times, 200 frames each,
# frame i of every traversal showing the same place. Published on Zenodo, record 4590133
# (https://zenodo.org/records/4590133); the TU Chemnitz copy is the one used by the tutorial code
# of Schubert et al., "Visual Place Recognition: A Tutorial".
GP_TRAVERSALS = ("day_left", "day_right", "night_right")
GP_IMAGES_PER_TRAVERSAL = 200
# (archive file name, URL, checksum): Zenodo's archive has the MD5 that other public tools check;
# the TU Chemnitz copy has none published, so its extracted layout is what vouches for it (the
# three traversal folders with GP_IMAGES_PER_TRAVERSAL images each, checked for every archive).
GP_SOURCES = (
    ("GardensPointWalking.zip", "https://zenodo.org/records/4590133/files/GardensPointWalking.zip?download=1",
     "md5:1284fe9747dd5cb3e6c3358b37ae361f"),
    ("GardensPoint_Walking.zip", "https://www.tu-chemnitz.de/etit/proaut/datasets/GardensPoint_Walking.zip", None),
)
GP_ARCHIVE_NAMES = tuple(name for name, _, _ in GP_SOURCES)   # both accepted when placed by hand
GP_ARCHIVE_NAME = GP_ARCHIVE_NAMES[1]
# the published checksum of an archive by its file name (Zenodo's name: its MD5)
GP_ARCHIVE_CHECKSUMS = {name: checksum for name, _, checksum in GP_SOURCES}
GP_EXTRACT_DIR = "GardensPoint"


@dataclass
class Dataset:
    """Database and query images with their ground truth, ready for evaluation."""

    name: str
    database: list[Path]
    queries: list[Path]
    ground_truth: np.ndarray  # (n_queries, n_database) bool
    pair: str | None = None  # "database:query" traversal names, where that applies
    tolerance: int | None = None  # index tolerance the ground truth was built with, if any
    # which run of consecutive frames each query belongs to (sequence matching never crosses
    # from one to the next), e.g. 0 for the queries and 1 for a folder of unmatched ones; None: one
    query_runs: np.ndarray | None = None
    # what the user should know about how the ground truth was read (said before the results)
    notes: list[str] = field(default_factory=list)

    def __post_init__(self):
        self.ground_truth = np.asarray(self.ground_truth, dtype=bool)
        expected = (len(self.queries), len(self.database))
        if self.ground_truth.shape != expected:
            raise ValueError(f"dataset {self.name!r}: ground truth has shape "
                             f"{self.ground_truth.shape}, expected (queries, database) = "
                             f"{expected}")


# ----------------------------------------------------------------------------------------------
# small pure helpers


def tolerance_ground_truth(n_queries: int, n_database: int, tolerance: int) -> np.ndarray:
    """(n_queries, n_database) matrix, True where |query index - database index| <= tolerance.

    For traversals recorded frame-aligned, where query i and database i are the same place and
    neighbouring frames are a few metres away.
    """
    if tolerance < 0:
        raise ValueError(f"tolerance must be >= 0, got {tolerance}")
    if n_queries < 0 or n_database < 0:
        raise ValueError(f"image counts must be >= 0, got {n_queries} and {n_database}")
    q = np.arange(n_queries)[:, None]
    d = np.arange(n_database)[None, :]
    return np.abs(q - d) <= tolerance


def _file_names(items: Iterable[str | os.PathLike]) -> list[str]:
    return [Path(item).name for item in items]


# ----------------------------------------------------------------------------------------------
# CSV ground truth


def read_match_rows(path: str | os.PathLike) -> list[tuple[int, str, str]]:
    """(line number, query filename, database filename) for every data row of a match CSV.

    Blank lines are skipped; a first row ``query,database`` (or ``query_filename,database_filename``)
    is a header. An empty database cell
    (``query.jpg,``) declares a query whose place is not in the database (database filename "").
    Anything else that is not two cells with a query filename is an error naming the file and line.
    """
    path = Path(path)
    rows: list[tuple[int, str, str]] = []
    header_allowed = True
    if path.is_dir() or not path.exists():   # one line naming it, not a bare "[Errno 2]" (a pipe is fine)
        raise ValueError(f"ground truth {path}: {'a folder, not a CSV file' if path.is_dir() else 'no such file'}")
    with open(path, newline="", encoding="utf-8-sig") as f:
        reader = csv.reader(f)
        try:
            for raw in reader:
                cells = [c.strip() for c in raw]
                if not any(cells):
                    continue
                if header_allowed and [c.lower() for c in cells] in (["query", "database"],
                                                                      ["query_filename", "database_filename"]):
                    header_allowed = False
                    continue
                header_allowed = False
                if len(cells) != 2 or not cells[0]:
                    raise ValueError(f"{path}, line {reader.line_num}: expected "
                                     f"'query_filename,database_filename', got {','.join(raw)!r}")
                rows.append((reader.line_num, cells[0], cells[1]))
        except (csv.Error, UnicodeDecodeError) as exc:   # an unbalanced quote; a file that is not UTF-8
            raise ValueError(f"{path}, after line {reader.line_num}: not a readable CSV ({exc})") from None
    if not rows:
        raise ValueError(f"ground truth {path}: no 'query_filename,database_filename' rows")
    return rows


def csv_ground_truth(path: str | os.PathLike, query_names: Sequence[str | os.PathLike],
                     db_names: Sequence[str | os.PathLike],
                     rows: list[tuple[int, str, str]] | None = None) -> np.ndarray:
    """Ground-truth matrix from a CSV of ``query_filename,database_filename`` rows.

    A query may appear on several rows (several true matches), on a row with an empty database
    cell (declared without a true match: its place is not in the database) or on none (also no
    true match). The metrics count a query without a match as one that cannot be answered
    correctly, and report how a calibrated relocaliser treats such queries (metrics.open_set_metrics).
    Names are file names, so paths may be passed too. ``rows``: :func:`read_match_rows` of
    ``path`` when the caller has read them (a pipe can be read once).
    """
    q_index = {name: i for i, name in enumerate(_file_names(query_names))}
    d_index = {name: j for j, name in enumerate(_file_names(db_names))}
    gt = np.zeros((len(q_index), len(d_index)), dtype=bool)
    declared_unmatched: dict[str, int] = {}
    for line, q_name, d_name in read_match_rows(path) if rows is None else rows:
        if q_name not in q_index:
            raise ValueError(f"{path}, line {line}: unknown query filename {q_name!r} "
                             f"(not among the {len(q_index)} query images)")
        if not d_name:
            declared_unmatched.setdefault(q_name, line)
            continue
        if d_name not in d_index:
            raise ValueError(f"{path}, line {line}: unknown database filename {d_name!r} "
                             f"(not among the {len(d_index)} database images)")
        gt[q_index[q_name], d_index[d_name]] = True
    for q_name, line in declared_unmatched.items():
        if gt[q_index[q_name]].any():
            raise ValueError(f"{path}, line {line}: query {q_name!r} is declared without a match "
                             f"but another row gives it one")
    if not gt.any():   # every metric would be 0 and no threshold could be calibrated
        raise ValueError(f"ground truth {path}: no query has a true match among the database images")
    return gt


# ----------------------------------------------------------------------------------------------
# folders


def _non_empty_images(directory: Path, role: str) -> list[Path]:
    images = list_images(directory)
    if not images:
        raise ValueError(f"the {role} folder {directory} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})"
                         + subfolder_note(directory))
    return images


def folders(database_dir: str | os.PathLike, queries_dir: str | os.PathLike,
            tolerance: int | None = None, ground_truth_csv: str | os.PathLike | None = None,
            name: str | None = None, unmatched_dir: str | os.PathLike | None = None) -> Dataset:
    """A dataset from two image folders; give exactly one of ``tolerance`` or ``ground_truth_csv``.

    ``tolerance`` suits frame-aligned traversals (query i matches database i +- tolerance);
    the CSV suits everything else. ``unmatched_dir``: more queries, after the others, whose places
    are not in the database (open-set rejection); their file names must differ from the queries'.
    """
    if (tolerance is None) == (ground_truth_csv is None):
        raise ValueError("folders() needs exactly one of tolerance= (aligned traversals) or "
                         "ground_truth_csv= (query_filename,database_filename rows)")
    database_dir, queries_dir = Path(database_dir), Path(queries_dir)
    if database_dir.is_dir() and database_dir.resolve() == queries_dir.resolve():
        raise ValueError(f"{queries_dir}: the queries are the database folder, so every query would find itself; "
                         f"name two traversals of the places")
    database = _non_empty_images(database_dir, "database")
    queries = _non_empty_images(queries_dir, "query")
    notes = []
    if tolerance is not None:
        gt = tolerance_ground_truth(len(queries), len(database), tolerance)
    else:
        rows = read_match_rows(ground_truth_csv)
        gt = csv_ground_truth(ground_truth_csv, queries, database, rows)
        on_a_row = {q for _, q, _ in rows}
        if missing := [p.name for p in queries if p.name not in on_a_row]:   # a forgotten row looks like a declared one
            notes.append(f"{ground_truth_csv}: {len(missing)} of the {len(queries)} queries have no row "
                         f"({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''}); they count as queries "
                         f"without a true match, as a row with an empty database cell declares one")
    if unmatched_dir is not None:
        unmatched = _non_empty_images(Path(unmatched_dir), "unmatched query")
        clash = sorted({p.name for p in unmatched} & {p.name for p in queries})
        if clash:
            raise ValueError(f"{unmatched_dir}: file names also among the queries in {queries_dir}: "
                             f"{', '.join(clash[:5])} (query names must be unique)")
        runs = np.r_[np.zeros(len(queries), np.int64), np.ones(len(unmatched), np.int64)]
        queries = queries + unmatched
        gt = np.concatenate([gt, np.zeros((len(unmatched), len(database)), bool)])
    else:
        runs = None
    return Dataset(name=name or "folders", database=database,
                   queries=queries, ground_truth=gt, pair=f"{database_dir.name}:{queries_dir.name}",
                   tolerance=tolerance, query_runs=runs, notes=notes)


def ground_truth_notes(dataset: Dataset, sequence_length: int = 1) -> list[str]:
    """The dataset's own notes, then what makes its metrics mean little: queries whose every
    database image is a true match (a tolerance as long as the map), and sequences longer than
    the runs of queries they slide over."""
    notes = list(dataset.notes)
    gt = dataset.ground_truth
    if gt.shape[1] > 1 and (n_all := int(gt.all(axis=1).sum())):
        why = f" (tolerance {dataset.tolerance}, {gt.shape[1]} database images)" if dataset.tolerance is not None else ""
        notes.append(f"{n_all} of the {gt.shape[0]} queries count every database image as a true match{why}: "
                     f"every metric of theirs is 1")
    runs = dataset.query_runs if dataset.query_runs is not None else np.zeros(len(dataset.queries), np.int64)
    longest = int(np.bincount(runs).max(initial=0))
    if sequence_length > longest > 0:
        notes.append(f"sequence length {sequence_length} is longer than the {longest} queries of the longest run: "
                     f"no path has more than {longest} frames")
    return notes


# ----------------------------------------------------------------------------------------------
# where data lives


def data_root(explicit: str | os.PathLike | None = None) -> Path:
    """Folder that holds downloaded datasets: ``explicit``, else $LANDMARKS_DATA_ROOT, else the
    user cache (:func:`landmarks.download.user_cache_dir`: ``$XDG_CACHE_HOME/landmarks``, on
    Linux by default ``~/.cache/landmarks``). Not created here.
    """
    if explicit is not None:
        return Path(explicit).expanduser()
    from_env = os.environ.get(ENV_DATA_ROOT, "").strip()
    return Path(from_env).expanduser() if from_env else user_cache_dir()


_resolve_data_root = data_root  # gardens_point()'s `data_root` argument shadows the function


# ----------------------------------------------------------------------------------------------
# Gardens Point mini (offline)


def gp_mini_candidates(root: str | os.PathLike | None = None,
                       data_root: str | os.PathLike | None = None) -> list[Path]:
    """Where gardens_point_mini is looked for, in order: ``root`` (``--mini-dir``), else
    $LANDMARKS_GP_MINI, else ``<data root>/gardens_point_mini`` (``data_root``: ``--data-root``, see
    :func:`data_root`), then ``../shared/data/gardens_point_mini`` beside the repository.

    An explicit folder or $LANDMARKS_GP_MINI is the only candidate: silently using other data
    than the one asked for would make results misleading. The first candidate is where the set
    is downloaded to.
    """
    if root is not None:
        return [Path(root).expanduser()]
    from_env = os.environ.get(ENV_GP_MINI, "").strip()
    if from_env:
        return [Path(from_env).expanduser()]
    return [_resolve_data_root(data_root) / GP_MINI_NAME,
            beside_repo_data() / GP_MINI_NAME]


# The sample set of Schubert et al.'s VPR tutorial (public repository MubarizZaffar/VPR_Tutorial):
# its query/ images are our day/, its ref/ images our night/; SHA-256 of the 20 files.
GP_MINI_URL = ("https://raw.githubusercontent.com/MubarizZaffar/VPR_Tutorial/"
               "432bee39998e48f9ffb4e8e45fc0cb6a8bb01c98/sample_dataset/{folder}/{name}")
GP_MINI_SOURCE_FOLDER = {"day": "query", "night": "ref"}
GP_MINI_FILES = {
    "day/0.jpg": "849ee96fc00ef5c55bdaa212d86ea434f351d8d633f48273093f6b70eccb386e",
    "day/1.jpg": "51012ee78d57b3aab94eb30682b3b8b2c3ae8bdde6d5dfe32143159fdcbd0393",
    "day/2.jpg": "f186c6c070750e2f1738f0a497f00ad3253fb848488d5bcc5bb78f0bbab24716",
    "day/3.jpg": "8db66b832a4c67edf7690579978529e1e68ebb6f0c86539e594aee8314e78b22",
    "day/4.jpg": "77853da140a3845b0038dd5b48c99d5e5b6069343c6f64beaeaf8c65a6da33ba",
    "day/5.jpg": "c40d176d575dfa1b4ab95840a3983a8ff41bc20234f35d09b63f0743424153e3",
    "day/6.jpg": "fd65b5be51f6d1b8c8f9b4ed185a61c5d4eb84de23bda9ed76e79023fb8e64bc",
    "day/7.jpg": "091e8d1d75ed25412e96e04230e424a277911a3c1464456ccee0a84a4682a633",
    "day/8.jpg": "65a888763c13b57dcf6abf1f24da52903e483562ed430f69de956e6244dc1e30",
    "day/9.jpg": "025a756288c1c46b93aea049a812ca726e0bf1c5c9748210b9a8078fc0902711",
    "night/0.jpg": "e7a980270a68f64564f4102e17c28374d4b20ff3caf491546793a33c7dc07695",
    "night/1.jpg": "d1cadb66aede4a0a11865e9b8ac77336b948781df439f2958199a0bf27d9033f",
    "night/2.jpg": "6917d6860052fad8fa15dba57996752f36e58bc0f83f24cd92a6e735cac73aa2",
    "night/3.jpg": "4e5b9e2838fbdb73d15c38d036b3bd590acffaf34138a51f6d29a65251977221",
    "night/4.jpg": "5e8433e320ef6abfc82bf2ca121ae3ccdb3d7a8bd216ea8a5fcbaa9bc2cd2828",
    "night/5.jpg": "b3ce4bd69e1a4800b93e61d184e655e77cf338975656cde2032c9c53fa5af636",
    "night/6.jpg": "7a5ee01276abcbccba7818ac9f3633c39eeecc6c07616d27b3151669bacf1367",
    "night/7.jpg": "1f643342100f0a33f33d1662965b884aa02e9e77cfd5db3679d5fcd4cf932296",
    "night/8.jpg": "74c83221f6d3de0949aa9a408aa0580b4bcd2e9c21d04fc92635e47d716a21f2",
    "night/9.jpg": "a90678ccf9d89f82b4ef39bee26d419fb9e14651df685a2bc7b511e856312491",
}


# what the offline user of gardens_point_mini can do instead of the download, CLI and Python alike
GP_MINI_BY_HAND = (f"it holds day/ and night/, each with 0.jpg..9.jpg; or pass --mini-dir DIR (Python: root=DIR) "
                   f"or set ${ENV_GP_MINI} for such a folder elsewhere, or --data-root DIR (Python: data_root=DIR) "
                   f"for a data root holding {GP_MINI_NAME}/; with no BING model files in the user cache, "
                   f"--bing-dir names the folder of ObjNessB2W8*.yml.gz too")


def fetch_gardens_point_mini(dest: Path, url: str | None = None) -> Path:
    """Download the 20 sample images into ``dest/{day,night}/``, each checked against its SHA-256
    (``url`` takes {folder} and {name}; default GP_MINI_URL). They are fetched into a staging
    folder beside ``dest`` and moved into place only when all 20 are verified, so a failed or
    interrupted fetch never leaves a half set that looks complete."""
    url = url or GP_MINI_URL
    if dest.exists():
        raise ValueError(f"{dest} exists but does not hold day/ and night/: move it away to download "
                         f"{GP_MINI_NAME} again")
    made = missing_folders(dest.parent)   # removed again if the fetch fails
    dest.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{GP_MINI_NAME}-fetching-", dir=dest.parent))
    try:
        for relative, digest in GP_MINI_FILES.items():
            folder, name = relative.split("/")
            try:
                download(url.format(folder=GP_MINI_SOURCE_FOLDER[folder], name=name), staging / relative,
                         f"sha256:{digest}", progress=False)
            except DownloadError as err:
                raise DownloadError(f"{GP_MINI_NAME} ({relative} of its {len(GP_MINI_FILES)} images)", err.source,
                                    dest, err.reason, hint=GP_MINI_BY_HAND) from None
        os.replace(staging, dest)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        remove_empty(made)   # nothing once dest is in place
    return dest


def found_elsewhere_line(data_root: str | os.PathLike | None, candidates: list[Path], found: Path | None) -> str | None:
    """The one line that says gardens_point_mini came from elsewhere than the --data-root the
    user named (``../shared``, say), or None: otherwise results look like they were made on the
    data root's copy."""
    if data_root is None or found is None or found == candidates[0]:
        return None
    return f"{GP_MINI_NAME}: not under --data-root {data_root}; using the one found at {found}"


def gardens_point_mini(root: str | os.PathLike | None = None, download: bool = True,
                       data_root: str | os.PathLike | None = None, log=None) -> Dataset:
    """Ten Gardens Point places, night (database) against day (queries); query i <-> database i.

    Layout: ``night/0.jpg..9.jpg`` and ``day/0.jpg..9.jpg``. Looked for where
    :func:`gp_mini_candidates` says (``root``: ``--mini-dir``; ``data_root``: ``--data-root``);
    when found nowhere (and no folder was named explicitly) it is downloaded into
    ``<data root>/gardens_point_mini`` with checksums, unless ``download=False`` (``--no-download``)
    or $LANDMARKS_NO_DOWNLOAD is set. When it is not found, the error is one line. ``log`` gets
    the line that says where it was found when that is not under ``data_root``.
    """
    candidates = gp_mini_candidates(root, data_root)
    found = next((c for c in candidates if (c / "night").is_dir() and (c / "day").is_dir()), None)
    if log and (line := found_elsewhere_line(data_root, candidates, found)):
        log(line)
    from_env = root is None and os.environ.get(ENV_GP_MINI, "").strip()
    veto = download_veto(download)
    if found is None and root is None and not from_env and veto is None:
        found = fetch_gardens_point_mini(candidates[0])
    if found is None:
        if root is not None or from_env:
            named = f" (${ENV_GP_MINI})" if from_env else ""
            raise FileNotFoundError(f"{GP_MINI_NAME} not found at {candidates[0]}{named}: that folder "
                                    f"must hold night/ and day/ image folders (0.jpg..9.jpg)")
        raise FileNotFoundError(
            f"{GP_MINI_NAME} not found in {' or '.join(map(str, candidates))} and downloading is off "
            f"({veto}): put it by hand at {candidates[0]}; {GP_MINI_BY_HAND}")   # as a failed download says
    database = _non_empty_images(found / "night", "database")
    queries = _non_empty_images(found / "day", "query")
    if [p.stem for p in database] != [p.stem for p in queries]:
        raise ValueError(f"{found}: night/ and day/ must hold the same file names "
                         f"(query i is matched to database i)")
    return Dataset(name=GP_MINI_NAME, database=database, queries=queries,
                   ground_truth=tolerance_ground_truth(len(queries), len(database), 0),
                   pair="night:day", tolerance=0)


# ----------------------------------------------------------------------------------------------
# Nordland summer -> winter (offline development set)

NORDLAND_SW20_NAME = "nordland_sw20"


def nordland_sw20(root: str | os.PathLike, unmatched: bool = False) -> Dataset:
    """Nordland railway frames: summer ``database/`` (20 true places among 54), winter-dusk
    ``query/``, pairs in ``ground_truth.csv``; with ``unmatched``, also the 10 queries of
    ``query_unmatched/`` whose places are not in the database. Needs no network."""
    root = Path(root)
    ds = folders(root / "database", root / "query", ground_truth_csv=root / "ground_truth.csv",
                 name=NORDLAND_SW20_NAME, unmatched_dir=root / "query_unmatched" if unmatched else None)
    ds.pair = "summer:winter"
    return ds


# ----------------------------------------------------------------------------------------------
# Gardens Point Walking (downloaded)


def parse_gp_pair(pair: str) -> tuple[str, str]:
    """``"database:query"`` -> (database traversal, query traversal), validated."""
    accepted = ", ".join(GP_TRAVERSALS)
    parts = [p.strip() for p in pair.split(":")]
    if len(parts) == 2 and (unknown := [p for p in parts if p not in GP_TRAVERSALS]):
        raise ValueError(f"Gardens Point pair {pair!r}: {unknown[0]!r} is not one of its traversals, "
                         f"{accepted} (e.g. 'day_left:night_right')")
    if len(parts) != 2:
        raise ValueError(f"Gardens Point pair must be 'database:query' with both names among "
                         f"{accepted} (e.g. 'day_left:night_right'), got {pair!r}")
    if parts[0] == parts[1]:   # every query would be its own database image
        raise ValueError(f"Gardens Point pair {pair!r}: database and queries must be different traversals")
    return parts[0], parts[1]


GP_SEARCH_DEPTH = 4   # folder levels below the data root searched for the traversal folders


def find_gardens_point_dir(root: Path, max_depth: int = GP_SEARCH_DEPTH) -> Path | None:
    """The folder holding ``day_left/``, ``day_right/`` and ``night_right/``, however an archive
    nests them: ``root`` or a folder up to ``max_depth`` levels below it, shallowest first (in
    name order), hidden folders (``.*``, ``__MACOSX``) and the traversals' own folders skipped.
    Where no folder holds all three, the shallowest holding any of them (its layout is then
    reported as incomplete); None when there is none.
    """
    level = [root] if root.is_dir() else []
    partial = None
    for _ in range(max_depth + 1):
        for folder in level:
            present = [(folder / t).is_dir() for t in GP_TRAVERSALS]
            if all(present):
                return folder
            if partial is None and any(present):
                partial = folder
        level = [sub for folder in level for sub in _searched_subfolders(folder)]
    return partial


def _searched_subfolders(folder: Path) -> list[Path]:
    """Sub-folders that may hold the traversals, in name order (an unreadable folder has none)."""
    try:
        with os.scandir(folder) as entries:
            return sorted(Path(e.path) for e in entries if e.is_dir() and not e.name.startswith((".", "__"))
                          and e.name not in GP_TRAVERSALS)
    except OSError:
        return []


def gp_layout_problem(gp_dir: Path, expected_count: int | None = None) -> str | None:
    """Why ``gp_dir`` is not a usable Gardens Point layout, or None when it is.

    The traversals are frame-aligned, so they must hold equally many images; after a download
    the count must also be the published one, which stands in for the missing checksum.
    """
    counts = {}
    for traversal in GP_TRAVERSALS:
        folder = gp_dir / traversal
        if not folder.is_dir():
            return f"{folder} is missing"
        counts[traversal] = len(list_images(folder))
    described = ", ".join(f"{t}: {n}" for t, n in counts.items())
    if len(set(counts.values())) != 1 or 0 in counts.values():
        return f"the traversals must hold equally many images (>0), found {described}"
    if expected_count is not None and counts[GP_TRAVERSALS[0]] != expected_count:
        return f"expected {expected_count} images per traversal, found {described}"
    return None


def download_veto(download_arg: bool) -> str | None:
    """What forbids downloading, as a user would name it: ``--no-download`` (``download_arg``
    False), ``$LANDMARKS_NO_DOWNLOAD``, both, or None when downloading is allowed."""
    env = os.environ.get(ENV_NO_DOWNLOAD)
    causes = ([] if download_arg else ["--no-download"]) + ([f"${ENV_NO_DOWNLOAD}={env.strip()}"] if downloads_vetoed() else [])
    return " and ".join(causes) or None


def downloads_allowed(download_arg: bool) -> bool:
    """Downloading needs both the argument and no $LANDMARKS_NO_DOWNLOAD veto."""
    return download_veto(download_arg) is None


def _gp_unavailable(root: Path, reason: str) -> DownloadError:
    """The one error a user sees when Gardens Point is neither present nor downloadable."""
    return DownloadError(
        what="the Gardens Point Walking dataset", source=" or ".join(url for _, url, _ in GP_SOURCES),
        manual_path=root / GP_EXTRACT_DIR, reason=reason,
        hint=(f"That folder should hold {', '.join(t + '/' for t in GP_TRAVERSALS)} with "
              f"{GP_IMAGES_PER_TRAVERSAL} ImageNNN.jpg each; the zip placed at "
              f"{' or '.join(str(root / n) for n in GP_ARCHIVE_NAMES)} works too. To use another data folder, pass --data-root "
              f"or set {ENV_DATA_ROOT} (a folder that holds GardensPoint/; with no BING model files in the user cache, "
              f"--bing-dir names the folder of ObjNessB2W8*.yml.gz too)."))


def _make_room_for(final: Path) -> None:
    """Clear the way for the extracted dataset: an empty leftover folder may go, anything else
    is the user's and stays."""
    if final.is_dir() and not any(final.iterdir()):
        final.rmdir()
    if final.exists():
        raise FileExistsError(f"{final} exists but does not hold the Gardens Point layout; "
                              f"move it away so the dataset can be extracted there")


def placed_gp_archive(root: Path) -> Path | None:
    """An archive the user put in ``root`` by hand, under either known name."""
    return next((root / name for name in GP_ARCHIVE_NAMES if (root / name).is_file()), None)


def _download_gp_archive(root: Path) -> Path:
    """Fetch the archive from the first source that works, each under its own name and checksum."""
    failures = []
    for name, url, checksum in GP_SOURCES:
        try:
            return download(url, root / name, checksum)
        except DownloadError as err:
            failures.append(err.reason)
    reason = "; ".join(failures)
    if "are you offline?" in reason:   # said once, not once per mirror
        reason = reason.replace(": are you offline?)", ")") + " (are you offline?)"
    raise _gp_unavailable(root, reason)


def fetch_gardens_point(root: Path) -> Path:
    """Extract a hand-placed archive (either name) or a downloaded one into ``root``, verify it,
    move it into place.

    Extraction goes to a hidden staging folder first and the layout is checked there, so ``root``
    only ever gains a complete ``GardensPoint/`` folder. Zenodo's archive is checked against its
    MD5 whether downloaded or placed by hand. A downloaded archive that is bad is deleted so the
    next run fetches it again, and a good one once it is extracted; an archive the user placed is
    never deleted (a bad one is named in the error, to be replaced).
    """
    final = root / GP_EXTRACT_DIR
    _make_room_for(final)  # before spending minutes on the download
    archive = placed_gp_archive(root)
    by_hand = archive is not None
    if by_hand:
        checksum = GP_ARCHIVE_CHECKSUMS.get(archive.name)
        if checksum is not None and not checksum_matches(archive, checksum):
            raise _gp_unavailable(root, f"the archive placed at {archive} does not have the published "
                                        f"checksum ({checksum}): it is damaged or another file; replace it")
    else:
        archive = _download_gp_archive(root)

    def bad(reason: str) -> DownloadError:
        if by_hand:
            return _gp_unavailable(root, f"{reason} (the archive you placed at {archive} was kept: replace it)")
        archive.unlink()
        return _gp_unavailable(root, f"{reason} (the downloaded archive was deleted)")

    staging = Path(tempfile.mkdtemp(prefix=".gardens_point-extracting-", dir=root))
    try:
        try:
            safe_extract(archive, staging)
        except DownloadError as err:
            raise bad(err.reason) from None
        extracted = find_gardens_point_dir(staging)
        problem = (gp_layout_problem(extracted, GP_IMAGES_PER_TRAVERSAL) if extracted is not None
                   else f"no {GP_TRAVERSALS[0]}/ folder in it")
        if problem:
            raise bad(f"the archive did not hold the expected layout: {problem}")
        _make_room_for(final)
        os.replace(extracted, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    if not by_hand:
        archive.unlink()
    return final


def gardens_point(data_root: str | os.PathLike | None = None, pair: str = "day_left:night_right",
                  tolerance: int = 2, download: bool = True, log=None) -> Dataset:
    """Gardens Point Walking, one traversal as database and another as queries.

    Looked for under the data root (see :func:`data_root`); when absent it is downloaded there
    unless ``download=False`` or $LANDMARKS_NO_DOWNLOAD is set (a zip placed by hand at
    ``<data root>/GardensPoint_Walking.zip`` is unpacked without network). With no data root
    named (no ``data_root``, no $LANDMARKS_DATA_ROOT), a complete copy in ``../shared/data``
    beside the repository is used before downloading, as for gardens_point_mini; ``log`` gets
    one line saying so. Query i and database j are the same place when |i - j| <= ``tolerance``
    (the traversals are frame-aligned).
    """
    database_name, query_name = parse_gp_pair(pair)
    root = _resolve_data_root(data_root)
    if root.exists() and not root.is_dir():
        raise NotADirectoryError(f"data root {root} (--data-root or {ENV_DATA_ROOT}) is a file, not a folder")
    gp_dir = find_gardens_point_dir(root)
    if gp_dir is None and data_root is None and not os.environ.get(ENV_DATA_ROOT, "").strip():
        beside = find_gardens_point_dir(beside_repo_data())
        if beside is not None and not gp_layout_problem(beside):
            gp_dir = beside
            if log:
                log(f"gardens_point: not in the data root {root}; using the copy beside the checkout, {beside}")
    if gp_dir is None:
        if not (downloads_allowed(download) or placed_gp_archive(root) is not None):
            raise FileNotFoundError(
                f"Gardens Point Walking is not under {root}, and downloading is off (--no-download or "
                f"{ENV_NO_DOWNLOAD}). Put its {', '.join(t + '/' for t in GP_TRAVERSALS)} folders in "
                f"{root / GP_EXTRACT_DIR} or its zip ({' or '.join(GP_ARCHIVE_NAMES)}) in {root}; pass "
                f"--data-root (or set {ENV_DATA_ROOT}) for another folder (the one that holds GardensPoint/; "
                f"with no BING model files in the user cache, --bing-dir names their folder too).")
        gp_dir = fetch_gardens_point(root)
    else:
        problem = gp_layout_problem(gp_dir)
        if problem:
            raise ValueError(f"Gardens Point under {gp_dir} is incomplete: {problem}")
    database = list_images(gp_dir / database_name)
    queries = list_images(gp_dir / query_name)
    return Dataset(name="gardens_point", database=database, queries=queries,
                   ground_truth=tolerance_ground_truth(len(queries), len(database), tolerance),
                   pair=f"{database_name}:{query_name}", tolerance=tolerance)
