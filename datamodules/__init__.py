"""Data: nuScenes-format preparation, cache, DataModule, long-tail subsets; schema in :mod:`.schema`."""

from coirl.datamodules.cache import DataError
from coirl.datamodules.longtail import build_longtail
from coirl.datamodules.nuscenes import NuScenesDataModule, check_batch, collate
from coirl.datamodules.prepare import prepare

__all__ = ["DataError", "NuScenesDataModule", "build_longtail", "check_batch", "collate", "prepare"]
