"""Fault tests: bad and odd images, zero proposals, safe persistence, concurrency, downloads.

Everything runs on CPU with an untrained encoder (the bundled weights are not needed). Tests that
run BING skip, saying why, when the model folder is absent.
"""
from __future__ import annotations

import io
import json
import os
import re
import signal
import stat
import subprocess
import sys
import textwrap
import threading
import time
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from calc_core import CalcEncoder
from landmarks import (DatabaseError, ImageDescription, InvalidImageError, PlaceDatabase, PlaceRecognizer,
                       ProposalConfig, RecognizerConfig, load_image)
from landmarks.config import CropConfig
from landmarks.download import DownloadError, download, partial_path, safe_extract
from landmarks.images import decode_image
from landmarks.proposals import BING_MODEL_FILES

from image_headers import tiff_declaring  # noqa: E402
from shared_data import BING_DIR, GP_MINI, HAVE_BING, REPO, needs_bing  # noqa: E402
REAL_IMAGE = GP_MINI / "day" / "0.jpg"
needs_real_image = pytest.mark.skipif(not REAL_IMAGE.is_file(), reason=f"sample image {REAL_IMAGE} not found")
D = 1064


# ----------------------------------------------------------------------------------------------
# helpers and fixtures


@pytest.fixture(scope="module")
def encoder() -> CalcEncoder:
    return CalcEncoder.untrained(0)


@pytest.fixture(scope="module")
def bing_rec(encoder) -> PlaceRecognizer:
    """The real pipeline (BING proposals), kept small so each describe is quick."""
    if not HAVE_BING:
        pytest.skip(f"BING model files not found in {BING_DIR}")
    return PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(bing_dir=str(BING_DIR), n_landmarks=10)),
                           encoder=encoder)


@pytest.fixture(scope="module")
def grid_rec(encoder) -> PlaceRecognizer:
    """No BING needed: grid proposals. Used where proposals do not matter; uncentred landmarks,
    so that its databases may use int8 storage."""
    return PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=10),
                                            crops=CropConfig(centre=False)), encoder=encoder)


def unit_rows(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return (x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-300)).astype(np.float32)


def random_description(rng: np.random.Generator, n: int, size=(640, 480)) -> ImageDescription:
    xy = rng.uniform(0, 300, (n, 2))
    wh = rng.uniform(5, 200, (n, 2))
    return ImageDescription(boxes=np.concatenate([xy, xy + wh], 1).astype(np.float32),
                            landmarks=unit_rows(np.maximum(rng.normal(size=(n, D)), 0)),
                            holistic=unit_rows(np.maximum(rng.normal(size=D), 0)), image_size=size)


def assert_valid_description(d: ImageDescription, width: int, height: int) -> None:
    assert d.image_size == (width, height)
    assert d.landmarks.shape == (d.n_landmarks, D) and d.holistic.shape == (D,)
    assert np.isfinite(d.landmarks).all() and np.isfinite(d.holistic).all()
    for norm in [*np.linalg.norm(d.landmarks, axis=1), np.linalg.norm(d.holistic)]:
        assert norm == pytest.approx(1, abs=1e-4) or norm == 0  # unit, or all zero (never NaN)
    if d.n_landmarks:
        b = d.boxes
        assert (b[:, 0] >= -1e-3).all() and (b[:, 1] >= -1e-3).all()
        assert (b[:, 2] <= width + 1e-2).all() and (b[:, 3] <= height + 1e-2).all()
        assert (b[:, 2] > b[:, 0]).all() and (b[:, 3] > b[:, 1]).all()


def encoded(ext: str, image: np.ndarray, params=()) -> bytes:
    ok, buf = cv2.imencode(ext, image, list(params))
    assert ok
    return buf.tobytes()


def textured(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    """A smooth-ish BGR test picture (blurred noise + gradient) that BING finds boxes in."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 3)
    grad = np.linspace(0, 120, w, dtype=np.float32)[None, :, None]
    return np.clip(noise.astype(np.float32) * 0.8 + grad, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# 1. inputs: unreadable files


def _bad_files(tmp: Path) -> dict[str, Path]:
    jpeg = encoded(".jpg", textured())
    files = {
        "text named .jpg": ("notes.jpg", b"these are my holiday notes, not a picture\n"),
        "JPEG cut in half": ("half.jpg", jpeg[: len(jpeg) // 2]),
        "JPEG header only": ("header.jpg", jpeg[:20]),
        "zero bytes": ("empty.png", b""),
        "random bytes": ("noise.png", bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8))),
        "PNG signature then junk": ("junk.png", b"\x89PNG\r\n\x1a\n" + b"\x00" * 64),
    }
    out = {}
    for label, (name, data) in files.items():
        (tmp / name).write_bytes(data)
        out[label] = tmp / name
    (tmp / "folder.jpg").mkdir()
    out["a directory"] = tmp / "folder.jpg"
    out["missing file"] = tmp / "does-not-exist.jpg"
    return out


BAD_LABELS = ["text named .jpg", "JPEG cut in half", "JPEG header only", "zero bytes", "random bytes",
              "PNG signature then junk", "a directory", "missing file"]


@pytest.mark.parametrize("label", BAD_LABELS)
def test_unreadable_file_is_invalid_image_error_naming_the_file(tmp_path: Path, grid_rec, label: str):
    path = _bad_files(tmp_path)[label]
    with pytest.raises(InvalidImageError, match=re.escape(str(path))):
        load_image(path)
    with pytest.raises(InvalidImageError, match=re.escape(str(path))):
        grid_rec.describe(path)
    with pytest.raises(InvalidImageError, match=re.escape(str(path))):
        grid_rec.describe(str(path))


def test_invalid_image_error_is_a_value_error_and_exported():
    import landmarks
    from calc_core.preprocess import InvalidImageError as core_error

    assert landmarks.InvalidImageError is core_error and issubclass(core_error, ValueError)


def test_describe_many_reports_bad_files_and_keeps_going(tmp_path: Path, grid_rec):
    bad = _bad_files(tmp_path)
    good = tmp_path / "good.png"
    good.write_bytes(encoded(".png", textured(60, 80)))
    items = [good, bad["JPEG cut in half"], bad["a directory"], good]
    errors = []
    out = grid_rec.describe_many(items, on_error=lambda item, exc: errors.append((item, exc)))
    assert [d is None for d in out] == [False, True, True, False]
    assert [item for item, _ in errors] == [bad["JPEG cut in half"], bad["a directory"]]
    assert all(isinstance(exc, InvalidImageError) and str(item) in str(exc) for item, exc in errors)
    with pytest.raises(InvalidImageError):  # without a handler the first bad file stops the batch
        grid_rec.describe_many(items)


@pytest.mark.parametrize("array,problem", [
    (np.zeros((0, 10), np.uint8), "empty"),
    (np.zeros((10, 10, 2), np.uint8), "shape"),
    (np.zeros((5,), np.uint8), "shape"),
    (np.zeros((10, 10), np.int32), "dtype"),
    (np.zeros((10, 10), bool), "dtype"),
    (np.full((10, 10), np.nan), "NaN"),
    ([[1, 2], [3, 4]], "numpy array"),
])
def test_unusable_arrays_are_invalid_image_errors(grid_rec, array, problem: str):
    with pytest.raises(InvalidImageError, match=problem):
        grid_rec.describe(array)


# ----------------------------------------------------------------------------------------------
# 1. inputs: odd but valid images


def _palette_png(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).convert("P", palette=Image.Palette.ADAPTIVE, colors=16).save(buf, "PNG")
    return buf.getvalue()


def _gray_alpha_png(gray: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.dstack([gray, np.full_like(gray, 200)]), mode="LA").save(buf, "PNG")
    return buf.getvalue()


def test_16bit_png_keeps_the_top_8_bits(tmp_path: Path):
    deep = np.random.default_rng(0).integers(0, 65536, (30, 40, 3), dtype=np.uint16)
    path = tmp_path / "deep.png"
    path.write_bytes(encoded(".png", deep))
    img = load_image(path)
    assert img.dtype == np.uint8 and img.shape == (30, 40, 3)
    np.testing.assert_array_equal(img, (deep >> 8).astype(np.uint8))


def test_palette_png_arrives_expanded_to_bgr(tmp_path: Path):
    from PIL import Image

    rgb = cv2.cvtColor(textured(40, 50), cv2.COLOR_BGR2RGB)
    data = _palette_png(rgb)
    assert Image.open(io.BytesIO(data)).mode == "P"
    img = decode_image(data, "palette.png")
    assert img.dtype == np.uint8 and img.shape == (40, 50, 3)
    expected = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))[:, :, ::-1]
    np.testing.assert_array_equal(img, expected)


def _odd_images() -> dict[str, tuple[bytes, tuple[int, int]]]:
    """name -> (encoded file bytes, (width, height))."""
    base = textured(96, 128)
    gray = cv2.cvtColor(base, cv2.COLOR_BGR2GRAY)
    bgra = np.dstack([base, np.full(base.shape[:2], 128, np.uint8)])
    return {
        "16bit.png": (encoded(".png", base.astype(np.uint16) * 257), (128, 96)),
        "16bit-gray.png": (encoded(".png", gray.astype(np.uint16) * 257), (128, 96)),
        "gray.jpg": (encoded(".jpg", gray), (128, 96)),
        "gray.png": (encoded(".png", gray), (128, 96)),
        "bgra.png": (encoded(".png", bgra), (128, 96)),
        "palette.png": (_palette_png(cv2.cvtColor(base, cv2.COLOR_BGR2RGB)), (128, 96)),
        "gray-alpha.png": (_gray_alpha_png(gray), (128, 96)),
        "tiny-8x8.png": (encoded(".png", base[:8, :8]), (8, 8)),
        "one-pixel.png": (encoded(".png", base[:1, :1]), (1, 1)),
        "thin-3x128.png": (encoded(".png", base[:3, :]), (128, 3)),
        "black.png": (encoded(".png", np.zeros_like(base)), (128, 96)),
        "white.jpg": (encoded(".jpg", np.full_like(base, 255)), (128, 96)),
    }


@needs_bing
@pytest.mark.parametrize("name", list(_odd_images()))
def test_odd_valid_images_describe_with_finite_descriptors(tmp_path: Path, bing_rec, name: str):
    data, (w, h) = _odd_images()[name]
    path = tmp_path / name
    path.write_bytes(data)
    img = load_image(path)
    assert img.dtype == np.uint8 and img.shape[:2] == (h, w)
    assert img.ndim == 2 or img.shape[2] in (3, 4)
    d = bing_rec.describe(path)
    assert_valid_description(d, w, h)
    assert d.n_landmarks <= bing_rec.config.proposals.n_landmarks


@needs_bing
def test_saturated_frames_give_finite_scores(bing_rec):
    """All-black frames encode to all-zero descriptors (ReLU of nothing); scores must stay finite."""
    black = np.zeros((120, 160, 3), np.uint8)
    white = np.full((120, 160, 3), 255, np.uint8)
    d_black, d_white = bing_rec.describe(black), bing_rec.describe(white)
    for d in (d_black, d_white):
        assert_valid_description(d, 160, 120)
    db = PlaceDatabase(bing_rec)
    db.add("black", d_black)
    db.add("white", d_white)
    db.add("texture", bing_rec.describe(textured(120, 160)))
    for query in (d_black, d_white):
        for method in ("landmarks", "holistic", "fusion"):
            scores, used, n_mutual, keys = db.scores(query, method)
            assert np.isfinite(scores).all(), (method, scores)
            assert len(db.query(query, k=3, method=method)) == 3


@needs_bing
@needs_real_image
def test_large_8000x6000_image_describes(tmp_path: Path, bing_rec):
    big = cv2.resize(cv2.imread(str(REAL_IMAGE)), (8000, 6000), interpolation=cv2.INTER_LINEAR)
    path = tmp_path / "big.jpg"
    path.write_bytes(encoded(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 80]))
    del big
    d = bing_rec.describe(path)
    assert_valid_description(d, 8000, 6000)
    assert d.n_landmarks > 0
    # boxes come back in full-resolution pixels, not BING's working resolution
    assert d.boxes[:, 2:].max() > 1000


# ----------------------------------------------------------------------------------------------
# 1. inputs: zero proposals fall back to holistic, empty database


def _db_of_textures(rec: PlaceRecognizer, n: int = 3) -> PlaceDatabase:
    db = PlaceDatabase(rec)
    for i in range(n):
        db.add(f"t{i}", rec.describe(textured(120, 160, seed=i)))
    return db


@needs_bing
@pytest.mark.parametrize("method", ["landmarks", "fusion"])
def test_query_without_proposals_falls_back_to_holistic(bing_rec, method: str):
    db = _db_of_textures(bing_rec)
    tiny = bing_rec.describe(textured(8, 8))
    assert tiny.n_landmarks == 0
    matches = db.query(tiny, k=3, method=method)
    assert len(matches) == 3
    assert all(m.method == "holistic" and m.n_mutual == 0 and np.isfinite(m.score) for m in matches)
    # the fallback is the holistic cosine as one matched pair among as many landmarks as the
    # stored image has (the query has none): cosine / n_stored by hand
    keys = [m.key for m in matches]
    cos = np.array([float(db.description(k).holistic @ tiny.holistic) for k in keys])
    on_landmark_scale = cos / np.array([db.description(k).n_landmarks for k in keys], np.float64)
    z = lambda x: (x - x.mean()) / x.std()
    expected = on_landmark_scale if method == "landmarks" else np.maximum(z(on_landmark_scale), z(cos))
    # z-scores magnify float32 rounding of near-equal cosines: compare to 1e-3 of a standard deviation
    np.testing.assert_allclose([m.score for m in matches], expected, atol=1e-5 if method == "landmarks" else 1e-3)


@needs_bing
@pytest.mark.skipif(not (GP_MINI / "night" / "3.jpg").is_file(), reason=f"{GP_MINI} not found")
def test_an_image_without_landmarks_never_outranks_real_matches_with_the_shipped_defaults():
    """The issue's failure on real images: with the default 400 landmarks a true match scores
    ~0.02, and a blank 8x8 image in the map, normalised by its own single 'landmark', scored
    cosine / 20 ~ 0.035 and came first for every query, under landmarks and fusion alike."""
    rec = PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(bing_dir=str(BING_DIR))))
    db = PlaceDatabase(rec)
    for i in range(4):
        db.add(f"night{i}", GP_MINI / "night" / f"{i}.jpg")
    db.add("blank", np.full((8, 8), 100, np.uint8))
    assert db.description("blank").n_landmarks == 0
    query = rec.describe(GP_MINI / "day" / "0.jpg")
    for method in ("landmarks", "fusion"):
        ranked = db.query(query, k=5, method=method)
        assert ranked[-1].key == "blank", (method, [m.key for m in ranked])
    lm = {m.key: m.score for m in db.query(query, k=5, method="landmarks")}
    assert lm["blank"] < min(v for k, v in lm.items() if k != "blank")


@needs_bing
@needs_real_image
def test_min_side_that_rejects_every_box_falls_back_to_holistic(encoder):
    # sides >= 99 % of the shorter image side, yet at most 30 % of the area: no box can pass
    cfg = ProposalConfig(bing_dir=str(BING_DIR), min_side=0.99, max_area=0.3)
    rec = PlaceRecognizer(RecognizerConfig(proposals=cfg), encoder=encoder)
    d = rec.describe(REAL_IMAGE)
    assert d.n_landmarks == 0 and d.landmarks.shape == (0, D)
    db = PlaceDatabase(rec)
    db.add("self", d)
    [m] = db.query(d, k=5, method="landmarks")
    assert m.key == "self" and m.method == "holistic" and m.score == pytest.approx(1, abs=1e-4)


def test_stored_image_without_landmarks_is_scored_holistically(grid_rec):
    rng = np.random.default_rng(3)
    db = PlaceDatabase(grid_rec)
    db.add("rich", random_description(rng, 20))
    db.add("bare", random_description(rng, 0))
    matches = {m.key: m for m in db.query(random_description(rng, 20), k=2, method="landmarks")}
    assert matches["rich"].method == "landmarks" and matches["bare"].method == "holistic"


@pytest.mark.parametrize("method", ["landmarks", "holistic", "fusion"])
def test_empty_database_query_is_empty(grid_rec, method: str):
    db = PlaceDatabase(grid_rec)
    q = random_description(np.random.default_rng(0), 10)
    assert db.query(q, k=5, method=method) == []
    assert db.relocalise(q, threshold=0.0, method=method) is None
    scores, used, n_mutual, keys = db.scores(q, method)
    assert len(scores) == len(used) == len(n_mutual) == len(keys) == 0


def test_bad_query_arguments(grid_rec):
    db = PlaceDatabase(grid_rec)
    db.add("a", random_description(np.random.default_rng(0), 5))
    q = random_description(np.random.default_rng(1), 5)
    with pytest.raises(ValueError, match="k must be"):
        db.query(q, k=0)
    with pytest.raises(ValueError, match="unknown method"):
        db.query(q, method="magic")
    with pytest.raises(KeyError, match="already"):
        db.add("a", q)
    with pytest.raises(ValueError, match="non-empty"):
        db.add("", q)


# ----------------------------------------------------------------------------------------------
# 2. persistence


def _filled_db(rec: PlaceRecognizer, n: int = 8, seed: int = 0, storage: str = "float16") -> PlaceDatabase:
    rng = np.random.default_rng(seed)
    db = PlaceDatabase(rec, storage=storage)
    counts = [0, 1, 7, 10, 3, 10, 5, 2, 9, 4, 6, 8]
    for i in range(n):
        db.add(f"place-{i:03d}/ünïcode.jpg", random_description(rng, counts[i % len(counts)]))
    return db


def test_save_load_round_trip(tmp_path: Path, grid_rec):
    db = _filled_db(grid_rec)
    path = tmp_path / "sub" / "places.npz"
    db.save(path)
    loaded = PlaceDatabase.load(path, grid_rec)
    assert loaded.keys == db.keys and len(loaded) == len(db)
    for key in db.keys:
        a, b = db.description(key), loaded.description(key)
        np.testing.assert_array_equal(a.boxes, b.boxes)
        np.testing.assert_array_equal(a.landmarks, b.landmarks)
        np.testing.assert_array_equal(a.holistic, b.holistic)
        assert a.image_size == b.image_size
    rng = np.random.default_rng(99)
    for q in (random_description(rng, 10), random_description(rng, 0)):
        for method in ("landmarks", "holistic", "fusion"):
            s1, u1, n1, k1 = db.scores(q, method)
            s2, u2, n2, k2 = loaded.scores(q, method)
            np.testing.assert_array_equal(s1, s2)
            assert list(u1) == list(u2) and list(n1) == list(n2) and k1 == k2
            assert db.query(q, k=4, method=method) == loaded.query(q, k=4, method=method)
    # a loaded database keeps growing, also past its loaded capacity
    for i in range(20):
        loaded.add(f"new-{i}", random_description(rng, 12))
    assert len(loaded) == len(db) + 20
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]  # no temp files left (the .lock stays)


def test_empty_database_round_trip(tmp_path: Path, grid_rec):
    path = tmp_path / "empty.npz"
    PlaceDatabase(grid_rec).save(path)
    loaded = PlaceDatabase.load(path, grid_rec)
    assert len(loaded) == 0 and loaded.keys == []
    assert loaded.query(random_description(np.random.default_rng(0), 3)) == []


_CHILD_SETUP = """
import os, sys, time
import numpy as np
from calc_core import CalcEncoder
from landmarks import PlaceDatabase, PlaceRecognizer, RecognizerConfig, ProposalConfig, ImageDescription
from landmarks.config import CropConfig
rec = PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=50),
                                       crops=CropConfig(centre=False)), encoder=CalcEncoder.untrained(0))
path = sys.argv[1]
db = PlaceDatabase.load(path, rec, allow_config_change=True)   # 50 boxes per image: bigger saves
rng = np.random.default_rng(0)
lm = np.full((50, 1064), 1 / np.sqrt(1064), np.float32)
boxes = np.tile(np.float32([0, 0, 10, 10]), (50, 1))
for i in range({n_new}):
    db.add(f"new-{{i}}", ImageDescription(boxes, lm, lm[0], (640, 480)))
"""


def _run_child(code: str, db_path: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen([sys.executable, "-c", code, str(db_path)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)


def test_writer_killed_mid_save_leaves_previous_file_intact(tmp_path: Path, grid_rec):
    """Deterministic crash point: the child has written half a database into its temp file."""
    path = tmp_path / "places.npz"
    _filled_db(grid_rec, n=5).save(path)
    before = path.read_bytes()
    code = _CHILD_SETUP.format(n_new=20) + textwrap.dedent("""
        real_savez = np.savez
        def half_then_hang(f, **arrays):   # write part of the archive, then 'crash' here
            real_savez(f, **{k: arrays[k] for k in list(arrays)[:3]})
            f.flush()
            os.fsync(f.fileno())
            print("HALF-WRITTEN", flush=True)
            time.sleep(120)
        np.savez = half_then_hang
        db.save(path)
    """)
    proc = _run_child(code, path)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "HALF-WRITTEN", proc.stderr.read() if proc.poll() is not None else line
        temps = [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
        assert temps and temps[0].stat().st_size > 0  # the half-written file is beside, not at, path
    finally:
        _kill(proc)
    assert path.read_bytes() == before
    loaded = PlaceDatabase.load(path, grid_rec)
    assert len(loaded) == 5
    # the leftover temp file does not get in the way of the next save
    loaded.add("after-crash", random_description(np.random.default_rng(5), 3))
    loaded.save(path)
    assert len(PlaceDatabase.load(path, grid_rec)) == 6
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]   # and the killed save's temp is gone


@pytest.mark.slow
def test_writer_killed_at_a_random_moment_never_corrupts_the_file(tmp_path: Path, grid_rec):
    """Real saves (~20 MB each) in a loop; SIGKILL as soon as a temp file is being written."""
    path = tmp_path / "places.npz"
    _filled_db(grid_rec, n=5).save(path)
    code = _CHILD_SETUP.format(n_new=200) + textwrap.dedent("""
        print("SAVING", flush=True)
        while True:
            db.save(path)
    """)
    proc = _run_child(code, path)
    try:
        assert proc.stdout.readline().strip() == "SAVING", proc.stderr.read()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if any(p.suffix == ".tmp" and p.stat().st_size > 0 for p in tmp_path.iterdir()):
                    break  # mid-write
            except FileNotFoundError:  # renamed between listing and stat: try again
                pass
        else:
            pytest.fail("the child never started writing")
    finally:
        _kill(proc)
    loaded = PlaceDatabase.load(path, grid_rec)  # whichever complete version won, it loads
    assert len(loaded) in (5, 205)


def _crafted(tmp_path: Path, source: Path, name: str, header_changes=None, array_changes=None) -> Path:
    with np.load(source, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(str(arrays["header"]))
    header.update(header_changes or {})
    arrays["header"] = np.array(json.dumps(header))
    for k, v in (array_changes or {}).items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    out = tmp_path / name
    with open(out, "wb") as f:
        np.savez(f, **arrays)
    return out


@pytest.fixture
def saved_db(tmp_path: Path, grid_rec) -> Path:
    path = tmp_path / "good.npz"
    _filled_db(grid_rec, n=6).save(path)
    return path


@pytest.mark.parametrize("fraction", [0.0, 0.001, 0.3, 0.5, 0.999])
def test_load_refuses_truncated_file(tmp_path: Path, grid_rec, saved_db: Path, fraction: float):
    raw = saved_db.read_bytes()
    bad = tmp_path / "truncated.npz"
    bad.write_bytes(raw[: int(len(raw) * fraction)])
    with pytest.raises(DatabaseError, match=re.escape(str(bad))):
        PlaceDatabase.load(bad, grid_rec)


def test_load_refuses_random_bytes_and_flipped_bits(tmp_path: Path, grid_rec, saved_db: Path):
    rng = np.random.default_rng(0)
    bad = tmp_path / "noise.npz"
    bad.write_bytes(bytes(rng.integers(0, 256, 10_000, dtype=np.uint8)))
    with pytest.raises(DatabaseError, match=re.escape(str(bad))):
        PlaceDatabase.load(bad, grid_rec)
    raw = bytearray(saved_db.read_bytes())
    for trial in range(20):  # a few flipped bits anywhere: zip CRCs or our checks catch them
        flipped = bytearray(raw)
        for pos in rng.integers(0, len(raw), 3):
            flipped[pos] ^= 1 << int(rng.integers(0, 8))
        bad.write_bytes(bytes(flipped))
        try:
            PlaceDatabase.load(bad, grid_rec)
        except DatabaseError as exc:
            assert str(bad) in str(exc)
        # (a flip inside the zip's slack bytes may leave a loadable file; that is fine)


def test_load_refuses_other_format_version(tmp_path: Path, grid_rec, saved_db: Path):
    for version in (2, 0, "1", None):
        bad = _crafted(tmp_path, saved_db, f"v{version}.npz", {"version": version})
        with pytest.raises(DatabaseError, match="version") as info:
            PlaceDatabase.load(bad, grid_rec)
        assert str(bad) in str(info.value)


def test_load_refuses_other_format_name(tmp_path: Path, grid_rec, saved_db: Path):
    bad = _crafted(tmp_path, saved_db, "other.npz", {"format": "something-else"})
    with pytest.raises(DatabaseError, match=re.escape(str(bad))):
        PlaceDatabase.load(bad, grid_rec)


def test_load_refuses_database_of_other_encoder_weights(saved_db: Path, grid_rec):
    other = PlaceRecognizer(grid_rec.config, encoder=CalcEncoder.untrained(1))
    assert other.encoder.weights_hash != grid_rec.encoder.weights_hash
    with pytest.raises(DatabaseError, match="weights") as info:
        PlaceDatabase.load(saved_db, other)
    message = str(info.value)
    assert str(saved_db) in message
    assert grid_rec.encoder.weights_hash in message and other.encoder.weights_hash in message


def test_load_refuses_missing_file_and_directory(tmp_path: Path, grid_rec):
    for bad in (tmp_path / "nothing-here.npz", tmp_path):
        with pytest.raises(DatabaseError, match=re.escape(str(bad))):
            PlaceDatabase.load(bad, grid_rec)


def test_load_refuses_inconsistent_8bit_files(tmp_path: Path, grid_rec):
    good_path = tmp_path / "good8.npz"
    db = _filled_db(grid_rec, n=6, storage="int8")
    db.save(good_path)
    loaded = PlaceDatabase.load(good_path, grid_rec)
    assert loaded.storage == "int8" and loaded.keys == db.keys
    q = random_description(np.random.default_rng(9), 7)
    np.testing.assert_array_equal(loaded.scores(q)[0], db.scores(q)[0])
    with np.load(good_path, allow_pickle=False) as z:
        good = {k: z[k] for k in z.files}
    negative = good["scales"].copy()
    negative[1, 0] = -0.01
    cases = {
        "v1-with-8bit-arrays": ({"version": 1}, {}, "storage"),
        "v2-without-storage": ({"storage": None}, {}, "storage"),
        "missing-scales": ({}, {"scales": None}, "missing scales"),
        "int16-codes": ({}, {"landmarks": good["landmarks"].astype(np.int16)}, "data type of landmarks"),
        "float-codes": ({}, {"landmarks": good["landmarks"].astype(np.float16)}, "data type of landmarks"),
        "short-scales": ({}, {"scales": good["scales"][:, :1]}, "shapes"),
        "negative-scales": ({}, {"scales": negative}, "scales outside"),
        "huge-scales": ({}, {"scales": good["scales"] * 1e30}, "scales outside"),
        "nan-scales": ({}, {"scales": good["scales"] * np.nan}, "NaN"),
    }
    for name, (header, arrays, what) in cases.items():
        bad = _crafted(tmp_path, good_path, f"{name}.npz", header, arrays)
        with pytest.raises(DatabaseError, match=re.escape(str(bad))) as info:
            PlaceDatabase.load(bad, grid_rec)
        assert what in str(info.value), (name, str(info.value))


def test_load_refuses_inconsistent_contents(tmp_path: Path, grid_rec, saved_db: Path):
    with np.load(saved_db, allow_pickle=False) as z:
        good = {k: z[k] for k in z.files}
    nan_landmarks = good["landmarks"].copy()
    nan_landmarks[1, 0, 0] = np.nan
    too_many = good["counts"].copy()
    too_many[0] = good["landmarks"].shape[1] + 1
    negative_size, flipped_box = good["sizes"].copy(), good["boxes"].copy()
    negative_size[1, 0, 0] = -5.0                       # its shape term would be NaN or infinite
    flipped_box[1, 0, [0, 2]] = flipped_box[1, 0, [2, 0]]
    cases = {
        "missing-array": ({}, {"holistic": None}),
        "n-images-lies": ({"n_images": 99}, {}),
        "n-images-not-a-number": ({"n_images": "six"}, {}),
        "nan": ({}, {"landmarks": nan_landmarks}),
        "counts-too-large": ({}, {"counts": too_many}),
        "duplicate-keys": ({}, {"keys": np.array(["same"] * len(good["keys"]))}),
        "short-sizes": ({}, {"sizes": good["sizes"][:, :1]}),
        "counts-as-text": ({}, {"counts": good["counts"].astype(str)}),
        "counts-as-fractions": ({}, {"counts": good["counts"] + 0.5}),
        "landmarks-as-text": ({}, {"landmarks": good["landmarks"].astype("U3")}),
        # what add() refuses, load refuses too (db shard wrote maps of them that could not be opened)
        "empty-key": ({}, {"keys": np.array([""] + [str(k) for k in good["keys"][1:]])}),
        "zero-image-size": ({}, {"image_size": np.zeros_like(good["image_size"])}),
        "image-size-past-int32": ({}, {"image_size": np.full(good["image_size"].shape, 2 ** 32, np.int64)}),
        "negative-box-size": ({}, {"sizes": negative_size}),
        "box-with-x1-before-x0": ({}, {"boxes": flipped_box}),
        "whitened-as-text": ({"landmarks_whitened": "false"}, {}),   # "false" is truthy
        "precision-without-crops": ({"encoder_precisions": [{"holistic": "fp32"}]}, {}),
    }
    for name, (header, arrays) in cases.items():
        bad = _crafted(tmp_path, saved_db, f"{name}.npz", header, arrays)
        with pytest.raises(DatabaseError, match=re.escape(str(bad))):
            PlaceDatabase.load(bad, grid_rec)


@pytest.mark.parametrize("header_text", ["[1, 2, 3]", "\"just a string\"", "{not json", "42",
                                         "[" * 100_000 + "]" * 100_000,          # RecursionError
                                         '{"n_images": ' + "9" * 5000 + "}"])    # int too long to convert
def test_load_refuses_header_that_is_not_a_json_object(tmp_path: Path, grid_rec, saved_db: Path,
                                                       header_text: str):
    with np.load(saved_db, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["header"] = np.array(header_text)
    bad = tmp_path / "header.npz"
    with open(bad, "wb") as f:
        np.savez(f, **arrays)
    with pytest.raises(DatabaseError, match=re.escape(str(bad))):
        PlaceDatabase.load(bad, grid_rec)


def test_load_refuses_pickled_arrays(tmp_path: Path, grid_rec, saved_db: Path):
    """An object array inside the npz would need pickle to read: refused, never unpickled."""
    with np.load(saved_db, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["keys"] = np.array([f"k{i}" for i in range(len(arrays["keys"]))], dtype=object)
    bad = tmp_path / "pickled.npz"
    with open(bad, "wb") as f:
        np.savez(f, **arrays)  # numpy pickles object arrays when writing
    with pytest.raises(DatabaseError, match=re.escape(str(bad))):
        PlaceDatabase.load(bad, grid_rec)


def test_no_unsafe_deserialisation_anywhere_in_the_repository():
    """Loading a file must never run code: no pickles for numpy, weights-only for torch."""
    forbidden = [re.compile(r"allow_pickle\s*=\s*True"), re.compile(r"weights_only\s*=\s*False"),
                 re.compile(r"\bpickle\.loads?\("), re.compile(r"\bdill\b|\bcloudpickle\b")]
    offenders = []
    torch_loads = 0
    for folder in ("calc_core", "landmarks", "eval", "tests", "scripts"):
        for py in (REPO / folder).rglob("*.py") if (REPO / folder).is_dir() else []:
            text = py.read_text(encoding="utf-8")
            for pattern in forbidden:
                for m in pattern.finditer(text):
                    if py.resolve() != Path(__file__).resolve():
                        offenders.append(f"{py.relative_to(REPO)}: {m.group(0)}")
            for call in re.finditer(r"torch\.load\((.*)", text):  # each call fits on its line here
                torch_loads += 1
                if "weights_only=True" not in call.group(1):
                    offenders.append(f"{py.relative_to(REPO)}: torch.load without weights_only=True")
    assert not offenders, offenders
    assert torch_loads >= 1  # the scan does see the weight loaders


# ----------------------------------------------------------------------------------------------
# 3. concurrency


def test_adding_while_querying_and_saving_from_other_threads(tmp_path: Path, grid_rec):
    rng = np.random.default_rng(0)
    n_total = 120
    # counts up to 30 > the configured 10 landmarks: the padded storage must grow mid-run
    items = [(f"img-{i:04d}", random_description(rng, int(rng.integers(0, 30)))) for i in range(n_total)]
    valid = {k for k, _ in items}
    queries = [random_description(rng, int(n)) for n in (0, 3, 10, 40)]
    db = PlaceDatabase(grid_rec)
    done = threading.Event()
    errors: list[BaseException] = []
    seen_sizes: list[int] = []
    saved: list[Path] = []

    def writer():
        try:
            for key, desc in items:
                db.add(key, desc)
                time.sleep(0)  # let the readers in
        except BaseException as exc:  # noqa: BLE001 (reported below)
            errors.append(exc)
        finally:
            done.set()

    def reader(t: int):
        try:
            i = 0
            while not done.is_set() or i < 3:
                q = queries[(i + t) % len(queries)]
                method = ("landmarks", "holistic", "fusion")[i % 3]
                matches = db.query(q, k=5, method=method)
                keys = [m.key for m in matches]
                assert set(keys) <= valid and len(set(keys)) == len(keys)
                assert all(np.isfinite(m.score) for m in matches)
                assert [m.score for m in matches] == sorted((m.score for m in matches), reverse=True)
                assert all(m.method in ("landmarks", "holistic", "fusion") for m in matches)
                seen_sizes.append(len(matches))
                i += 1
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    def saver():
        try:
            for j in range(8):
                if done.is_set():
                    break
                p = tmp_path / f"snap-{j}.npz"
                db.save(p)
                saved.append(p)
                time.sleep(0.005)
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=writer)] + [threading.Thread(target=reader, args=(t,)) for t in range(3)]
    threads.append(threading.Thread(target=saver))
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=120)
    assert not any(th.is_alive() for th in threads)
    assert not errors, errors
    assert len(db) == n_total and db.keys == [k for k, _ in items]
    assert max(seen_sizes) == 5
    for key, desc in items[::17]:
        np.testing.assert_array_equal(db.description(key).boxes, desc.boxes)
    assert saved
    for p in saved:  # every snapshot taken mid-add is a consistent, loadable database
        snap = PlaceDatabase.load(p, grid_rec)
        assert snap.keys == [k for k, _ in items[: len(snap)]]
        for key in snap.keys[-2:]:
            np.testing.assert_array_equal(snap.description(key).boxes, db.description(key).boxes)


def test_save_racing_a_growing_add_writes_a_consistent_file(tmp_path: Path, grid_rec):
    """Deterministic replay of one interleaving: another thread's ``add`` regrows the padded
    storage (more landmarks than fit) right after ``save`` took its snapshot."""
    rng = np.random.default_rng(4)
    db = PlaceDatabase(grid_rec)
    for i in range(3):
        db.add(f"a{i}", random_description(rng, 4))
    pad = db._arrays["landmarks"].shape[1]
    real_snapshot = db._snapshot

    def snapshot_then_grow():
        snap = real_snapshot()
        db.add("wide", random_description(rng, pad + 7))  # as if from another thread, just now
        return snap

    db._snapshot = snapshot_then_grow
    path = tmp_path / "race.npz"
    db.save(path)
    loaded = PlaceDatabase.load(path, grid_rec)
    assert loaded.keys == ["a0", "a1", "a2"]
    for key in loaded.keys:
        np.testing.assert_array_equal(loaded.description(key).boxes, db.description(key).boxes)


# ----------------------------------------------------------------------------------------------
# downloads: cases beyond tests/landmarks/test_download.py


def test_mirror_serving_wrong_bytes_is_skipped_before_use(tmp_path: Path):
    import hashlib

    good, evil = tmp_path / "good.bin", tmp_path / "evil.bin"
    good.write_bytes(b"the real model" * 100)
    evil.write_bytes(b"a tampered model" * 100)
    dest = tmp_path / "out" / "model.bin"
    spec = "sha256:" + hashlib.sha256(good.read_bytes()).hexdigest()
    download([evil.as_uri(), good.as_uri()], dest, spec, progress=False)
    assert dest.read_bytes() == good.read_bytes()
    with pytest.raises(DownloadError, match="checksum mismatch"):
        download([evil.as_uri()], tmp_path / "out" / "other.bin", spec, progress=False)
    assert not (tmp_path / "out" / "other.bin").exists()
    assert not partial_path(tmp_path / "out" / "other.bin").exists()


def test_zip_with_corrupt_member_extracts_nothing(tmp_path: Path):
    archive = tmp_path / "crc.zip"
    with zipfile.ZipFile(archive, "w", compression=zipfile.ZIP_STORED) as zf:
        zf.writestr("a.txt", b"first file")
        zf.writestr("b.txt", b"B" * 1000)
    raw = bytearray(archive.read_bytes())
    pos = raw.find(b"B" * 1000)
    raw[pos + 500] ^= 0xFF  # damage b.txt's bytes: its CRC no longer matches
    archive.write_bytes(bytes(raw))
    out = tmp_path / "out"
    with pytest.raises(DownloadError, match="corrupt archive"):
        safe_extract(archive, out)
    assert list(out.iterdir()) == []


@pytest.mark.parametrize("kind", ["missing", "a folder"])
def test_safe_extract_of_a_missing_archive_names_it(tmp_path: Path, kind: str):
    archive = tmp_path / "GardensPoint.zip"
    if kind == "a folder":
        archive.mkdir()
    with pytest.raises(DownloadError, match=re.escape(f"the archive {archive} does not exist or is not a file")):
        safe_extract(archive, tmp_path / "out")
    assert not (tmp_path / "out").exists()


# -- round 2: add() refuses what load() would refuse; writers take turns; files keep their mode ----
@pytest.mark.parametrize("spoil, storage, message", [
    (lambda d: setattr(d, "holistic", np.full(1064, np.nan, np.float32)), "float16", "NaN"),
    (lambda d: d.landmarks.__setitem__((0, 0), 70000.0), "float16", "exceed what float16"),
    (lambda d: d.landmarks.__setitem__((0, 0), 300.0), "int8", "exceed what int8"),
    (lambda d: setattr(d, "boxes", d.boxes[:1]), "float16", "do not fit"),
    (lambda d: setattr(d, "image_size", (0, 480)), "float16", "image_size"),
    (lambda d: setattr(d, "holistic", d.holistic * 1000), "float16", "holistic descriptor has L2 norm 1000"),
])
def test_add_refuses_what_load_would_refuse(tmp_path: Path, grid_rec, spoil, storage, message):
    db = PlaceDatabase(grid_rec, storage=storage)
    db.add("good", random_description(np.random.default_rng(1), 3))
    bad = random_description(np.random.default_rng(2), 3)
    spoil(bad)
    with pytest.raises(ValueError, match=message):
        db.add("bad", bad)
    assert db.keys == ["good"]
    db.save(tmp_path / "m.npz")
    assert PlaceDatabase.load(tmp_path / "m.npz", grid_rec).keys == ["good"]


def test_add_refuses_keys_with_nul(grid_rec):
    db = PlaceDatabase(grid_rec)
    with pytest.raises(ValueError, match="NUL"):
        db.add("abc\x00", random_description(np.random.default_rng(1), 3))
    assert len(db) == 0


def test_a_map_replaced_by_another_writer_is_not_overwritten(tmp_path: Path, grid_rec):
    path = tmp_path / "m.npz"
    _filled_db(grid_rec, n=2).save(path)
    first, second = PlaceDatabase.load(path, grid_rec), PlaceDatabase.load(path, grid_rec)
    first.add("from-first", random_description(np.random.default_rng(3), 3))
    first.save(path)
    second.add("from-second", random_description(np.random.default_rng(4), 3))
    with pytest.raises(DatabaseError, match="another writer replaced this map"):
        second.save(path)
    assert "from-first" in PlaceDatabase.load(path, grid_rec)
    first.add("again", random_description(np.random.default_rng(5), 3))
    first.save(path)                       # its own earlier save is no conflict
    assert len(PlaceDatabase.load(path, grid_rec)) == 4


def test_map_lock_makes_writers_take_turns(tmp_path: Path):
    import threading
    from landmarks.database import map_lock

    order = []
    inside = threading.Event()

    def other_writer():
        with map_lock(tmp_path / "m.npz"):
            order.append("other")

    with map_lock(tmp_path / "m.npz"):
        with map_lock(tmp_path / "m.npz"):      # reentrant in one process
            t = threading.Thread(target=other_writer)
            t.start()
            inside.wait(0.3)                    # the other writer had time to take it, if it could
            order.append("holder")
    t.join(5)
    assert order == ["holder", "other"]


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux's /proc")
def test_a_lock_file_that_cannot_be_made_on_proc_fails_instead_of_waiting_for_ever(grid_rec):
    # filelock retries the ENOENT that /proc gives for a new file without end: the save hung
    db = PlaceDatabase(grid_rec)
    db.add("a", random_description(np.random.default_rng(0), 3))
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("error", _raised(db.save, "/proc/map.npz")), daemon=True)
    worker.start()
    worker.join(20)
    assert not worker.is_alive(), "save on /proc still waiting after 20 s"
    assert isinstance(result["error"], OSError) and "cannot lock map /proc/map.npz" in str(result["error"])


def _raised(fn, *args):
    try:
        fn(*args)
    except Exception as exc:   # the test inspects it
        return exc
    return None


def test_a_writer_that_must_wait_is_told_once_and_an_uncontended_one_never(tmp_path: Path):
    import threading
    from landmarks.database import map_lock

    told, order = [], []

    def other_writer():
        with map_lock(tmp_path / "m.npz", on_wait=told.append):
            order.append("other")

    with map_lock(tmp_path / "m.npz", on_wait=told.append):   # nobody holds it: no message
        assert told == []
        t = threading.Thread(target=other_writer)
        t.start()
        for _ in range(100):                   # until the other writer has found the lock taken
            if told:
                break
            threading.Event().wait(0.05)
        order.append("holder")
    t.join(5)
    assert told == [tmp_path / ".m.npz.lock"] and order == ["holder", "other"]


def test_save_keeps_the_mode_and_writes_through_a_symlink(tmp_path: Path, grid_rec):
    real = tmp_path / "maps" / "real.npz"
    real.parent.mkdir()
    _filled_db(grid_rec, n=2).save(real)
    os.chmod(real, 0o640)
    link = tmp_path / "current.npz"
    link.symlink_to(real)
    db = PlaceDatabase.load(link, grid_rec)
    db.add("new", random_description(np.random.default_rng(6), 3))
    db.save(link)
    assert link.is_symlink() and len(PlaceDatabase.load(real, grid_rec)) == 3
    assert stat.S_IMODE(os.stat(real).st_mode) == 0o640
    fresh = tmp_path / "fresh.npz"
    umask = os.umask(0o022)
    try:
        _filled_db(grid_rec, n=1).save(fresh)
    finally:
        os.umask(umask)
    assert stat.S_IMODE(os.stat(fresh).st_mode) == 0o644   # the umask's default, not mkstemp's 0600


def _jpeg_declaring(width: int, height: int) -> bytes:
    """A valid 16x16 JPEG whose header claims width x height (a decompression bomb's shape)."""
    import cv2

    data = bytearray(cv2.imencode(".jpg", np.full((16, 16, 3), 128, np.uint8))[1].tobytes())
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(data)


def _png_declaring(width: int, height: int, depth: int, colour: int) -> bytes:
    """A PNG signature and IHDR declaring width x height, then a cut-off IDAT: refused from its
    header before any decoding (the issue's 14000^2 16-bit RGBA PNG would decode to 1.6 GB)."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(bytes(4096)))[:40]


BOMBS = {   # name -> (file bytes, import cv2 before landmarks, what the refusal says)
    "32767^2 JPEG": (lambda: _jpeg_declaring(32767, 32767), False, ""),   # by calc_core's OpenCV cap or ours
    # an application that imported cv2 first: OpenCV ignores the cap calc_core sets (it decoded 1.7 GB)
    "16000^2 JPEG, cv2 imported first": (lambda: _jpeg_declaring(16000, 16000), True, "pixels exceeds"),
    "14000^2 16-bit RGBA PNG, cv2 imported first": (lambda: _png_declaring(14000, 14000, 16, 6), True,
                                                    "16-bit channels exceed the 1,073,741,824-byte limit"),
    # decoded before the size check, it peaked at 3.3 GB
    "14000^2 16-bit RGBA TIFF, cv2 imported first": (lambda: tiff_declaring("<", 14000, 14000, 16, 4), True,
                                                     "16-bit channels exceed the 1,073,741,824-byte limit"),
}


@pytest.mark.parametrize("bomb", list(BOMBS))
def test_decompression_bomb_is_refused_from_its_header(tmp_path: Path, bomb: str):
    """A few hundred bytes declaring a huge image: refused before decoding (it took 6.4 GB)."""
    make, cv2_first, message = BOMBS[bomb]
    path = tmp_path / "bomb.img"
    path.write_bytes(make())
    # the child reports its own peak: VmHWM of its own address space (getrusage's maxrss would
    # include the test process it was forked from, and RUSAGE_CHILDREN every earlier child)
    if not Path("/proc/self/status").is_file():
        pytest.skip("needs Linux's /proc to read the child's peak memory")
    code = ("import sys\n" + ("import cv2\n" if cv2_first else "") +
            "from landmarks.images import load_image\nfrom calc_core import InvalidImageError\n"
            "try:\n    load_image(sys.argv[1])\nexcept InvalidImageError as e:\n    print('refused:', e)\n"
            "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1]\n"
            "print('peak_mb', int(hwm) / 1024)\n")
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_IO_MAX_IMAGE_PIXELS"}   # calc_core set it here
    r = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120, env=env)
    assert f"refused: {path}: " in r.stdout and message in r.stdout, (r.stdout, r.stderr)
    peak_mb = float(r.stdout.split("peak_mb")[1])
    assert peak_mb < 700, f"the child peaked at {peak_mb:.0f} MB"   # imports ~250 MB; decoding 16000^2: 1 GB+


def test_fifo_and_devices_are_refused_not_read(tmp_path: Path):
    from landmarks.images import load_image

    fifo = tmp_path / "frame.jpg"
    os.mkfifo(fifo)
    with pytest.raises(InvalidImageError, match="not a regular file"):
        load_image(fifo)                        # used to block forever
    with pytest.raises(InvalidImageError, match="not a regular file"):
        load_image("/dev/zero")                 # used to read until memory ran out
    from landmarks.config import ConfigError, RecognizerConfig
    with pytest.raises(ConfigError, match="not a regular file"):
        RecognizerConfig.from_toml(fifo)


@pytest.mark.parametrize("bad", [{"proposals": {"max_aspect": float("nan")}},
                                 {"proposals": {"n_landmarks": 100_000_000}},
                                 {"proposals": {"source": "random", "seed": -1}},
                                 {"verification": {"position_tolerance": float("inf")}}])
def test_config_refuses_non_finite_and_absurd_values(bad):
    from landmarks.config import ConfigError, RecognizerConfig
    with pytest.raises(ConfigError):
        RecognizerConfig.from_dict(bad)


def test_weights_with_nan_or_non_tensors_are_refused(tmp_path: Path):
    import torch
    from calc_core import CalcEncoder, WeightsError
    from calc_core.encoder import pack_weights

    net = CalcEncoder.untrained(0).net
    blob = pack_weights(net, True, {})
    name = next(iter(blob["state_dict"]))
    for spoil, message in ((lambda b: b["state_dict"][name].fill_(float("nan")), "NaN"),
                           (lambda b: b["state_dict"].__setitem__(name, [1.0]), "not a tensor"),
                           (lambda b: b.__setitem__("meta", [1]), "'meta' a table")):
        b = pack_weights(net, True, {})
        spoil(b)
        torch.save(b, tmp_path / "w.pt")
        with pytest.raises(WeightsError, match=message):
            CalcEncoder.from_file(tmp_path / "w.pt")


def _npy_header(f) -> tuple[tuple[int, ...], bool, np.dtype]:
    """The (shape, fortran order, dtype) of the .npy file open at ``f``, which is left at its data."""
    version = np.lib.format.read_magic(f)
    return {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}[version](f)


def _npy_with_declared_shape(member: bytes, shape: tuple[int, ...]) -> bytes:
    """``member`` (a .npy file's bytes) with its header rewritten to declare ``shape``; the data
    bytes stay as they were, so the header promises far more than the member stores."""
    f = io.BytesIO(member)
    _, fortran, dtype = _npy_header(f)
    out = io.BytesIO()
    np.lib.format.write_array_header_1_0(out, {"descr": np.lib.format.dtype_to_descr(dtype),
                                               "fortran_order": fortran, "shape": shape})
    return out.getvalue() + member[f.tell():]


def _maps_with_one_oversized_member(path: Path, declared_bytes: int = 64 * 2**20) -> list[bytes]:
    """Valid zips of the map at ``path``, each with one array member declaring ``declared_bytes``
    of data (same ndim). Rewritten through zipfile, so the archive stays readable and the load
    gets as far as the array header; 64 MiB is small enough that a reader which allocates from
    the declared shape succeeds in allocating (and tracemalloc sees it) rather than failing."""
    with zipfile.ZipFile(path) as src:
        members = {info.filename: src.read(info) for info in src.infolist()}
    maps = []
    for name, member in members.items():
        shape, _, dtype = _npy_header(io.BytesIO(member))
        if not shape:
            continue                               # a scalar cannot declare more elements
        huge = (-(-declared_bytes // dtype.itemsize),) + (1,) * (len(shape) - 1)   # rounded up
        out = io.BytesIO()
        with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
            for other, data in members.items():
                dst.writestr(other, _npy_with_declared_shape(data, huge) if other == name else data)
        maps.append(out.getvalue())
    return maps


def test_oversized_member_maps_are_valid_zips_declaring_the_huge_shape(tmp_path: Path, grid_rec):
    """The fuzz test's oversized cases must reach the array header: a zip whose bytes shifted
    would die as BadZipFile first and could never catch a reader that trusts the shape."""
    path = tmp_path / "m.npz"
    _filled_db(grid_rec, n=4).save(path)
    maps = _maps_with_one_oversized_member(path)
    assert len(maps) >= 5
    for data in maps:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            declared = []
            for name in zf.namelist():
                with zf.open(name) as f:
                    shape, _, dtype = _npy_header(f)
                    declared.append(int(np.prod(shape)) * dtype.itemsize)
        assert sum(b >= 64 * 2**20 for b in declared) == 1


def test_map_format_fuzz_raises_only_database_error_and_allocates_little(tmp_path: Path, grid_rec):
    """Random truncations, byte flips and oversized declared shapes (a padding width of 1e8 with
    0 images once asked for 3 TiB): load raises DatabaseError or succeeds, and allocates little
    more than the file's size. Measured per load by tracemalloc, which numpy's arrays report to
    (the process's peak RSS could not tell: in a full run earlier tests already set it higher)."""
    import tracemalloc

    path = tmp_path / "m.npz"
    _filled_db(grid_rec, n=4).save(path)
    good = path.read_bytes()
    rng = np.random.default_rng(0)
    cases = [good]                               # a load that succeeds: its storage counts too
    for _ in range(40):
        cut = good[: int(rng.integers(0, len(good)))]
        flipped = bytearray(good)
        for i in rng.integers(0, len(good), 4):
            flipped[i] ^= 1 << int(rng.integers(0, 8))
        cases += [cut, bytes(flipped)]
    cases += _maps_with_one_oversized_member(path)
    outcomes, worst = set(), 0
    tracemalloc.start()
    try:
        for k, data in enumerate(cases):
            bad = tmp_path / f"bad{k}.npz"
            bad.write_bytes(data)
            tracemalloc.reset_peak()
            before = tracemalloc.get_traced_memory()[0]
            try:
                PlaceDatabase.load(bad, grid_rec)
                outcomes.add("loaded")
            except DatabaseError:
                outcomes.add("refused")
            worst = max(worst, tracemalloc.get_traced_memory()[1] - before)
    finally:
        tracemalloc.stop()
    assert "refused" in outcomes
    # a map's first storage (16 images, ~0.4 MB here; twice: empty, then loaded) plus a few times the file
    assert worst < 2**20 + 4 * len(good), f"a load allocated {worst / 2**20:.1f} MB, the file is {len(good):,} bytes"


def test_zero_images_with_a_huge_padding_width_is_refused_without_allocating(tmp_path: Path, grid_rec):
    """0 images, 1e8 landmarks per image declared: it once asked for 3 TiB."""
    import zipfile

    path = tmp_path / "empty.npz"
    PlaceDatabase(grid_rec).save(path)
    bad = tmp_path / "wide.npz"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(bad, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename == "landmarks.npy":
                old = re.search(rb"'shape': \(0, (\d+), 1064\), \}( *)\n", data)
                grow = len(b"100000000") - len(old.group(1))
                data = (data[:old.start(1)] + b"100000000, 1064), }" + old.group(2)[grow:] + b"\n"
                        + data[old.end():])
            dst.writestr(info.filename, data)
    with pytest.raises(DatabaseError, match="100000000 landmarks per image"):
        PlaceDatabase.load(bad, grid_rec)


def test_float32_landmarks_too_large_for_float16_are_refused_on_load(tmp_path: Path, grid_rec):
    path = tmp_path / "m.npz"
    _filled_db(grid_rec, n=3).save(path)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["landmarks"] = arrays["landmarks"].astype(np.float32)
    arrays["landmarks"][1, 0, 0] = 1e5               # finite in float32, inf in float16
    np.savez(tmp_path / "big.npz", **arrays)
    with pytest.raises(DatabaseError, match="too large"):
        PlaceDatabase.load(tmp_path / "big.npz", grid_rec)


def test_float_images_outside_0_1_are_refused_not_clipped():
    from calc_core.preprocess import to_uint8

    with pytest.raises(InvalidImageError, match=r"must lie in \[0, 1\]"):
        to_uint8(np.full((8, 8), 200.0, np.float32), "frame")
    assert to_uint8(np.full((8, 8), 0.5, np.float32)).max() == 128


@pytest.mark.parametrize("spoil, message", [
    (lambda h: np.full_like(h, np.nan), "cannot score 'query': its holistic descriptor holds NaN, infinity"),
    # was clamped: a score of 1.0 for every image
    (lambda h: h * 1000, "cannot score 'query': its holistic descriptor has L2 norm 1000, not 1"),
])
def test_a_query_with_a_nan_or_unnormalised_holistic_descriptor_is_refused(grid_rec, spoil, message, monkeypatch):
    import landmarks.database as database

    rng = np.random.default_rng(7)
    db = _filled_db(grid_rec, n=3)
    query = random_description(rng, 4)
    query.holistic = spoil(query.holistic)
    for method in ("landmarks", "holistic", "fusion"):
        with pytest.raises(ValueError, match=message):
            db.query(query, k=2, method=method)
    checks = []   # one check of the query per scoring, not the same one twice
    norms = database.off_unit_norms
    monkeypatch.setattr(database, "off_unit_norms", lambda h: checks.append(1) or norms(h))
    db.scores(random_description(rng, 4), "fusion")
    assert len(checks) == 1
    black = random_description(rng, 0)
    black.holistic = np.zeros_like(black.holistic)      # an all-black image's descriptor is all zero
    assert np.isfinite(db.scores(black, "fusion")[0]).all()


def test_a_map_with_an_unnormalised_holistic_descriptor_is_refused_on_load(tmp_path: Path, grid_rec):
    path = tmp_path / "m.npz"
    _filled_db(grid_rec, n=3).save(path)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["holistic"][1] *= 1000
    np.savez(tmp_path / "loud.npz", **arrays)
    with pytest.raises(DatabaseError, match="holistic descriptor of L2 norm 1000"):
        PlaceDatabase.load(tmp_path / "loud.npz", grid_rec)


def test_a_map_refuses_a_recogniser_with_other_describing_options(tmp_path: Path, grid_rec, encoder):
    """A map built with 10 landmarks per image must not be mixed with 50-landmark descriptions
    (it loaded silently and its stored config was overwritten)."""
    path = tmp_path / "m.npz"
    _filled_db(grid_rec, n=2).save(path)
    other = PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=50),
                                             crops=CropConfig(centre=False)), encoder=encoder)
    with pytest.raises(DatabaseError, match=r"proposals.n_landmarks = 10 in the map, 50 now.*--allow-config-change"):
        PlaceDatabase.load(path, other)
    assert len(PlaceDatabase.load(path, other, allow_config_change=True)) == 2
    moved = PlaceRecognizer(RecognizerConfig(proposals=ProposalConfig(source="grid", n_landmarks=10,
                                                                      bing_dir=str(tmp_path)),
                                             crops=CropConfig(centre=False)), encoder=encoder)
    loaded = PlaceDatabase.load(path, moved)            # where BING lies does not change descriptors
    assert loaded.stored_config["proposals.n_landmarks"] == 10
