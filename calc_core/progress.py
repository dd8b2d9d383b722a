"""Progress bars for loops over images: on a terminal only, silent in logs and CI."""
from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


def counted(n: int, noun: str, plural: str | None = None) -> str:
    """ "1 image", "3 images" (``plural`` where adding an s is wrong)."""
    return f"{n} {noun if n == 1 else plural or noun + 's'}"


def progress(items: Iterable[T], desc: str, total: int | None = None, unit: str = "image") -> Iterator[T]:
    """``items`` with a tqdm bar on stderr when stderr is a terminal; otherwise ``items`` as they are."""
    if not sys.stderr.isatty():
        return iter(items)
    from tqdm import tqdm

    return iter(tqdm(items, desc=desc, total=total if total is not None else _len(items), unit=unit,
                     leave=False, dynamic_ncols=True))


def _len(items) -> int | None:
    try:
        return len(items)
    except TypeError:
        return None
