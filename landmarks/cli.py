"""Command line: ``python -m landmarks {eval,describe,match,db,relocalise,loops} ...``.

Errors a user can fix (bad option, config, image or database file) print one line naming the
culprit and exit with code 2; no tracebacks.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import unicodedata
import warnings
from pathlib import Path

from calc_core.config import finite_number, whole_number_at_least
from calc_core.progress import counted


def _add_recognizer_options(p: argparse.ArgumentParser, config_default: str = "") -> None:
    p.add_argument("--config", help="recogniser TOML (see configs/landmarks.toml)" + config_default)
    p.add_argument("--weights", help="CALC weights file for crops and whole images (default: the bundled "
                   "crop and holistic weights)")
    p.add_argument("--bing-dir", help="folder holding the BING model files")


_positive_int = whole_number_at_least(1)


# every number flag: nan and inf refused before a map is loaded or an image described
finite_float = finite_number()


def finite_floats(text: str) -> list[float]:
    """argparse type of a comma list of finite numbers (:func:`finite_float` each)."""
    parts = [t.strip() for t in text.split(",")]
    if not all(parts):
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}")
    return [finite_float(t) for t in parts]


def _add_config_change_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--allow-config-change", action="store_true",
                   help="use a map built with other proposal/crop options (its descriptors and the new "
                        "ones are then not comparable; off by default). Other CALC weights, landmark centring "
                        "or whitening are never allowed: they change what every stored descriptor means")


def refuse_empty_paths(args, *names: str) -> None:
    """A ConfigError (a ValueError) for the first of the path flags ``names`` (argparse dests) given
    as an empty path: an unset shell variable must not be taken for "the default"."""
    from .config import ConfigError

    for name in names:
        value = getattr(args, name, None)
        if value is not None and not str(value).strip():
            raise ConfigError(f"--{name.replace('_', '-')}: an empty path")


def _recognizer(args, default=None):
    """The recogniser the flags ask for; ``default`` (a RecognizerConfig) in place of the library
    defaults when no --config is given."""
    from .config import RecognizerConfig
    from .recognizer import PlaceRecognizer

    refuse_empty_paths(args, "config", "weights", "bing_dir")
    cfg = default if args.config is None and default is not None else RecognizerConfig.from_flag(args.config)
    if args.weights:
        cfg.weights = args.weights
    if args.bing_dir:
        cfg.proposals.bing_dir = args.bing_dir
    return PlaceRecognizer(cfg)


def _image_files(items: list[str]) -> list[Path]:
    """The image files that ``db add``'s arguments name: each a file, or a folder whose image
    files are taken in name order. An argument that names no image at all (a missing path, a
    FIFO or device, a folder without image files) is an OSError naming it, raised before the map
    is touched: a typo must not save an empty map. What a file holds is checked when it is
    described (a corrupt one is skipped with a warning)."""
    from calc_core.data import IMAGE_SUFFIXES
    from calc_core.files import unreadable_reason

    from .images import list_images

    files: list[Path] = []
    for item in items:
        p = Path(item)
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such file or folder")
        if p.is_dir():
            found = list_images(p)
            if not found:
                raise OSError(f"{p}: a folder with no image files ({', '.join(sorted(IMAGE_SUFFIXES))})")
            files.extend(found)
        elif reason := unreadable_reason(p):
            raise OSError(f"{p}: {reason}")
        else:
            files.append(p)
    return files


def _nearest_existing_parent(path: Path) -> Path | None:
    """The closest folder above ``path`` that exists (or a file there, which blocks creating it)."""
    return next((p for p in path.parents if p.exists()), None)


def _check_new_map_folder(path: Path) -> None:
    """``db add`` and ``db build`` create a missing map and its folders; under a file they cannot,
    and saying so here beats the OSError of a mkdir deep inside the map lock."""
    parent = _nearest_existing_parent(path)
    if parent is not None and not parent.is_dir():
        raise NotADirectoryError(f"{path}: cannot create the map there: {parent} is a file, not a folder")


def _key_style(key: str) -> str:
    """The ``--key`` style a stored key has: "path" (absolute, or more than one folder in it),
    "folder" (folder/name) or "name"."""
    k = key.replace("\\", "/")
    if k.startswith("/") or (len(k) > 2 and k[1] == ":" and k[2] == "/"):   # POSIX or Windows absolute
        return "path"
    slashes = k.count("/")
    return "name" if slashes == 0 else "folder" if slashes == 1 else "path"


def auto_key_mode(existing_keys: list[str], n_folders: int) -> str | None:
    """What ``--key auto`` means: the style of the keys the map already holds (so a second
    ``db add`` of a folder finds the images the first one added), else the file name when every
    image lies in one folder and folder/name when they come from several (0.jpg of two folders
    must not collide). None when the map holds keys of several styles: which one a file would
    have been stored under cannot be told, so ``--key`` must say."""
    if existing_keys:
        styles = {_key_style(k) for k in existing_keys}
        return styles.pop() if len(styles) == 1 else None
    return "name" if n_folders == 1 else "folder"


def _image_key(path: Path, mode: str) -> str:
    """The database key of an image: its file name, "folder/name", or its absolute path (its
    folder resolved, so the key is the same from any working folder; the file's own name is kept,
    as the other two keep it, even for a symbolic link)."""
    if mode == "name":
        return path.name
    if mode == "folder":
        return f"{path.parent.name}/{path.name}"
    return str(path.absolute().parent.resolve() / path.name)


def _stored_key(path: Path, key: str, held) -> str | None:
    """The key under which the map ``held`` has the image file ``path`` (``key`` is the one
    ``--key`` gives it), or None. Besides ``key``, a path key of the same file counts, however
    ``--key`` is set: the resolved one, or the path as given (maps written before path keys
    were resolved)."""
    for k in dict.fromkeys((key, _image_key(path, "path"), str(path), os.path.abspath(path))):
        if k in held:
            return k
    return None


def cmd_describe(args) -> int:
    rec = _recognizer(args)
    d = rec.describe(args.image)
    text = json.dumps({"image": args.image, "image_size": d.image_size, "n_landmarks": d.n_landmarks,
                       "timings_ms": d.timings_ms,
                       "box_format": "x0, y0, x1, y1 in pixels of the image, best proposal first",
                       "boxes": None}, indent=2)
    # one line per box (x0, y0, x1, y1), not four: still JSON
    boxes = ",\n".join(f"    {json.dumps(b)}" for b in d.boxes.round(1).tolist())
    print(text.replace('"boxes": null', f'"boxes": [\n{boxes}\n  ]' if boxes else '"boxes": []'))
    return 0


def cmd_match(args) -> int:
    import cv2

    from .images import load_image
    from .score import normaliser
    from .verify import verify_pair
    from .viz import draw_matches

    refuse_empty_paths(args, "out")
    rec = _recognizer(args)
    if args.out:   # said before describing, not after
        from .config import ConfigError

        if problem := _unwritten_picture_reason(Path(args.out), None):
            raise OSError(f"cannot write {args.out}: {problem}")
        if str(args.out).endswith(("/", os.sep)):
            raise ConfigError(f"--out {args.out}: names a folder; give the picture's file, e.g. "
                              f"{Path(args.out) / 'match.png'}")
        if same := next((p for p in (args.image_a, args.image_b) if _same_file(args.out, p)), None):
            raise ConfigError(f"--out {args.out}: is the input image {same}; the picture would replace it")
    a, b = load_image(args.image_a), load_image(args.image_b)
    da, db = rec.describe(a), rec.describe(b)
    cfg = rec.config.matching
    pair = verify_pair(da, db, cfg, rec.config.verification)
    terms, keep = pair.terms, pair.consistent
    norm = float(normaliser(da.n_landmarks, db.n_landmarks, cfg.normalization))
    score, n = float(terms.sum()) * norm, len(terms)
    verified = pair.verified_term_sum(rec.config.verification) * norm
    # with verification off a map scores the pair by every match: say so rather than a verified score
    checked = (f"verified {verified:.4f} ({int(keep.sum())} spatially consistent)" if rec.config.verification.enabled
               else f"verification off ({int(keep.sum())} would be spatially consistent)")
    holistic = float(da.holistic @ db.holistic)
    print(f"landmark score {score:.4f} ({n} mutual matches of {da.n_landmarks} x {db.n_landmarks} landmarks); "
          f"{checked}; holistic cosine {holistic:.4f}")
    if args.out:
        pic = draw_matches(a, b, da, db, cfg, verify=rec.config.verification, pair=pair,
                           names=tuple(f"{Path(p).parent.name}/{Path(p).name}" for p in (args.image_a, args.image_b)),
                           title=f"landmark score {score:.3f} ({n} mutual matches), "
                                 + (f"verified {verified:.3f} ({int(keep.sum())} consistent), "
                                    if rec.config.verification.enabled else "verification off, ")
                                 + f"holistic {holistic:.3f}")
        _write_picture(Path(args.out), pic)
        print(f"wrote {args.out}")
    return 0


def _write_picture(out: Path, pic) -> None:
    """``pic`` encoded by ``out``'s extension, then written as a map is saved: to a temp file
    renamed over ``out`` (a failed write, a full disk, keeps the old picture), through a symlink
    to its target, keeping an existing file's permissions."""
    import cv2

    from .database import kept_mode, replace_atomically, resolved_path

    try:
        ok, encoded = cv2.imencode(out.suffix, pic)
    except cv2.error:  # OpenCV raises for an extension it has no writer for
        ok = False
    if not ok:
        raise OSError(f"cannot write {out}: {_unwritten_picture_reason(out, pic)}")
    target = resolved_path(out) if out.is_symlink() else out
    replace_atomically(target, lambda f: f.write(encoded.tobytes()), kept_mode(target), f"cannot write {out}")


def _same_file(a, b) -> bool:
    """Whether two paths name one existing file (through links and relative parts)."""
    try:
        return os.path.samefile(a, b)
    except OSError:   # either does not exist (yet): not the same file
        return False


def _unwritten_picture_reason(out: Path, pic) -> str | None:
    """Why OpenCV's imwrite of ``pic`` to ``out`` may have failed, as far as can be told; with
    ``pic`` None, why it would fail before anything is drawn, or None."""
    import cv2

    if not out.parent.is_dir():
        return f"its folder {out.parent} does not exist"
    try:
        known = cv2.haveImageWriter(str(out))
    except cv2.error:
        known = False
    if out.is_dir():
        return "a folder is in the way"
    if not known:
        return (f"OpenCV cannot write {out.suffix} pictures; use a .png or .jpg name" if out.suffix else
                "a name without an extension: use a .png or .jpg name")
    if not os.access(out.parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        return f"{out if out.exists() else out.parent} is not writable"
    if pic is None:
        return None
    height, width = pic.shape[:2]
    return (f"OpenCV could not encode or store the {width} x {height} picture in it (too large for the format, "
            f"or the disk full?)")


def _open_map(path: Path, rec, allow_config_change: bool):
    """A map file (.npz) or a sharded map folder, whichever ``path`` is."""
    from .database import PlaceDatabase
    from .shards import ShardedMap, is_sharded_map

    if is_sharded_map(path):
        return ShardedMap.open(path, rec, allow_config_change)
    if path.is_dir():
        raise NotADirectoryError(f"{path}: a folder, but not a sharded map (no manifest.json)")
    return PlaceDatabase.load(path, rec, allow_config_change)


def _one_file_named_twice(files: list[Path]) -> tuple[Path, Path] | None:
    """Two of ``files`` that are one file (the same path twice, or through a link), or None;
    a file that cannot be read is left for describing to skip by name."""
    first: dict[tuple[int, int], Path] = {}
    for f in files:
        try:
            st = os.stat(f)
        except OSError:
            continue
        if (identity := (st.st_dev, st.st_ino)) in first:
            return first[identity], f
        first[identity] = f
    return None


def _keys_for(files: list[Path], mode: str, existing_keys: list[str], where: Path) -> tuple[list[str], str] | None:
    """The key of each image (``--key``) and the mode that made them; None, said on stderr, when
    two images would share one, or when ``--key auto`` cannot tell the style of the map's keys."""
    if mode == "auto":
        mode = auto_key_mode(existing_keys, len({f.parent.resolve() for f in files}))
        if mode is None:
            styles = sorted({_key_style(k) for k in existing_keys})
            print(f"error: {where} holds keys of several styles ({', '.join(styles)}), so --key auto cannot tell "
                  f"how its images were keyed; say it with --key name, --key folder or --key path", file=sys.stderr)
            return None
    keys = [_image_key(f, mode) for f in files]
    seen: set[str] = set()
    clash = sorted({k for k in keys if k in seen or seen.add(k)})
    if clash and (twice := _one_file_named_twice([f for f, k in zip(files, keys) if k == clash[0]])):
        print(f"error: the image {twice[1]} is given twice (as {twice[0]} too); name each image once",
              file=sys.stderr)   # no key style can tell one file from itself
        return None
    if clash:
        print(f"error: several images would get the key(s) {', '.join(map(repr, clash[:5]))}; "
              f"use --key path (or --key folder)", file=sys.stderr)
        return None
    return keys, mode


_KEY_ORIGIN = {"name": "the keys are the images' file names (--key name)",
               "folder": "the keys are the images' folder/file names (--key folder)"}


def _already_there(n: int, where: Path, example: str, mode: str) -> str:
    """The error for images whose keys ``where`` holds: for keys made from names, these may be
    other images that share the names of stored ones (``--skip-existing`` would drop them)."""
    head = f"{n} key(s) already in {where}, e.g. {example!r}"
    if mode == "path":   # the files themselves: only skipping them makes sense
        return f"{head}; --skip-existing adds only the others"
    other = "--key folder or --key path" if mode == "name" else "--key path"
    return (f"{head}; {_KEY_ORIGIN[mode]}: for other images that share those names use {other}; "
            f"if they are the same images, --skip-existing adds only the others")


def _no_map_made(path: Path, made: str, n_files: int, skipped: list) -> int:
    """Say that no map was made (or built) at ``path`` because none of the images went in: 2."""
    for item in skipped:
        print(f"  skipped: {item}")
    print(f"error: no map was {made} at {path}: none of the {n_files} image(s) could be "
          f"{'described' if made == 'built' else 'added'} ({len(skipped)} skipped, listed on stdout)", file=sys.stderr)
    return 2


def _db_build(args, rec, path: Path, files: list[Path]) -> int:
    import time

    from calc_core.progress import progress

    from .build import build_map, earlier_build
    from .shards import holds_other_files, is_sharded_map

    if args.engine != "ray" and (args.workers is not None or args.address is not None):
        print(f"error: {'--workers' if args.workers is not None else '--address'} applies to --engine ray "
              f"(the local engine describes in this process)", file=sys.stderr)
        return 2
    args.workers = args.workers or 2
    # a folder empty but for a map's lock files (a first write that failed) is a new map's folder
    if path.exists() and not is_sharded_map(path) and not (path.is_dir() and not holds_other_files(path)):
        raise NotADirectoryError(f"{path}: db build writes a sharded map folder; this is a file or a folder "
                                 f"that is not one")
    earlier = earlier_build(path, rec)
    keyed = _keys_for(files, args.key, earlier.keys, path)
    if keyed is None:
        return 2
    present = set(earlier.keys)
    # an image the earlier build holds under another path form of it keeps that key (and is not described again)
    keys = [_stored_key(f, k, present) or k for f, k in zip(files, keyed[0])]
    if not args.resume and present:
        print(f"error: {path} already holds {len(present)} image(s); --resume continues an interrupted build "
              f"of the same images (db add appends others)", file=sys.stderr)
        return 2
    # a build of other images is not a resumption: the map would end up holding both sets
    foreign = sorted(present - set(keys))
    if foreign:
        print(f"error: {path} holds {counted(len(foreign), 'image')} that are not among the images given, e.g. "
              f"{foreign[0]!r}; --resume continues an interrupted build of the same images (db add appends "
              f"others to a map)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        report = build_map(rec.config, list(zip(keys, files)), path, engine=args.engine, workers=args.workers,
                           shard_size=args.shard_size, address=args.address, recognizer=rec, earlier=earlier,
                           progress=lambda it, total: progress(it, f"building {path.name}", total=total, unit="shard"))
    except KeyboardInterrupt:   # every shard is written whole, so what was built so far is a map to go on from
        print(f"interrupted: any shards written so far stay in {path}; the same command with --resume continues "
              f"the build", file=sys.stderr)
        return 130
    for item, why in report.skipped:
        print(f"warning: skipped {why}", file=sys.stderr)
    if not report.added and not is_sharded_map(path):   # nothing described, nothing written: no map to speak of
        return _no_map_made(path, "built", len(files), [item for item, _ in report.skipped])
    kept = f" ({report.shards_before} shard(s) kept from an earlier build)" if report.shards_before else ""
    print(f"built {path}: added {counted(report.added, 'image')} in {report.shards_written} shard(s){kept}, skipped "
          f"{len(report.skipped)}; {time.perf_counter() - t0:.1f} s with --engine {args.engine}"
          + (f" --workers {args.workers}" if args.engine == "ray" else ""))
    for item, _ in report.skipped:
        print(f"  skipped: {item}")
    return 0


def _db_add(args, rec, path: Path, files: list[Path]) -> int:
    from .database import PlaceDatabase
    from .shards import DEFAULT_SHARD_SIZE, ShardedMap, is_sharded_map

    sharded = args.sharded or is_sharded_map(path)
    if sharded and path.exists() and not is_sharded_map(path) and not path.is_dir():
        raise NotADirectoryError(f"{path}: --sharded needs a folder, and this is a file")
    if args.shard_size is not None and not sharded:
        print(f"error: --shard-size applies to sharded maps (--sharded, or a map folder); {path} is a "
              f"single-file map", file=sys.stderr)
        return 2
    args.shard_size = args.shard_size or DEFAULT_SHARD_SIZE
    existed = is_sharded_map(path) if sharded else path.exists()
    if sharded:
        db = ShardedMap.open(path, rec, args.allow_config_change) if existed else ShardedMap(rec, path)
        db.check_width(rec.config.proposals.n_landmarks)   # before describing: shards cannot widen
    else:
        db = _open_map(path, rec, args.allow_config_change) if existed else PlaceDatabase(rec)
    keyed = _keys_for(files, args.key, db.keys, path)
    if keyed is None:
        return 2
    keys, mode = keyed
    held = set(db.keys)
    stored = [_stored_key(f, k, held) for f, k in zip(files, keys)]
    present = [k for k in stored if k is not None]
    if present and not args.skip_existing:
        # found under the file's own path rather than the key --key gives it: the same file, not a name clash
        first = next(i for i, k in enumerate(stored) if k is not None)
        same_file = stored[first] != keys[first]
        print(f"error: {_already_there(len(present), path, present[0], 'path' if same_file else mode)}",
              file=sys.stderr)
        return 2
    skipped = []

    def warn(item, exc):
        skipped.append(str(item))
        print(f"warning: skipped {exc}", file=sys.stderr)

    added = 0
    interrupted = False
    pending: list = []    # a sharded map: described images not yet in a shard

    def flush() -> None:
        nonlocal added
        if pending:   # taken out first: an interrupt inside append never writes them twice
            batch = list(pending)
            pending.clear()
            added += db.append(batch, shard_size=args.shard_size)

    try:
        from calc_core.progress import progress

        for f, key, there in progress(list(zip(files, keys, stored)), f"adding to {path.name}"):
            if there is not None:   # one of `present`: --skip-existing asked for it, counted below, not listed
                continue
            desc = rec.describe_many([f], on_error=warn)[0]
            if desc is None:
                continue
            if sharded:   # each full shard is written at once: a killed run keeps them
                pending.append((key, desc))
                if len(pending) == args.shard_size:
                    flush()
            else:
                db.add(key, desc)
                added += 1
    except KeyboardInterrupt:   # keep what was described: save it, then say so
        interrupted = True
    if sharded:
        flush()
    elif added:   # nothing added: a map is left as it was (not even rewritten), a new one is not made
        db.save(path)
    if not existed and not added:   # "a typo must not save an empty map": nor should a folder of bad files
        if interrupted:
            for s in skipped:
                print(f"  skipped: {s}")
            print(f"interrupted: no image was added, so no map was made at {path}", file=sys.stderr)
            return 130
        return _no_map_made(path, "made", len(files), skipped)
    if interrupted:
        print(f"interrupted: saved the {added} image(s) described so far; {len(db)} in {path} "
              f"({len(files) - added - len(skipped) - len(present)} not added; rerun with --skip-existing "
              f"to add them)", file=sys.stderr)
        return 130
    print(f"added {counted(added, 'image')}, skipped {len(skipped)}" + (f", {len(present)} already in the map" if present else "")
          + f"; {len(db)} in {path}")
    for s in skipped:
        print(f"  skipped: {s}")
    if skipped and not added:   # a script must see that nothing it asked for went in
        print(f"error: none of the {len(files) - len(present)} new image(s) could be added; {path} is unchanged "
              f"({len(skipped)} skipped, listed on stdout)", file=sys.stderr)
        return 2
    return 0


def cmd_db(args) -> int:
    from .database import PlaceDatabase, map_lock

    rec = _recognizer(args)
    path = Path(args.database)
    if args.db_command == "add":
        files = _image_files(args.images)
        _check_new_map_folder(path)
        def say_waiting(lock_path: Path) -> None:
            print(f"waiting for another writer of {path} to finish (it holds {lock_path}) ...",
                  file=sys.stderr, flush=True)

        with map_lock(path, on_wait=say_waiting):   # from load to save: another db add waits its turn
            return _db_add(args, rec, path, files)
    if args.db_command == "shard":
        return _db_shard(args, rec, path)
    if args.db_command == "build":
        files = _image_files(args.images)
        _check_new_map_folder(path)
        with map_lock(path):   # one build or add of this map at a time
            return _db_build(args, rec, path, files)
    if args.db_command == "info":
        return _db_info(args, rec, path)
    db = _open_map(path, rec, args.allow_config_change)
    matches = db.query(args.image, k=args.k, method=args.method)
    for m in matches:
        print(f"{m.score:.4f}  {shown_key(m.key)}  ({match_text(m)})")
    if not matches:
        print("database is empty")
    return 0


def _new_map_folder_problem(folder: Path) -> str | None:
    """Why ``folder`` cannot become a new sharded map (it must be missing or empty, and
    creatable or writable), or None; creates nothing."""
    from .shards import holds_other_files, is_sharded_map

    if folder.is_dir():
        if is_sharded_map(folder):
            return "already a sharded map; db shard writes a new folder (db add appends to a map)"
        if holds_other_files(folder):
            return "a folder that is not empty and not a sharded map; choose a new folder"
    elif folder.exists():
        return "a file, not a folder; db shard writes a new folder"
    problem = _unwritable_folder(folder)
    return None if problem is None else f"the folder {problem}"


def _db_info(args, rec, path: Path) -> int:
    """How the map was built, from its own header (whatever the recogniser), and how the
    recogniser differs from that; --verify checks every array or shard file."""
    from calc_core import DESCRIPTOR_DIM

    from .database import compare_with, inspect_map_file, padded_layout, varying_options
    from .shards import inspect_sharded_map, is_sharded_map

    sharded = is_sharded_map(path)
    if not sharded and path.is_dir():
        raise NotADirectoryError(f"{path}: a folder, but not a sharded map (no manifest.json)")
    facts = inspect_sharded_map(path, args.verify) if sharded else inspect_map_file(path, args.verify)
    header = facts["header"]
    comparison = compare_with(path, header, rec)
    sets, differences = comparison.describing_sets, comparison.differences()
    info = {"database": str(path), "n_images": facts["n_images"], "weights_hash": header.get("weights_hash"),
            "storage": header.get("storage", "float16"),
            "landmarks_whitened": bool(header.get("landmarks_whitened", False)),
            # as stored: 1,064 also in a map from before format 3 whose whitened descriptors were zero-padded
            "landmark_dim": header.get("landmark_dim", DESCRIPTOR_DIM), "describing_config": sets[0]}
    if len(sets) > 1:   # its images were described with several (--allow-config-change): the options that vary
        info["mixed_describing_options"] = varying_options(sets)
    if padded_layout(header):
        info["note"] = ("whitened landmark descriptors zero-padded to 1,064 values (a map from before this layout); "
                        + ("`db shard` it into a new folder for a compact copy" if sharded else
                           "it is saved compact by the next `db add`"))
    info.update(encoder_precisions=header.get("encoder_precisions"),   # null: not recorded (an older map)
                differs_from_recogniser="; ".join(differences) or None, keys_head=facts["keys_head"])
    if sharded:
        info.update(shards=len(facts["shards"]), shard_images=facts["shards"],
                    data_mib=round(facts["data_bytes"] / 2**20, 1),
                    verified="every file's SHA-256" if args.verify
                    else "the manifest and the first keys files (--verify checks every shard file)")
    else:
        info.update(file_mib=round(path.stat().st_size / 2**20, 1),
                    verified="read in full and checked (every array's shape, type and values)" if args.verify
                    else "the header and keys (--verify reads and checks every array)")
    print(json.dumps(info, indent=2))
    return 0


def _db_shard(args, rec, source: Path) -> int:
    from .database import MapWriteError
    from .shards import write_sharded

    out = Path(args.out)
    if problem := _new_map_folder_problem(out):   # before the map is read: that may take a while
        raise OSError(f"{out}: {problem}")
    # a sharded map too: a copy at another shard size, and compact if it is of the older padded layout
    db = _open_map(source, rec, args.allow_config_change)
    try:
        write_sharded(db, out, shard_size=args.shard_size)
    except MapWriteError:   # it names the map and the cause already
        raise
    except OSError as exc:   # a folder that refuses writes in a way the check above cannot see
        raise OSError(f"cannot write the sharded map {out}: {exc.strerror or exc}") from None
    n_shards = -(-len(db) // args.shard_size)
    print(f"wrote {args.out}: {counted(len(db), 'image')} in {n_shards} shard(s) of up to {args.shard_size}")
    return 0


def match_text(m) -> str:
    """How a match was scored, in words: "fusion, 22 mutual landmark matches, 7 consistent"."""
    if m.method == "holistic":
        return "holistic"
    checked = f", {m.inliers} consistent" if m.verified_score is not None else ""
    return f"{m.method}, {m.n_mutual} mutual landmark match{'es' if m.n_mutual != 1 else ''}{checked}"


def shown_key(key: str) -> str:
    """A key as one line of output: as it is, or, if it holds a line break or another control
    character, as a JSON string (quoted and escaped, as ``db info`` prints keys)."""
    if any(unicodedata.category(c) in ("Cc", "Zl", "Zp") for c in key):
        return json.dumps(key, ensure_ascii=False)
    return key


def score_against(score: float, threshold: float) -> str:
    """``score`` with 4 decimals, or with as many more as it takes for the printed number to
    compare with ``threshold`` as the score does: a miss by 4e-5 must not print as the threshold
    itself (``threshold 3.1246 ... score 3.1246``), nor a hit as less than it."""
    hit = score >= threshold
    for places in range(4, 18):
        text = f"{score:.{places}f}"
        if (float(text) >= threshold) == hit:
            return text
    return repr(score)


def cmd_relocalise(args) -> int:
    if args.sequence_length < 1:
        print(f"error: --sequence-length must be >= 1, got {args.sequence_length}", file=sys.stderr)
        return 2
    from .sequence import parse_velocity_range

    try:
        paths = parse_velocity_range(args.sequence_velocity)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if Path(args.image).is_dir() or (Path(args.image).is_file() and not _is_image_file(args.image)):
        return _relocalise_stream(args, paths)
    if args.sequence_length > 1:
        print(f"error: --sequence-length {args.sequence_length} needs frames: {args.image} is one image "
              f"(give a folder of frames or a video file)", file=sys.stderr)
        return 2
    rec = _recognizer(args)
    db = _open_map(Path(args.database), rec, args.allow_config_change)
    query = rec.describe(args.image)
    _warn_unreachable_threshold(rec.config.matching, args.method, len(db), query.n_landmarks, args.threshold)
    m, best = db.relocalise_with_best(query, args.threshold, method=args.method)
    if m is None:   # say how far off the best was: the threshold may not fit this map's scale
        print(f"no match at threshold {args.threshold}"
              + (f" (best: {shown_key(best.key)}, score {score_against(best.score, args.threshold)})" if best
                 else " (the map is empty)"))
        return 1
    print(f"{shown_key(m.key)}  score {score_against(m.score, args.threshold)}  ({match_text(m)})")
    return 0


def _is_image_file(path: str) -> bool:
    from calc_core.data import IMAGE_SUFFIXES

    return Path(path).suffix.lower() in IMAGE_SUFFIXES


def _relocalise_stream(args, paths) -> int:
    """``relocalise MAP FRAMES``: each frame of a folder or video in turn, one line per frame."""
    from .sequence import SequenceRelocaliser

    rec = _recognizer(args)
    db = _open_map(Path(args.database), rec, args.allow_config_change)
    relocaliser = SequenceRelocaliser(db, args.threshold, args.sequence_length, paths, args.method)
    how = f"{args.sequence_length}-frame sequences" if args.sequence_length > 1 else "single frames"
    n = found = 0
    # a frame that cannot be read breaks the stream: no path joins the frames on either side of it
    for key, image in _frames(args.image, on_skip=relocaliser.reset):
        m, best = relocaliser.step(image)
        n += 1
        if m is None:
            print(f"{shown_key(key)}: no match" + (f" (best: {shown_key(best.key)}, score "
                                                   f"{score_against(best.score, args.threshold)})" if best else
                                                   " (the map is empty)"), flush=True)
        else:
            found += 1
            print(f"{shown_key(key)} -> {shown_key(m.key)}  score {score_against(m.score, args.threshold)}  "
                  f"({match_text(m)})", flush=True)
    if n == 0:
        from .images import subfolder_note

        print(f"error: {args.image}: no frames{subfolder_note(args.image)}", file=sys.stderr)
        return 2
    print(f"{counted(n, 'frame')}, {found} relocalised at threshold {args.threshold} ({how})")
    return 0 if found else 1


def _warn_unreachable_threshold(matching, method: str | None, n_images: int, query_landmarks: int,
                                threshold: float) -> None:
    """Fusion scores are z-scores over the images a query is compared with (the map, or its
    shortlist): on a small map a threshold calibrated on a larger one may lie above every score
    it can give, and over two images a z-score only says which of them is closer."""
    from .database import n_images_scored, score_ceiling, scores_in_deviations

    method = method or matching.method
    if not scores_in_deviations(method, matching) or n_images == 0:
        return
    scored = n_images_scored(method, matching, n_images, query_landmarks)
    ceiling = score_ceiling(method, matching, n_images, query_landmarks)
    if scored <= 2:
        print(f"warning: {method} scores are z-scores over the {scored} image(s) this query is compared with: "
              f"they rank them and say nothing of how close the best is (they are {ceiling:.3g} at most); use "
              f"--method landmarks on so small a map", file=sys.stderr)
    elif threshold > ceiling:
        of_map = f" (of the map's {n_images})" if scored < n_images else ""
        print(f"warning: {method} scores are z-scores over the {scored} images this query is compared with{of_map}, "
              f"so none exceeds {ceiling:.3f}: threshold {threshold} cannot be reached; "
              f"calibrate it on this map, or use --method landmarks", file=sys.stderr)


def _frames(source: str, on_skip=None):
    """(key, image) of every frame of a video file or an image folder (natural file-name order);
    ``on_skip()`` is called where a frame of the folder could not be read."""
    import cv2

    from .images import load_image

    path = Path(source)
    if path.is_dir():
        from calc_core import InvalidImageError

        from .images import list_images

        for f in list_images(path):
            try:
                image = load_image(f)
            except InvalidImageError as exc:   # one bad frame must not end the stream
                print(f"warning: skipped {exc}", file=sys.stderr)
                if on_skip is not None:
                    on_skip()
                continue
            yield f.name, image
        return
    if not path.is_file():
        raise OSError(f"{source}: no such folder or video file")
    if _is_image_file(source):   # one frame of the folder, given for the folder
        raise OSError(f"{source}: an image; loops takes a folder of frames or a video file "
                      f"(its folder: {path.parent})")
    # FFmpeg's own complaints about a file it cannot decode go to stderr; our one line says it
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    video = cv2.VideoCapture(str(path))
    if not video.isOpened():
        raise OSError(f"{source}: OpenCV cannot read it as a video (or give a folder of images)")
    try:
        declared = int(video.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        index = 0
        while True:
            ok, frame = video.read()
            if not ok:
                break
            yield f"frame{index:06d}", frame
            index += 1
        if index == 0:
            raise OSError(f"{source}: OpenCV read no frame from it (not a readable video; for images, give a folder)")
        if index < declared:   # a failed read ends the stream: say so when the file promised more
            print(f"warning: {source}: OpenCV read {index} of the {declared} frames it declares "
                  "(truncated or damaged?)", file=sys.stderr)
    finally:
        video.release()


def _loop_thresholds(cfg) -> str:
    """The threshold(s) a loop detector applies, as the summary line says them."""
    if cfg.sequence_length > 1:
        return f"{cfg.score_threshold:g} on {cfg.sequence_length}-frame sequences"
    if cfg.method != "auto":
        return f"{cfg.score_threshold:g}"
    return (f"{cfg.score_threshold:g} on fusion frames, {cfg.threshold_for('landmarks'):g} on landmark frames "
            f"before {cfg.fusion_min_candidates} candidates")


def cmd_loops(args) -> int:
    import time

    from .loops import LoopConfig, LoopDetector, loop_preset

    rec = _recognizer(args, default=loop_preset())
    if args.config is None:   # say which recogniser: a map or eval run with the same frames uses another
        print(f"recogniser: the loop preset, {rec.config.proposals.n_landmarks} landmarks per image "
              "(configs/loops.toml); --config FILE for others", file=sys.stderr)
    cfg = LoopConfig()
    options = ("method", "threshold", "landmark_threshold", "exclude_recent", "consecutive", "min_inliers",
               "sequence_length")
    for name in options:
        if getattr(args, name) is not None:
            setattr(cfg, name, getattr(args, name))
    try:   # the detector checks its config
        if args.sequence_velocity is not None:
            from .sequence import parse_velocity_range

            paths = parse_velocity_range(args.sequence_velocity)
            cfg.min_velocity, cfg.max_velocity = float(paths[0]), float(paths[-1])
        # --out's picture from blocks kept as the stream goes: memory bounded however long it is
        detector = LoopDetector(rec, cfg, record_scores=False,
                                pooled_side=2048 if args.out is not None else None)
    except ValueError as exc:   # LoopConfig names its fields; here they are flags
        message = str(exc).removeprefix("LoopConfig: ").replace("options 'min_velocity' and 'max_velocity'",
                                                                 "--sequence-velocity").replace("option ", "")
        for name in options:
            message = message.replace(f"'{name}'", "--" + name.replace("_", "-"))
        print(f"error: {message}", file=sys.stderr)
        return 2
    if args.out is not None:   # before the stream, not after it: a bad --out must not cost the whole run
        problem = _loops_out_problem(Path(args.out), Path(args.source)) if args.out else "an empty path"
        if problem:
            print(f"error: --out {args.out}: {problem}", file=sys.stderr)
            return 2
    start = time.perf_counter()
    n, interrupted = 0, False
    from calc_core.progress import progress

    try:
        for key, image in progress(_frames(args.source), "frames", unit="frame"):
            closure = detector.process(image, key)
            n += 1
            if closure is not None:
                print(f"loop: {shown_key(closure.query_key)} -> {shown_key(closure.match_key)}  "
                      f"score {closure.score:.3f}  inliers {closure.inliers}", flush=True)
    except KeyboardInterrupt:   # the closures found so far are still written
        interrupted = True
    seconds = time.perf_counter() - start
    if n == 0:
        from .images import subfolder_note

        print("interrupted" if interrupted else f"error: {args.source}: no frames{subfolder_note(args.source)}",
              file=sys.stderr)
        return 130 if interrupted else 2
    closures = detector.closures()
    print(f"{counted(n, 'frame')}, {counted(len(closures), 'closure')}, {n / seconds:.1f} frames/s "
          f"(threshold {_loop_thresholds(detector.config)}, {cfg.consecutive} consecutive, last {cfg.exclude_recent} "
          f"frames excluded)")
    # the first frame with enough candidates is frame exclude_recent + min_candidates (0-based),
    # and a closure needs `consecutive` matching frames from there
    if n < cfg.exclude_recent + cfg.min_candidates + cfg.consecutive:
        print(f"note: with {counted(n, 'frame')} none could close a loop: a frame's candidates are the frames before "
              f"the last {cfg.exclude_recent} (--exclude-recent), at least {cfg.min_candidates} are needed, "
              f"and {cfg.consecutive} frames in a row must match (--consecutive)")
    if args.out:
        _write_loops(Path(args.out), detector)
    if interrupted:
        print(f"interrupted after {n} frames: the closures above are those of the frames read", file=sys.stderr)
        return 130
    return 0


LOOPS_OUTPUTS = ("loops.csv", "score_matrix.png")


def _loops_out_problem(folder: Path, source: Path) -> str | None:
    """Why the loops outputs cannot be written into ``folder``, or None; creates nothing. A test
    file is written in the folder, or in the nearest one it would be made in: os.access says yes
    to root even on /proc or a read-only mount. The frames' own folder is refused: its picture
    would be read as a frame by the next run."""
    import tempfile

    if source.is_dir() and folder.resolve() == source.resolve():
        return "the folder of the frames (score_matrix.png would become a frame); write the results elsewhere"
    problem = _unwritable_folder(folder)
    if problem:
        return problem
    try:
        with tempfile.TemporaryFile(dir=folder if folder.is_dir() else _nearest_existing_parent(folder)):
            pass
    except OSError as exc:
        return f"cannot write there ({exc.strerror or exc})"
    in_the_way = [name for name in LOOPS_OUTPUTS if (folder / name).is_dir()]
    return f"a folder is in the way of {', '.join(in_the_way)}" if in_the_way else None


def _unwritable_folder(folder: Path) -> str | None:
    """Why ``folder`` cannot be written into (created if need be), or None; creates nothing."""
    if folder.exists():
        return None if folder.is_dir() and os.access(folder, os.W_OK) else (
            "is a file, not a folder" if not folder.is_dir() else "is not writable")
    parent = _nearest_existing_parent(folder)
    if parent is None or not parent.is_dir():
        return f"cannot be created ({parent} is a file, not a folder)"
    return None if os.access(parent, os.W_OK) else f"cannot be created ({parent} is not writable)"


def _write_loops(out: Path, detector) -> None:
    import csv

    import cv2

    from calc_core.files import temp_path_beside

    from .viz import draw_score_matrix

    out.mkdir(parents=True, exist_ok=True)
    # rows on two scales (auto): each in its own standard deviations. A long stream is drawn
    # max-pooled over blocks of frames, so the picture needs no frames x frames matrix
    two_scales = len({r.scale for r in detector.history if r.best_index is not None}) > 1
    scores, step = detector.pooled_score_matrix(zscore_rows=two_scales)
    marks = [(r.index // step, r.best_index // step) for r in detector.history if r.closure is not None]
    picture = draw_score_matrix(scores, marks, frames=len(detector.history))
    # both files to temp names of this process, renamed together: a failure or Ctrl-C leaves the
    # previous run's pair, never this run's CSV beside the last run's picture
    csv_tmp, png_tmp = (temp_path_beside(out / name) for name in LOOPS_OUTPUTS)
    try:
        with open(csv_tmp, "w", newline="") as f:
            w = csv.writer(f)
            # method: the scale of the score (under auto, landmark scores and fusion z-scores; with
            # sequences, a path's z-scores whatever scored its frames)
            w.writerow(["query", "match", "score", "inliers", "method"])
            sequences = detector.config.sequence_length > 1
            for r in detector.history:
                if r.closure is not None:
                    c = r.closure
                    scale = "sequence" if sequences else r.scale or detector.config.method
                    w.writerow([c.query_key, c.match_key, f"{c.score:.6f}", c.inliers, scale])
        if not cv2.imwrite(str(png_tmp), picture):
            raise OSError(f"cannot write {out / 'score_matrix.png'}: "
                          f"{_unwritten_picture_reason(out / 'score_matrix.png', picture)}")
        csv_tmp.replace(out / "loops.csv")
        png_tmp.replace(out / "score_matrix.png")
    finally:
        csv_tmp.unlink(missing_ok=True)
        png_tmp.unlink(missing_ok=True)
    print(f"wrote {out}/loops.csv, score_matrix.png")


METHOD_HELP = ("how images are scored: landmarks (matched landmark regions), holistic (one whole-image "
               "descriptor) or fusion (both); default: the config's matching.method (fusion)")


def _add_command(subparsers, name: str, **kw) -> argparse.ArgumentParser:
    """A subcommand's parser that knows itself: an unknown option is then reported with this
    command's usage (``db query``), not the top-level one."""
    p = subparsers.add_parser(name, **kw)
    p.set_defaults(command_parser=p)
    return p


def _did_you_mean(parser: argparse.ArgumentParser, unknown: list[str]) -> str:
    """' (did you mean --pair?)' for a misspelt flag among ``unknown``, from ``parser``'s own flags."""
    import difflib

    flags = [s for action in parser._actions for s in action.option_strings if s.startswith("--")]
    guesses = [match[0] for u in unknown if u.startswith("--") and u.split("=", 1)[0] not in flags
               for match in [difflib.get_close_matches(u.split("=", 1)[0], flags, n=1, cutoff=0.75)] if match]
    return f" (did you mean {' or '.join(dict.fromkeys(guesses))}?)" if guesses else ""


class _Parser(argparse.ArgumentParser):
    """argparse, but an unknown flag, or a missing required one beside a misspelt one, says
    which was meant (``relocalise MAP IMG --treshold 3``: argparse stops at the missing
    ``--threshold`` first)."""

    def parse_known_args(self, args=None, namespace=None):
        self._given = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(args, namespace)

    def error(self, message):
        if message.startswith(("the following arguments are required", "unrecognized arguments")):
            message += _did_you_mean(self, getattr(self, "_given", []))
        super().error(message)


def build_parser() -> argparse.ArgumentParser:
    from .shards import DEFAULT_SHARD_SIZE

    invoked = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else ""
    prog = "python -m landmarks" if invoked in ("", "__main__.py", "-c") else invoked
    parser = _Parser(prog=prog, description="CALC landmark place recognition")
    sub = parser.add_subparsers(dest="command", required=True)

    from eval.run import add_eval_arguments
    add_eval_arguments(_add_command(sub, "eval", help="evaluate on a dataset (gardens_point, gardens_point_mini, folders)"))

    p = _add_command(sub, "describe", help="proposals and timings for one image")
    p.add_argument("image", help="image file")
    _add_recognizer_options(p)

    p = _add_command(sub, "match", help="score two images and draw their landmark matches")
    p.add_argument("image_a", help="first image file")
    p.add_argument("image_b", help="second image file")
    p.add_argument("--out", help="write the side-by-side picture (PNG/JPEG)")
    _add_recognizer_options(p)

    p = _add_command(sub, "db", help="build and query a place database (.npz file or sharded folder)")
    dbs = p.add_subparsers(dest="db_command", required=True)
    a = _add_command(dbs, "add", help="add image files or folders (bad files are skipped and listed)")
    a.add_argument("database", help="database file (.npz) or sharded map folder; created when missing")
    a.add_argument("images", nargs="+", help="image files and/or folders of images")
    a.add_argument("--key", choices=["auto", "name", "folder", "path"], default="auto",
                   help="key of each image: its file name, folder/name or absolute path (auto: the style of "
                        "the keys the map holds; for a new map the name when all images lie in one folder, "
                        "folder/name when they come from several)")
    a.add_argument("--skip-existing", action="store_true", help="skip images whose key (or absolute path) the "
                   "database already holds (otherwise that is an error and nothing is added)")
    a.add_argument("--sharded", action="store_true", help="make a new map a sharded folder (landmark data stays "
                   "on disk; queries read only the images they score)")
    a.add_argument("--shard-size", type=_positive_int,
                   help=f"images per shard of a sharded map (default {DEFAULT_SHARD_SIZE})")
    q = _add_command(dbs, "query", help="best matches of an image")
    q.add_argument("database", help="database file (.npz) or sharded map folder")
    q.add_argument("image", help="query image")
    q.add_argument("-k", type=int, default=5, help="how many matches to print (default 5)")
    q.add_argument("--method", choices=["landmarks", "holistic", "fusion"], help=METHOD_HELP)
    i = _add_command(dbs, "info", help="size and provenance of a database")
    i.add_argument("database", help="database file (.npz) or sharded map folder")
    i.add_argument("--verify", action="store_true", help="sharded maps: check every shard file's SHA-256 and "
                   ".npy header; .npz maps: read and check every array (without it, info reads the header and keys)")
    sh = _add_command(dbs, "shard", help="write a database file (or a sharded map) as a new sharded map folder")
    sh.add_argument("database", help="database file (.npz) or sharded map folder to read")
    sh.add_argument("out", help="new folder for the sharded map")
    sh.add_argument("--shard-size", type=_positive_int, default=DEFAULT_SHARD_SIZE,
                    help=f"images per shard (default {DEFAULT_SHARD_SIZE})")
    b = _add_command(dbs, "build", help="describe image folders into a new sharded map, in parallel (Ray) or "
                       "in this process; the result is the same map either way")
    b.add_argument("database", help="new sharded map folder (or one an interrupted build left, with --resume)")
    b.add_argument("images", nargs="+", help="image files and/or folders of images")
    b.add_argument("--engine", choices=["local", "ray"], default="local",
                   help="local: this process; ray: Ray workers (pip install ray), one CPU each (default local)")
    b.add_argument("--workers", type=_positive_int, help="Ray workers (--engine ray; default 2)")
    b.add_argument("--address", help="an existing Ray cluster (--engine ray; default: start a local one with "
                   "--workers CPUs)")
    b.add_argument("--shard-size", type=_positive_int, default=DEFAULT_SHARD_SIZE,
                   help=f"images per shard (default {DEFAULT_SHARD_SIZE}); each shard is one task")
    b.add_argument("--key", choices=["auto", "name", "folder", "path"], default="auto",
                   help="key of each image, as for db add")
    b.add_argument("--resume", action="store_true", help="continue a build that was interrupted: the shards it "
                   "wrote are kept, the rest is described")
    for s in (a, q, i, sh, b):
        _add_recognizer_options(s)
    for s in (a, q, sh):
        _add_config_change_option(s)

    p = _add_command(sub, "relocalise", help="high-precision mode: a match only above a threshold")
    p.add_argument("database", help="database file (.npz) or sharded map folder")
    p.add_argument("image", help="query image, or a folder of frames in natural name order or a video file, "
                   "each frame relocalised in turn")
    p.add_argument("--threshold", type=finite_float, required=True,
                   help="the score a match must reach, on the method's scale: calibrate it on labelled "
                        "queries (calibrate_threshold, or threshold_at_100p in eval's results.json, run with the "
                        "same --sequence-length)")
    p.add_argument("--method", choices=["landmarks", "holistic", "fusion"], help=METHOD_HELP)
    p.add_argument("--sequence-length", type=int, default=1, metavar="L",
                   help="frames of a folder or video: score each map image by its best constant-velocity path "
                        "through the last L frames, as eval --sequence-length does (the map's images in route "
                        "order); 1 = each frame alone (default)")
    p.add_argument("--sequence-velocity", default="0.8:1.25", metavar="MIN:MAX",
                   help="map images per frame that sequence paths may take (default 0.8:1.25)")
    _add_recognizer_options(p)
    _add_config_change_option(p)

    p = _add_command(sub, "loops", help="online loop closure over a video or an image folder (frames in order)")
    p.add_argument("source", help="video file (read with OpenCV) or folder of frames in natural name order")
    p.add_argument("--out", help="write loops.csv and score_matrix.png (closures marked) here")
    p.add_argument("--threshold", type=finite_float, help="score a match needs (default, with 10-frame sequences: "
                   "with the loop preset's 50 landmarks per image 9 for auto and fusion, 14 for landmarks; with "
                   "the library defaults' 400 (--config) 13 for auto and fusion, 14 for landmarks; with 200 or 400 "
                   "and match_baseline \"none\" 12 or 13 for auto and fusion, 14 or 13 for landmarks; with "
                   "--sequence-length 1: 0.15 for landmarks (0.25 unwhitened), 3.75 for fusion z-scores and auto's "
                   "fusion frames, with match_baseline \"mean\" 0.1 and 3.5; required for holistic and for other "
                   "sequence lengths)")
    p.add_argument("--landmark-threshold", type=finite_float,
                   help="auto with --sequence-length 1: the score its frames scored by landmarks need (default as "
                        "--method landmarks)")
    p.add_argument("--sequence-length", type=int, metavar="L",
                   help="score candidates by their best constant-velocity path through the last L frames (default 10; "
                        "1 = each frame alone)")
    p.add_argument("--sequence-velocity", metavar="MIN:MAX",
                   help="candidate frames per frame that sequence paths may take (default 0.8:1.25)")
    p.add_argument("--exclude-recent", type=int, help="the last N frames are never candidates (default 20); "
                   "a frame closes no loop before it has 10 candidates (LoopConfig.min_candidates), so the first "
                   "closure comes at frame N + 10 at the earliest")
    p.add_argument("--consecutive", type=int, help="frames in a row that must match (default 3)")
    p.add_argument("--min-inliers", type=int, help="spatially consistent landmark matches needed (default 4); "
                   "--method holistic and [verification] enabled = false verify no match, so they need 0")
    p.add_argument("--method", choices=["auto", "landmarks", "holistic", "fusion"],
                   help="(default auto: fusion once a frame has 100 candidate frames, landmarks before)")
    _add_recognizer_options(p, "; default here: the loop preset, configs/loops.toml (50 landmarks per image), "
                                "built in; a file replaces it, its missing options at the library defaults")

    p = _add_command(sub, "whiten-crops", help="learn the landmark whitening of a crop weights file on training photos")
    p.add_argument("weights", help="CALC crop weights file (e.g. calc_core/weights/calc_encoder.pt)")
    p.add_argument("--out", required=True, help="where to write the weights with the landmark whitening")
    p.add_argument("--data-dir", help="training photos (default $LANDMARKS_TRAIN_DIR, else "
                   "../shared/data/train_images beside the repository); never evaluation images")
    p.add_argument("--method", choices=["learned", "pca"], default="learned",
                   help="learned from appearance-changed pairs of crops (default, as shipped) or plain PCA-whitening")
    p.add_argument("--photos", type=_positive_int, default=1000, help="training photos to fit on (default 1000)")
    p.add_argument("--dims", type=_positive_int, default=128, help="principal directions kept (default 128)")
    p.add_argument("--eps", type=finite_float, default=1.0, help="eigenvalue regulariser, x the mean eigenvalue it is added to (default 1)")
    p.add_argument("--config", help="recogniser TOML for the proposal and crop options (default: the defaults)")
    p.add_argument("--bing-dir", help="folder holding the BING model files")
    return parser


def cmd_whiten_crops(args) -> int:
    from calc_core.data import default_train_dir

    from .config import RecognizerConfig
    from .whiten import whiten_crop_weights

    if args.data_dir is None:
        args.data_dir = str(default_train_dir())
        if not Path(args.data_dir).is_dir():
            raise OSError(f"{args.data_dir}: no such folder of training photos; name one with --data-dir "
                          f"or $LANDMARKS_TRAIN_DIR")
    if not Path(args.data_dir).is_dir():
        raise OSError(f"--data-dir {args.data_dir}: no such folder of training photos")
    refuse_empty_paths(args, "config")
    cfg = RecognizerConfig.from_flag(args.config)
    if args.bing_dir:
        cfg.proposals.bing_dir = args.bing_dir
    try:
        whiten_crop_weights(args.weights, args.out, args.data_dir, cfg, args.photos, args.dims, args.eps,
                            method=args.method)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: {args.weights} with a landmark whitening ({args.method}, {args.dims} directions) "
          f"fitted on up to {args.photos} training photos of {args.data_dir}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from calc_core import InvalidImageError, WeightsError, retain_freed_memory
    from eval.run import run_eval_command

    from .build import BuildError
    from .config import ConfigError
    from .database import DatabaseError, DuplicateKeyError, MapPrecisionWarning
    from .download import DownloadError
    from .proposals import BingModelError

    for stream in (sys.stdout, sys.stderr):   # a file name that is not UTF-8 must not end the command
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:   # said by the command's own parser, with its usage
        getattr(args, "command_parser", parser).error(f"unrecognized arguments: {' '.join(unknown)}")
    if args.command == "db" and args.db_command == "query" and args.k < 1:
        args.command_parser.error(f"argument -k: must be >= 1, got {args.k}")
    retain_freed_memory()   # an application may set process-wide malloc policy (calc_core/runtime.py)
    handlers = {"eval": run_eval_command, "describe": cmd_describe, "match": cmd_match, "db": cmd_db,
                "relocalise": cmd_relocalise, "loops": cmd_loops,
                "whiten-crops": cmd_whiten_crops}
    terminated = _stop_on_sigterm_as_on_ctrl_c()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            warnings.simplefilter("always", MapPrecisionWarning)   # said on stderr, one line
            shown = warnings.showwarning

            def say(message, category, *rest, **kw):
                if issubclass(category, MapPrecisionWarning):
                    print(f"warning: {message}", file=sys.stderr)
                else:
                    shown(message, category, *rest, **kw)

            warnings.showwarning = say   # restored by catch_warnings
            rc = handlers[args.command](args)
            sys.stdout.flush()   # here, where a reader that went away is caught, not at exit
            return 143 if rc == 130 and terminated() else rc
    except BrokenPipeError:   # the reader went away (`... | head`): nothing more to say, to nobody
        try:   # so the interpreter's last flush does not fail again
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):   # no file descriptor (output captured in-process)
            pass
        return 141
    except (BuildError, ConfigError, InvalidImageError, DatabaseError, DuplicateKeyError, WeightsError,
            BingModelError, DownloadError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 143 if terminated() else 130
    finally:
        terminated.restore()


class _SigtermWatch:
    """Callable: whether SIGTERM arrived; ``restore()`` puts the previous handler back."""

    def __init__(self):
        self.previous, self.ours, self.seen = None, None, False

    def __call__(self) -> bool:
        return self.seen

    def restore(self) -> None:
        import signal

        if self.ours is not None and signal.getsignal(signal.SIGTERM) is self.ours:   # not one set meanwhile
            signal.signal(signal.SIGTERM, self.previous)
        self.ours = None


def _stop_on_sigterm_as_on_ctrl_c() -> _SigtermWatch:
    """SIGTERM (a container or service stop) raises KeyboardInterrupt as Ctrl-C does, so db add
    saves what it described and db build says how to resume, instead of dying with nothing said.
    Only where SIGTERM has its default action and this is the main thread: an application that
    runs main() keeps its own handler."""
    import signal
    import threading

    watch = _SigtermWatch()
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        return watch

    def stop(signum, frame):
        watch.seen = True
        raise KeyboardInterrupt

    watch.previous, watch.ours = signal.signal(signal.SIGTERM, stop), stop
    return watch


if __name__ == "__main__":
    sys.exit(main())
