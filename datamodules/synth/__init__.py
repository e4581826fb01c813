"""Synthetic driving world written in the genuine nuScenes on-disk format.

``synthesize(out, preset="demo")`` generates a dataset that ``NuScenes(version, out)`` and
``NuScenesMap(out, location)`` load; :class:`NuScenesWriter` writes hand-built worlds.
"""

from coirl.datamodules.synth.generate import PRESETS, WORLD_VERSION, plan_scenes, synthesize, world_version_of
from coirl.datamodules.synth.writer import MapBuilder, NuScenesWriter, write_map_expansion

__all__ = ["PRESETS", "WORLD_VERSION", "world_version_of", "MapBuilder", "NuScenesWriter", "plan_scenes", "synthesize", "write_map_expansion"]
