"""Atomic file writes, shared by the data tools, the callbacks, the reports and sim: a temporary
file in the target's folder, then ``os.replace``, so a reader never sees a half-written cache,
table, prediction file or report. And :func:`jsonable`, what every JSON writer of coirl feeds
``json.dumps``."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def jsonable(v: Any, digits: int | None = None) -> Any:
    """``v`` as JSON types: dicts (str keys), lists, str, bool, None, int, float (rounded to
    ``digits`` when given); numpy and torch numbers and arrays through ``tolist``; anything else
    as ``str``."""
    if v is None or isinstance(v, (str, bool)):
        return v
    if isinstance(v, dict):
        return {str(k): jsonable(x, digits) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x, digits) for x in v]
    if hasattr(v, "tolist"):  # numpy / torch scalars and arrays
        return jsonable(v.tolist(), digits)
    if isinstance(v, int):
        return int(v)
    if isinstance(v, float):
        return round(v, digits) if digits is not None else v
    return str(v)


def atomic_write_json(path: str | Path, obj: Any, indent: int | None = None, digits: int | None = None) -> Path:
    """``obj`` (through :func:`jsonable`) as a JSON file, written atomically."""
    return atomic_write_text(path, json.dumps(jsonable(obj, digits), indent=indent))
