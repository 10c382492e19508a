"""Writes that are never half-done: a temporary file beside the target, renamed into place.

A crash or a signal mid-write leaves the old file (or none), never a truncated one. The
temporary file is a dotfile in the same folder (``os.replace`` is atomic only within one file
system) that keeps the target's suffix, so writers that infer the format from the name work.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def atomic_write(path: str | os.PathLike, write: Callable[[Path], Any]) -> Path:
    """Call ``write(tmp)`` on a temporary path beside ``path``, then rename it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def write_json_atomic(path: str | os.PathLike, obj: Any, **dumps: Any) -> Path:
    """``obj`` as JSON (``dumps`` go to :func:`json.dumps`; default indent 2)."""
    dumps.setdefault("indent", 2)
    return write_text_atomic(path, json.dumps(obj, **dumps))


__all__ = ["atomic_write", "write_json_atomic", "write_text_atomic"]
