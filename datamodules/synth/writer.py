"""Write a dataset in the genuine nuScenes v1.0 on-disk format (devkit 1.2.0).

:class:`NuScenesWriter` collects records of the 13 tables of nuscenes-devkit 1.2.0
in memory, links ``prev``/``next`` chains and derived counters, and writes
``<dataroot>/<version>/*.json`` atomically.  :func:`write_map_expansion` writes
``<dataroot>/maps/expansion/<location>.json`` with every layer key present;
:class:`MapBuilder` builds the geometric records (node / polygon / line) the
map layers refer to.

Tokens are 32 hex characters, deterministic: md5 of ``(seed, table, counter)``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from coirl.atomic import atomic_write_bytes
from coirl.datamodules.schema import CAMERAS

TABLES: tuple[str, ...] = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)

LOCATIONS: tuple[str, ...] = (
    "singapore-onenorth",
    "singapore-hollandvillage",
    "singapore-queenstown",
    "boston-seaport",
)

# nuScenes v1.0 category names with their official indices (category.json 'index').
CATEGORY_INDEX: dict[str, int] = {
    "noise": 0,
    "animal": 1,
    "human.pedestrian.adult": 2,
    "human.pedestrian.child": 3,
    "human.pedestrian.construction_worker": 4,
    "human.pedestrian.personal_mobility": 5,
    "human.pedestrian.police_officer": 6,
    "human.pedestrian.stroller": 7,
    "human.pedestrian.wheelchair": 8,
    "movable_object.barrier": 9,
    "movable_object.debris": 10,
    "movable_object.pushable_pullable": 11,
    "movable_object.trafficcone": 12,
    "static_object.bicycle_rack": 13,
    "vehicle.bicycle": 14,
    "vehicle.bus.bendy": 15,
    "vehicle.bus.rigid": 16,
    "vehicle.car": 17,
    "vehicle.construction": 18,
    "vehicle.emergency.ambulance": 19,
    "vehicle.emergency.police": 20,
    "vehicle.motorcycle": 21,
    "vehicle.trailer": 22,
    "vehicle.truck": 23,
    "flat.driveable_surface": 24,
    "flat.other": 25,
    "flat.sidewalk": 26,
    "flat.terrain": 27,
    "static.manmade": 28,
    "static.other": 29,
    "static.vegetation": 30,
    "vehicle.ego": 31,
}

ATTRIBUTES: tuple[str, ...] = (
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.moving",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
)

VISIBILITY: tuple[tuple[str, str, str], ...] = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)

CAMERA_CHANNELS: tuple[str, ...] = CAMERAS
LIDAR_CHANNEL = "LIDAR_TOP"

# Map-expansion layers: list layers and dict layers (the map expansion's layer keys).
MAP_LIST_LAYERS: tuple[str, ...] = (
    "node",
    "polygon",
    "line",
    "drivable_area",
    "road_segment",
    "road_block",
    "lane",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "road_divider",
    "lane_divider",
    "traffic_light",
    "lane_connector",
)
MAP_DICT_LAYERS: tuple[str, ...] = ("arcline_path_3", "connectivity")
MAP_VERSION = "1.3"


def make_token(*parts: object) -> str:
    """32 hex characters, the md5 of ``parts`` joined by ':' (deterministic)."""
    return hashlib.md5(":".join(str(p) for p in parts).encode()).hexdigest()


def _floats(values: Iterable[float], n: int, field: str) -> list[float]:
    out = [float(v) for v in values]
    if len(out) != n:
        raise ValueError(f"{field}: expected {n} numbers, got {len(out)}")
    if not all(np.isfinite(out)):
        raise ValueError(f"{field}: non-finite value in {out}")
    return out


def _placeholder_png() -> bytes:
    """A tiny valid 8-bit PNG (the map table's lazily loaded semantic prior)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.zeros((8, 8), np.uint8))
    if not ok:
        raise RuntimeError("cv2.imencode failed for the map placeholder PNG")
    return buf.tobytes()


class NuScenesWriter:
    """Collect nuScenes records and write the 13 tables atomically.

    Args:
        dataroot: dataset root; tables go to ``<dataroot>/<version>/``.
        version: table folder name, e.g. ``"v1.0-synth"``.
        seed: salt of the deterministic tokens.
    """

    def __init__(self, dataroot: str | Path, version: str, seed: int = 0):
        if not version or "/" in version:
            raise ValueError(f"version: invalid table folder name {version!r}")
        self.dataroot = Path(dataroot)
        self.version = version
        self.seed = seed
        self._counter: dict[str, int] = defaultdict(int)
        self.tables: dict[str, list[dict]] = {t: [] for t in TABLES}
        self._index: dict[str, dict[str, dict]] = {t: {} for t in TABLES}
        self._category_by_name: dict[str, str] = {}
        self._sensor_by_channel: dict[str, str] = {}
        for name in ATTRIBUTES:
            self._add("attribute", {"token": make_token("attribute", name), "name": name,
                                    "description": name.replace(".", " ")}, token=make_token("attribute", name))
        for tok, level, desc in VISIBILITY:
            self._add("visibility", {"token": tok, "level": level, "description": desc}, token=tok)
        # Linking bookkeeping (order of addition).
        self._scene_samples: dict[str, list[str]] = defaultdict(list)
        self._sd_chain: dict[tuple[str, str], list[str]] = defaultdict(list)
        self._inst_anns: dict[str, list[str]] = defaultdict(list)

    # ------------------------------------------------------------------ basics
    def _new_token(self, table: str) -> str:
        self._counter[table] += 1
        return make_token(self.seed, table, self._counter[table])

    def _add(self, table: str, record: dict, token: str | None = None) -> str:
        tok = token if token is not None else self._new_token(table)
        if tok in self._index[table]:
            raise ValueError(f"{table}: duplicate token {tok}")
        record = {"token": tok, **{k: v for k, v in record.items() if k != "token"}}
        self.tables[table].append(record)
        self._index[table][tok] = record
        return tok

    def get(self, table: str, token: str) -> dict:
        """The record of ``table`` with ``token`` (KeyError naming both if absent)."""
        try:
            return self._index[table][token]
        except KeyError:
            raise KeyError(f"{table}: no record with token {token!r}") from None

    def attribute_token(self, name: str) -> str:
        """Token of a standard nuScenes attribute (e.g. ``"vehicle.moving"``)."""
        tok = make_token("attribute", name)
        if tok not in self._index["attribute"]:
            raise ValueError(f"attribute: unknown name {name!r}; known: {ATTRIBUTES}")
        return tok

    # ----------------------------------------------------------------- records
    def add_log(self, location: str, logfile: str = "", vehicle: str = "synth",
                date_captured: str = "2026-01-01") -> str:
        if location not in LOCATIONS:
            raise ValueError(f"log.location: {location!r} is not one of {LOCATIONS}")
        return self._add("log", {"logfile": logfile, "vehicle": vehicle,
                                 "date_captured": date_captured, "location": location})

    def add_sensor(self, channel: str, modality: str) -> str:
        """A sensor record (one per channel)."""
        if channel in self._sensor_by_channel:
            return self._sensor_by_channel[channel]
        if modality not in ("camera", "lidar", "radar"):
            raise ValueError(f"sensor.modality: {modality!r} for channel {channel}")
        tok = self._add("sensor", {"channel": channel, "modality": modality})
        self._sensor_by_channel[channel] = tok
        return tok

    def add_default_sensors(self) -> dict[str, str]:
        """Sensor records for the 6 cameras and LIDAR_TOP; returns channel -> token."""
        out = {ch: self.add_sensor(ch, "camera") for ch in CAMERA_CHANNELS}
        out[LIDAR_CHANNEL] = self.add_sensor(LIDAR_CHANNEL, "lidar")
        return out

    def add_calibrated_sensor(self, channel: str, translation, rotation_wxyz,
                              camera_intrinsic=None) -> str:
        if channel not in self._sensor_by_channel:
            modality = "lidar" if "LIDAR" in channel else "radar" if "RADAR" in channel else "camera"
            self.add_sensor(channel, modality)
        if camera_intrinsic is None:
            intr: list = []
        else:
            k = np.asarray(camera_intrinsic, dtype=float)
            if k.shape != (3, 3) or not np.all(np.isfinite(k)):
                raise ValueError(f"calibrated_sensor.camera_intrinsic ({channel}): need a finite 3x3, got {k.shape}")
            intr = k.tolist()
        return self._add("calibrated_sensor", {
            "sensor_token": self._sensor_by_channel[channel],
            "translation": _floats(translation, 3, f"calibrated_sensor.translation ({channel})"),
            "rotation": _floats(rotation_wxyz, 4, f"calibrated_sensor.rotation ({channel})"),
            "camera_intrinsic": intr,
        })

    def add_scene(self, name: str, log_token: str, description: str = "") -> str:
        self.get("log", log_token)
        if any(s["name"] == name for s in self.tables["scene"]):
            raise ValueError(f"scene.name: duplicate {name!r}")
        return self._add("scene", {"log_token": log_token, "nbr_samples": 0, "first_sample_token": "",
                                   "last_sample_token": "", "name": name, "description": description})

    def add_sample(self, scene_token: str, timestamp: int) -> str:
        self.get("scene", scene_token)
        chain = self._scene_samples[scene_token]
        if chain and int(timestamp) <= self.get("sample", chain[-1])["timestamp"]:
            raise ValueError(f"sample.timestamp: {timestamp} not after the previous sample of scene {scene_token}")
        tok = self._add("sample", {"timestamp": int(timestamp), "prev": "", "next": "", "scene_token": scene_token})
        chain.append(tok)
        return tok

    def add_ego_pose(self, translation, rotation_wxyz, timestamp: int) -> str:
        return self._add("ego_pose", {"timestamp": int(timestamp),
                                      "rotation": _floats(rotation_wxyz, 4, "ego_pose.rotation"),
                                      "translation": _floats(translation, 3, "ego_pose.translation")})

    def add_sample_data(self, sample_token: str, ego_pose_token: str, calibrated_sensor_token: str,
                        filename: str, fileformat: str, width: int, height: int, timestamp: int,
                        is_key_frame: bool = True) -> str:
        sample = self.get("sample", sample_token)
        self.get("ego_pose", ego_pose_token)
        cs = self.get("calibrated_sensor", calibrated_sensor_token)
        channel = self.get("sensor", cs["sensor_token"])["channel"]
        tok = self._add("sample_data", {
            "sample_token": sample_token, "ego_pose_token": ego_pose_token,
            "calibrated_sensor_token": calibrated_sensor_token, "timestamp": int(timestamp),
            "fileformat": fileformat, "is_key_frame": bool(is_key_frame), "height": int(height),
            "width": int(width), "filename": str(filename), "prev": "", "next": "",
        })
        self._sd_chain[(sample["scene_token"], channel)].append(tok)
        return tok

    def category_token(self, category_name: str) -> str:
        """Token of ``category_name`` (a real nuScenes name), creating the record on demand."""
        if category_name not in CATEGORY_INDEX:
            raise ValueError(f"category.name: {category_name!r} is not a nuScenes v1.0 category")
        if category_name not in self._category_by_name:
            tok = self._add("category", {"name": category_name, "description": category_name,
                                         "index": CATEGORY_INDEX[category_name]},
                            token=make_token("category", category_name))
            self._category_by_name[category_name] = tok
        return self._category_by_name[category_name]

    def add_instance(self, category_name: str) -> str:
        return self._add("instance", {"category_token": self.category_token(category_name),
                                      "nbr_annotations": 0, "first_annotation_token": "",
                                      "last_annotation_token": ""})

    def add_annotation(self, sample_token: str, instance_token: str, translation, size_wlh, rotation_wxyz,
                       visibility: str = "4", num_lidar_pts: int = 10, num_radar_pts: int = 0,
                       attribute_tokens=()) -> str:
        self.get("sample", sample_token)
        self.get("instance", instance_token)
        self.get("visibility", str(visibility))
        attrs = [self.get("attribute", a)["token"] for a in attribute_tokens]
        size = _floats(size_wlh, 3, "sample_annotation.size")
        if min(size) <= 0:
            raise ValueError(f"sample_annotation.size: must be positive, got {size}")
        tok = self._add("sample_annotation", {
            "sample_token": sample_token, "instance_token": instance_token,
            "visibility_token": str(visibility), "attribute_tokens": attrs,
            "translation": _floats(translation, 3, "sample_annotation.translation"),
            "size": size, "rotation": _floats(rotation_wxyz, 4, "sample_annotation.rotation"),
            "prev": "", "next": "", "num_lidar_pts": int(num_lidar_pts), "num_radar_pts": int(num_radar_pts),
        })
        self._inst_anns[instance_token].append(tok)
        return tok

    # ------------------------------------------------------------------- write
    def _link(self) -> None:
        def chain(table: str, tokens: Sequence[str]) -> None:
            for i, tok in enumerate(tokens):
                rec = self._index[table][tok]
                rec["prev"] = tokens[i - 1] if i > 0 else ""
                rec["next"] = tokens[i + 1] if i + 1 < len(tokens) else ""

        for scene in self.tables["scene"]:
            toks = self._scene_samples.get(scene["token"], [])
            if not toks:
                raise ValueError(f"scene {scene['name']}: has no samples")
            chain("sample", toks)
            scene["nbr_samples"] = len(toks)
            scene["first_sample_token"], scene["last_sample_token"] = toks[0], toks[-1]
        for toks in self._sd_chain.values():
            chain("sample_data", toks)
        for inst in self.tables["instance"]:
            toks = self._inst_anns.get(inst["token"], [])
            if not toks:
                raise ValueError(f"instance {inst['token']}: has no annotations")
            chain("sample_annotation", toks)
            inst["nbr_annotations"] = len(toks)
            inst["first_annotation_token"], inst["last_annotation_token"] = toks[0], toks[-1]

    def _map_records(self, map_locations: Iterable[str] | None) -> list[dict]:
        logs_by_loc: dict[str, list[str]] = defaultdict(list)
        for log in self.tables["log"]:
            logs_by_loc[log["location"]].append(log["token"])
        locs = list(dict.fromkeys([*(map_locations or ()), *logs_by_loc]))
        if not locs:
            raise ValueError("map: no log and no map_locations; the devkit needs >= 1 map record")
        records = []
        for loc in locs:
            if loc not in LOCATIONS:
                raise ValueError(f"map_locations: {loc!r} is not one of {LOCATIONS}")
            tok = make_token("map", loc)
            records.append({"token": tok, "log_tokens": logs_by_loc.get(loc, []),
                            "category": "semantic_prior", "filename": f"maps/{tok}.png"})
        return records

    def write(self, splits: dict[str, list[str]] | None = None,
              map_locations: Iterable[str] | None = None) -> None:
        """Link chains, then write all 13 tables (+ ``splits.json``) atomically.

        Args:
            splits: ``{split_name: [scene names]}``; every name must be a scene.
            map_locations: extra locations to give a map record (logs' locations always get one).
        """
        self._link()
        maps = self._map_records(map_locations)
        tables = dict(self.tables)
        tables["map"] = maps
        tables["category"] = sorted(self.tables["category"], key=lambda c: c["index"])
        if not tables["category"]:
            self.category_token("vehicle.car")
            tables["category"] = list(self.tables["category"])
        if splits is not None:
            names = {s["name"] for s in self.tables["scene"]}
            for split, scenes in splits.items():
                missing = sorted(set(scenes) - names)
                if missing:
                    raise ValueError(f"splits.json: split {split!r} names unknown scenes {missing[:5]}")
        self.dataroot.mkdir(parents=True, exist_ok=True)
        png = _placeholder_png()
        for rec in maps:
            path = self.dataroot / rec["filename"]
            if not path.exists():
                atomic_write_bytes(path, png)
        final = self.dataroot / self.version
        tmp = Path(tempfile.mkdtemp(prefix=f".{self.version}.tmp-", dir=self.dataroot))
        try:
            for name in TABLES:
                with open(tmp / f"{name}.json", "w") as fh:
                    json.dump(tables[name], fh, indent=0, separators=(",", ":"))
            if splits is not None:
                with open(tmp / "splits.json", "w") as fh:
                    json.dump({k: list(v) for k, v in splits.items()}, fh, indent=1)
            replace_dir(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


def replace_dir(src: Path, dst: Path) -> None:
    """Move directory ``src`` onto ``dst`` (replacing an existing ``dst``) with renames only."""
    src, dst = Path(src), Path(dst)
    if dst.exists():
        old = dst.with_name(f".{dst.name}.old-{os.getpid()}")
        if old.exists():
            shutil.rmtree(old)
        os.replace(dst, old)
        os.replace(src, dst)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(src, dst)


class MapBuilder:
    """Build map-expansion layers: geometric records plus semantic layer records.

    Nodes are 2D global coordinates (metres).  Every ``add_*`` returns the new
    record's token; ``layers`` is the dict :func:`write_map_expansion` takes.
    """

    def __init__(self, location: str, seed: int = 0):
        self.location = location
        self.seed = seed
        self.layers: dict[str, list | dict] = {k: [] for k in MAP_LIST_LAYERS}
        self.layers.update({k: {} for k in MAP_DICT_LAYERS})
        self._n: dict[str, int] = defaultdict(int)

    def _tok(self, layer: str) -> str:
        self._n[layer] += 1
        return make_token(self.seed, self.location, layer, self._n[layer])

    def _nodes(self, xy) -> list[str]:
        pts = np.asarray(xy, dtype=float).reshape(-1, 2)
        toks = []
        for x, y in pts:
            tok = self._tok("node")
            self.layers["node"].append({"token": tok, "x": float(x), "y": float(y)})
            toks.append(tok)
        return toks

    def add_polygon(self, exterior_xy, holes_xy: Sequence = ()) -> str:
        """A polygon record from an exterior ring [K, 2] (not closed) and holes."""
        ext = np.asarray(exterior_xy, dtype=float).reshape(-1, 2)
        if len(ext) > 1 and np.allclose(ext[0], ext[-1]):
            ext = ext[:-1]
        if len(ext) < 3:
            raise ValueError(f"map polygon: needs >= 3 exterior points, got {len(ext)}")
        tok = self._tok("polygon")
        holes = []
        for h in holes_xy:
            h = np.asarray(h, dtype=float).reshape(-1, 2)
            if len(h) > 1 and np.allclose(h[0], h[-1]):
                h = h[:-1]
            holes.append({"node_tokens": self._nodes(h)})
        self.layers["polygon"].append({"token": tok, "exterior_node_tokens": self._nodes(ext), "holes": holes})
        return tok

    def add_line(self, xy, spacing: float | None = 1.5) -> tuple[str, list[str]]:
        """A line record [K, 2], resampled every ``spacing`` metres; returns (line token, node tokens)."""
        pts = np.asarray(xy, dtype=float).reshape(-1, 2)
        if spacing is not None:
            pts = resample_polyline(pts, spacing)
        nodes = self._nodes(pts)
        tok = self._tok("line")
        self.layers["line"].append({"token": tok, "node_tokens": nodes})
        return tok, nodes

    def add_record(self, layer: str, **fields) -> str:
        """A semantic record of ``layer`` (e.g. ``walkway``) with the given fields."""
        if layer not in MAP_LIST_LAYERS or layer in ("node", "polygon", "line"):
            raise ValueError(f"map layer: {layer!r} is not a semantic list layer")
        tok = self._tok(layer)
        self.layers[layer].append({"token": tok, **fields})
        return tok


def resample_polyline(pts: np.ndarray, spacing: float) -> np.ndarray:
    """Points along polyline ``pts`` [K, 2] at most ``spacing`` apart, ends kept. Returns [M, 2]."""
    pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        return pts
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    if total <= 0:
        return pts[:1]
    n = max(int(np.ceil(total / spacing)), 1)
    t = np.linspace(0.0, total, n + 1)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def write_map_expansion(dataroot: str | Path, location: str, layers: dict,
                        canvas_edge: Sequence[float] | None = None) -> Path:
    """Write ``<dataroot>/maps/expansion/<location>.json`` atomically.

    Missing list layers become ``[]``, missing dict layers ``{}``; version is
    '1.3'; ``canvas_edge`` defaults to the nodes' max extent (+10 m).
    """
    if location not in LOCATIONS:
        raise ValueError(f"map location: {location!r} is not one of {LOCATIONS}")
    unknown = set(layers) - set(MAP_LIST_LAYERS) - set(MAP_DICT_LAYERS) - {"version", "canvas_edge"}
    if unknown:
        raise ValueError(f"map expansion {location}: unknown layer keys {sorted(unknown)}")
    obj: dict = {"version": MAP_VERSION}
    for key in MAP_LIST_LAYERS:
        obj[key] = list(layers.get(key, []))
    for key in MAP_DICT_LAYERS:
        obj[key] = dict(layers.get(key, {}))
    for rec in obj["drivable_area"]:
        if "polygon_tokens" not in rec:
            raise ValueError(f"map expansion {location}: drivable_area {rec.get('token')} lacks polygon_tokens")
    if canvas_edge is None:
        if obj["node"]:
            xs = [n["x"] for n in obj["node"]]
            ys = [n["y"] for n in obj["node"]]
            canvas_edge = [float(max(xs)) + 10.0, float(max(ys)) + 10.0]
        else:
            canvas_edge = [3000.0, 3000.0]
    obj["canvas_edge"] = [float(c) for c in canvas_edge]
    path = Path(dataroot) / "maps" / "expansion" / f"{location}.json"
    atomic_write_bytes(path, json.dumps(obj, separators=(",", ":")).encode())
    return path
