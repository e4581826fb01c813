"""The prepared-sample cache: versioned, pickle-free, written atomically.

Layout of one cache (``<out>/<version>-<hash>/``):

- ``settings.json``  the settings the cache was built with; ``hash`` is
  :func:`settings_hash` of them, and must equal the folder's suffix;
- ``meta.json``      strings: sample tokens, scene names, locations, camera
  file paths (relative to the dataroot), category names;
- ``arrays.npz``     numeric per-sample arrays (``np.load(allow_pickle=False)``);
  ragged per-sample lists (agents, map rings) are flattened with offsets
  ``x_offsets [N + 1]`` so sample ``i`` owns rows ``offsets[i]:offsets[i+1]``;
- ``drivable_bev.npy`` the BEV rasters bit-packed, ``[N, 200 * 200 / 8]`` uint8
  (``np.unpackbits(..., count=40000).reshape(200, 200)``), memory-mapped.

A folder is written under a temporary name and ``os.replace``-d into place, so
a reader never sees a half-written cache.  The hash covers
:data:`CACHE_FORMAT_VERSION`, the prepare settings and the dataroot's identity
(size and mtime of each table and map-expansion file), so any change gives a
new folder and the old one is never read with the wrong settings.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CACHE_FORMAT_VERSION = 1
BEV_PACKED_BYTES = 200 * 200 // 8


class DataError(ValueError):
    """Bad or missing input data; the message is one line naming the path or option."""


def settings_hash(settings: dict) -> str:
    """12 hex characters of sha256 of the canonical JSON of ``settings`` (without ``hash``)."""
    body = {k: v for k, v in settings.items() if k != "hash"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def cache_dir_for(out: str | Path, version: str, settings: dict) -> Path:
    """``<out>/<version>-<hash>``."""
    return Path(out) / f"{version}-{settings_hash(settings)}"


@dataclass
class Cache:
    """A loaded cache.

    Attributes:
        path: the cache folder.
        settings: the stored settings (validated against the expected ones).
        meta: string metadata (see module docstring).
        arrays: numeric arrays, name -> ndarray.
        bev_packed: ``[N, 5000]`` uint8 memory map of the packed BEV rasters.
    """

    path: Path
    settings: dict
    meta: dict
    arrays: dict[str, np.ndarray]
    bev_packed: np.ndarray = field(repr=False)

    def __len__(self) -> int:
        return len(self.meta["tokens"])

    def drivable_bev(self, i: int) -> np.ndarray:
        """The ``[200, 200]`` bool raster of sample ``i``."""
        return np.unpackbits(np.asarray(self.bev_packed[i]), count=200 * 200).reshape(200, 200).astype(bool)

    def rows(self, name: str, i: int) -> np.ndarray:
        """Rows of ragged array ``name`` owned by sample ``i`` (via ``<group>_offsets``)."""
        group = name.split("_")[0]
        off = self.arrays[f"{group}_offsets"]
        return self.arrays[name][off[i]:off[i + 1]]


def write_cache(path: str | Path, settings: dict, meta: dict, arrays: dict[str, np.ndarray],
                bev_packed: np.ndarray) -> Path:
    """Write a cache folder atomically (temp folder in the same parent, then ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    settings = {**settings, "hash": settings_hash(settings)}
    if path.name.rsplit("-", 1)[-1] != settings["hash"]:
        raise ValueError(f"cache folder {path} does not end with the settings hash {settings['hash']}")
    for name, arr in arrays.items():
        if arr.dtype == object:
            raise ValueError(f"cache array {name!r} has dtype object (no pickle in the cache)")
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        with open(tmp / "settings.json", "w") as fh:
            json.dump(settings, fh, indent=1, sort_keys=True)
        with open(tmp / "meta.json", "w") as fh:
            json.dump(meta, fh, separators=(",", ":"))
        np.savez(tmp / "arrays.npz", **arrays)
        np.save(tmp / "drivable_bev.npy", np.ascontiguousarray(bev_packed, dtype=np.uint8))
        try:
            os.replace(tmp, path)
        except OSError:
            if (path / "settings.json").exists():  # another process won the race: same content
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def read_settings(path: str | Path) -> dict:
    """The ``settings.json`` of a cache folder (DataError naming the file if unreadable)."""
    f = Path(path) / "settings.json"
    try:
        with open(f) as fh:
            return json.load(fh)
    except FileNotFoundError:
        raise DataError(f"{f} not found (not a coirl cache)") from None
    except json.JSONDecodeError as e:
        raise DataError(f"{f}: invalid JSON ({e.msg} at line {e.lineno})") from None


def check_settings(path: str | Path, expected: dict | None = None) -> dict:
    """Validate a cache's stored settings: self-consistent hash, folder name, and ``expected``.

    Raises:
        DataError: naming ``settings.json`` and the first disagreeing field.
    """
    path = Path(path)
    stored = read_settings(path)
    f = path / "settings.json"
    h = settings_hash(stored)
    if stored.get("hash") != h or not path.name.endswith(f"-{h}"):
        raise DataError(f"{f}: stored settings do not match the cache hash {path.name} (edited or corrupt; "
                        f"delete {path} to rebuild)")
    if stored.get("format") != CACHE_FORMAT_VERSION:
        raise DataError(f"{f}: cache format {stored.get('format')} != {CACHE_FORMAT_VERSION}; delete {path}")
    if expected is not None:
        for key in sorted(set(expected) | set(stored)):
            if key == "hash":
                continue
            if stored.get(key) != expected.get(key):
                raise DataError(f"{f}: setting {key!r} is {stored.get(key)!r} in the cache but "
                                f"{expected.get(key)!r} was asked for")
    return stored


def load_cache(path: str | Path, expected: dict | None = None) -> Cache:
    """Load a cache folder, validating its settings (see :func:`check_settings`)."""
    path = Path(path)
    settings = check_settings(path, expected)
    with open(path / "meta.json") as fh:
        meta = json.load(fh)
    with np.load(path / "arrays.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    bev = np.load(path / "drivable_bev.npy", mmap_mode="r", allow_pickle=False)
    n = len(meta["tokens"])
    if bev.shape != (n, BEV_PACKED_BYTES):
        raise DataError(f"{path / 'drivable_bev.npy'}: shape {bev.shape} != ({n}, {BEV_PACKED_BYTES})")
    return Cache(path=path, settings=settings, meta=meta, arrays=arrays, bev_packed=bev)
