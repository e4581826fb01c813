"""Data: nuScenes-format preparation, cache, DataModule, long-tail subsets; schema in :mod:`.schema`.

The DataModule's module (:mod:`.nuscenes`) imports Lightning, seconds of start-up that the
reward, metric and geometry code, which read only :mod:`.schema`, should not pay: its names are
imported on first use (PEP 562). The light ones are imported here.
"""

from importlib import import_module

from coirl.datamodules.cache import DataError
from coirl.datamodules.longtail import build_longtail
from coirl.datamodules.prepare import prepare

_FROM_NUSCENES = ("NuScenesDataModule", "check_batch", "collate")

__all__ = ["DataError", "NuScenesDataModule", "build_longtail", "check_batch", "collate", "prepare"]


def __getattr__(name: str):
    if name in _FROM_NUSCENES:
        return getattr(import_module("coirl.datamodules.nuscenes"), name)
    raise AttributeError(f"module 'coirl.datamodules' has no attribute {name!r}")
