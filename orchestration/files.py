"""Files written whole or not at all: a study's report, tables and figures.

A disk that fills while a figure is written left a truncated PNG beside a report that linked
to it, and the error named no file. :func:`write_whole` writes a temporary file beside the
target and renames it over the target only once complete, so the target is the earlier
version (or absent) until the new one is whole. An error names the target.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path


def partial_path(path: Path) -> Path:
    """The temporary file :func:`write_whole` fills for ``path``: hidden, beside it, with the
    same suffix (a figure's format is read from it)."""
    return path.with_name(f".{path.stem}.partial{path.suffix}")


def write_whole(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` fills a temporary file beside ``path``, which then replaces ``path``. On
    any failure the temporary file is removed and ``path`` is left as it was; an OSError is raised
    again naming ``path`` (a full disk's ENOSPC, a directory standing where the file goes)."""
    path = Path(path)
    tmp = partial_path(path)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        if isinstance(exc, OSError) and exc.errno is not None:
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        raise


def write_text(path: Path, text: str) -> None:
    """``text`` (UTF-8) into ``path``, whole or not at all (:func:`write_whole`)."""
    write_whole(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
