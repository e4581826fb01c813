"""Per-sample records from any nuScenes-format dataroot, through the devkit.

:func:`prepare` reads ``<dataroot>/<version>`` with ``nuscenes.NuScenes`` and
the map expansion with ``NuScenesMap`` (v1.0-mini, v1.0-trainval and the
synthetic world take the same path) and writes a cache (:mod:`.cache`).

Conventions (the VAD / ST-P3 evaluation protocol, as VAD's converter writes it):

- Frame: the keyframe's LIDAR_TOP frame at T (x right, y forward, metres).
  A trajectory point is the origin of a keyframe's LIDAR_TOP sensor, mapped
  lidar(T+k) -> global -> lidar(T) (as VAD does).
- Ego future ``ego_fut_trajs [6, 2]``: per-step displacements of the
  positions ``p_1..p_6`` from ``p_0 = 0``, walking ``sample.next``; past the
  scene end the last existing position is repeated (zero displacement) and
  ``ego_fut_masks`` is 0 there; ``fut_valid`` iff all 6 exist.  The command is
  :func:`schema.command_from_future` of the last (padded) position's x,
  rounded to 1e-6 m first (float noise of the pose chain must not flip a
  sample lying exactly on the +-2 m threshold).
- Ego history ``ego_his_trajs [2, 2]``, oldest first: ``[p_-1 - p_-2,
  p_0 - p_-1]``; a position before the scene start repeats the earliest
  existing one (so its displacement is 0) and ``ego_his_masks`` is 0 for a
  displacement whose older end does not exist.
- T-3: ``prev3_idx`` is the cache index of the keyframe 3 ``sample.prev``
  steps back; with fewer than 3 predecessors it is the sample itself and
  ``has_prev`` is False.  Its camera paths, lidar2img, future and command are
  that record's own.  ``prev_idx`` (-1 at a scene start) lets the dataset walk
  T-1..T-P for the temporal variant.
- Cameras, in :data:`schema.CAMERAS` order: file path relative to the
  dataroot, intrinsic ``[3, 3]``, ``lidar2img [4, 4]`` = K (padded to 4x4) @
  cam<-ego(t_cam) @ ego(t_cam)<-global @ global<-ego(T) @ ego(T)<-lidar, in
  pixels of the ORIGINAL image (the dataset rescales to the resized image),
  and image size ``(W, H)``.
- Agents: every annotation of the keyframe whose centre lies within
  ``agent_range`` (Chebyshev, metres) of the lidar origin; box ``(x, y, l, w,
  yaw)`` with yaw the angle of the box's length axis from +x, CCW.  Future
  ``[6, 5]`` follows ``sample_annotation.next``; step k counts (mask 1) only
  while the chain's annotation belongs to keyframe T+k, padded with the last
  valid box otherwise.
- Map: the ``map_layers`` (default drivable_area) polygons around the ego,
  from ``NuScenesMap.extract_polygon`` (an STRtree over the layer's records is
  built once per worker and location: ``get_records_in_patch`` scans every
  record per query), mapped into the lidar frame, unioned and clipped to the
  100 x 100 m window; if that is empty, ``fallback_layers`` (road_segment,
  lane) are used.  ``drivable_bev [200, 200]``: cell (row, col) is True iff
  its CENTRE ``x = (col + .5) / 2 - 50, y = 50 - (row + .5) / 2`` lies inside
  (``shapely.contains_xy``), per the schema's BEV convention.

The devkit is loaded once in the parent; worker processes (``fork``) inherit
it, and a ``spawn`` worker loads it once in its initializer.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from pathlib import Path

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import MultiPolygon, Polygon, box

from .cache import (CACHE_FORMAT_VERSION, DataError, cache_dir_for, check_settings, settings_hash,
                    write_cache)
from .schema import (BEV_RANGE, BEV_RES, BEV_SIZE, CAMERAS, N_FUTURE, N_HISTORY, PREV_OFFSET,
                     command_from_future)

TABLES: tuple[str, ...] = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)
DEFAULT_SETTINGS: dict = {
    "map_layers": ["drivable_area"],
    "fallback_layers": ["road_segment", "lane"],
    "agent_range": 60.0,
    "check_images": True,
}
LIDAR = "LIDAR_TOP"
CMD_DECIMALS = 6  # the command's x is rounded to 1 um so float noise never flips a +-2 m threshold

# ----------------------------------------------------------------------------- geometry


def quat_to_mat(wxyz) -> np.ndarray:
    """Rotation matrix ``[3, 3]`` of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def make_transform(translation, rotation_wxyz) -> np.ndarray:
    """The ``[4, 4]`` rigid transform child -> parent of a nuScenes record."""
    t = np.eye(4)
    t[:3, :3] = quat_to_mat(rotation_wxyz)
    t[:3, 3] = np.asarray(translation, dtype=np.float64)
    return t


def sensor_to_global(nusc, sd: dict) -> np.ndarray:
    """``[4, 4]`` sensor -> global for a sample_data record (ego pose at its timestamp)."""
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ep = nusc.get("ego_pose", sd["ego_pose_token"])
    return make_transform(ep["translation"], ep["rotation"]) @ make_transform(cs["translation"], cs["rotation"])


def box_in_frame(global_to_frame: np.ndarray, translation, size_wlh, rotation_wxyz) -> np.ndarray:
    """``(x, y, length, width, yaw)`` of a global box in a frame; yaw of the length axis from +x, CCW."""
    c = global_to_frame[:3, :3] @ np.asarray(translation, dtype=np.float64) + global_to_frame[:3, 3]
    axis = global_to_frame[:3, :3] @ quat_to_mat(rotation_wxyz)[:, 0]
    return np.array([c[0], c[1], size_wlh[1], size_wlh[0], np.arctan2(axis[1], axis[0])])


def bev_cell_centres() -> tuple[np.ndarray, np.ndarray]:
    """x, y ``[200, 200]`` of the BEV cell centres (schema convention)."""
    col = np.arange(BEV_SIZE)
    x = (col + 0.5) * BEV_RES - BEV_RANGE
    y = BEV_RANGE - (col + 0.5) * BEV_RES
    return np.broadcast_to(x[None, :], (BEV_SIZE, BEV_SIZE)), np.broadcast_to(y[:, None], (BEV_SIZE, BEV_SIZE))


def rasterize(geom) -> np.ndarray:
    """``[200, 200]`` bool: BEV cells whose centre lies inside ``geom`` (lidar-frame metres)."""
    if geom is None or geom.is_empty:
        return np.zeros((BEV_SIZE, BEV_SIZE), bool)
    xs, ys = bev_cell_centres()
    shapely.prepare(geom)
    return shapely.contains_xy(geom, xs, ys)


def polygons_of(geom) -> list[Polygon]:
    """The non-empty polygons of a (multi)polygon / geometry collection."""
    if geom is None or geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    if isinstance(geom, MultiPolygon):
        return [g for g in geom.geoms if not g.is_empty]
    return [p for g in getattr(geom, "geoms", []) for p in polygons_of(g)]


# ----------------------------------------------------------------------------- validation


def validate_dataroot(dataroot: str | Path, version: str) -> None:
    """Check that the 13 tables of ``<dataroot>/<version>`` exist.

    Raises:
        DataError: empty / missing dataroot, unknown version (listing those
            present) or a missing table, each naming the path.
    """
    root = Path(dataroot)
    present = sorted(p.name for p in root.iterdir() if (p / "sample.json").exists()) if root.is_dir() else []
    if not (root / version).is_dir():
        if not present:
            raise DataError(f"dataroot {root} has no nuScenes tables (no {root / version}); point --data.dataroot "
                            f"at a nuScenes dataroot or set --data.synthesize true to build the synthetic world")
        raise DataError(f"version {version!r} not found: no {root / version}; versions present in {root}: "
                        f"{', '.join(present)}")
    for table in TABLES:
        f = root / version / f"{table}.json"
        if not f.exists():
            raise DataError(f"{f} not found")


def dataroot_identity(dataroot: str | Path, version: str) -> dict:
    """Size and mtime of each table and map-expansion file: changes when the data changes."""
    root = Path(dataroot)
    ident = {}
    files = [root / version / f"{t}.json" for t in TABLES]
    files += sorted((root / "maps" / "expansion").glob("*.json"))
    for f in files:
        st = f.stat()
        ident[str(f.relative_to(root))] = [st.st_size, st.st_mtime_ns]
    return ident


def expected_settings(dataroot: str | Path, version: str, **settings) -> dict:
    """The full settings dict a cache of this dataroot and these prepare settings carries."""
    unknown = set(settings) - set(DEFAULT_SETTINGS)
    if unknown:
        raise DataError(f"prepare: unknown settings {sorted(unknown)}; known: {sorted(DEFAULT_SETTINGS)}")
    prep = {**DEFAULT_SETTINGS, **settings}
    prep["map_layers"] = list(prep["map_layers"])
    prep["fallback_layers"] = list(prep["fallback_layers"])
    prep["agent_range"] = float(prep["agent_range"])
    prep["check_images"] = bool(prep["check_images"])
    return {"format": CACHE_FORMAT_VERSION, "version": version, "prepare": prep,
            "identity": dataroot_identity(dataroot, version)}


def cache_path(dataroot: str | Path, version: str, out: str | Path, **settings) -> Path:
    """Where :func:`prepare` puts (or finds) the cache for these inputs."""
    validate_dataroot(dataroot, version)
    return cache_dir_for(out, version, expected_settings(dataroot, version, **settings))


# ----------------------------------------------------------------------------- worker state

_STATE: dict = {}


def _load_devkit(dataroot: str, version: str, prep: dict) -> None:
    """Load NuScenes once per process (a forked worker inherits the parent's)."""
    if _STATE.get("key") == (dataroot, version):
        _STATE["prep"] = prep
        return
    from nuscenes.nuscenes import NuScenes

    _STATE.clear()
    _STATE.update(key=(dataroot, version), nusc=NuScenes(version=version, dataroot=dataroot, verbose=False),
                  prep=prep, maps={})


def _layer_index(location: str, layer: str, maps: dict | None = None, dataroot: str | None = None):
    """(STRtree, geometries) of one map layer's records, global frame, built once per process
    (in ``maps`` of ``dataroot``; by default the loaded devkit's)."""
    maps = _STATE["maps"] if maps is None else maps
    if (location, layer) not in maps:
        from nuscenes.map_expansion.map_api import NuScenesMap

        if location not in maps:
            maps[location] = NuScenesMap(dataroot=str(_STATE["key"][0] if dataroot is None else dataroot),
                                         map_name=location)
        nmap = maps[location]
        geoms = []
        for rec in getattr(nmap, layer):
            tokens = rec["polygon_tokens"] if "polygon_tokens" in rec else [rec["polygon_token"]]
            for tok in tokens:
                poly = nmap.extract_polygon(tok)
                if not poly.is_valid:
                    poly = poly.buffer(0)
                if not poly.is_empty:
                    geoms.append(poly)
        maps[(location, layer)] = (shapely.STRtree(geoms), geoms)
    return maps[(location, layer)]


def _map_in_window(location: str, layers: list[str], lidar_to_global: np.ndarray, maps: dict | None = None,
                   dataroot: str | None = None):
    """Union of the layers' polygons in the lidar frame, clipped to the BEV window (or None)."""
    g2l = np.linalg.inv(lidar_to_global)
    centre = lidar_to_global[:2, 3]
    r = BEV_RANGE * np.sqrt(2.0) + 1.0
    query = box(centre[0] - r, centre[1] - r, centre[0] + r, centre[1] + r)
    z = lidar_to_global[2, 3] - 1.8  # map polygons lie on the ground; z barely matters for x, y
    params = [g2l[0, 0], g2l[0, 1], g2l[1, 0], g2l[1, 1],
              g2l[0, 2] * z + g2l[0, 3], g2l[1, 2] * z + g2l[1, 3]]
    window = box(-BEV_RANGE, -BEV_RANGE, BEV_RANGE, BEV_RANGE)
    parts = []
    for layer in layers:
        tree, geoms = _layer_index(location, layer, maps, dataroot)
        for i in tree.query(query, predicate="intersects"):
            clipped = affinity.affine_transform(geoms[i], params).intersection(window)
            if not clipped.is_empty:
                parts.append(clipped)
    if not parts:
        return None
    return shapely.unary_union(parts)


def map_geometry(location: str, layers: list[str], fallback_layers: list[str], lidar_to_global: np.ndarray,
                 maps: dict | None = None, dataroot: str | None = None) -> tuple:
    """(the map in the lidar frame of ``lidar_to_global [4, 4]``, clipped to the BEV window, or None;
    whether ``fallback_layers`` gave it): ``layers`` first, the fallback where they leave it empty.
    ``maps`` / ``dataroot``: where the layers' indexes live (default: the loaded devkit's); the
    cache and ``coirl sim``'s privileged batch (:mod:`coirl.sim.batch`) both rasterise this."""
    geom = _map_in_window(location, layers, lidar_to_global, maps, dataroot)
    if geom is not None and not geom.is_empty:
        return geom, False
    return (_map_in_window(location, fallback_layers, lidar_to_global, maps, dataroot) if fallback_layers
            else None), True


# ----------------------------------------------------------------------------- one scene


def _scene_samples(nusc, scene: dict) -> list[dict]:
    out, tok = [], scene["first_sample_token"]
    while tok:
        s = nusc.get("sample", tok)
        out.append(s)
        tok = s["next"]
    return out


def ego_offsets(positions: np.ndarray, idx: int) -> dict:
    """The ego's future, history and command at keyframe ``idx`` of a scene (module docstring).

    Args:
        positions: ``[n, 2]`` lidar origins of the scene's ``n`` keyframes, in the lidar frame of
            keyframe ``idx`` (so ``positions[idx]`` is 0).
        idx: the keyframe.

    Returns:
        ``ego_fut_trajs [6, 2]`` and ``ego_fut_masks [6]`` (float32; past the scene end the last
        position repeats, mask 0), ``fut_valid`` (bool), ``cmd`` (0 right, 1 left, 2 straight, of
        the last padded future position's x rounded to 1e-6 m), ``ego_his_trajs [2, 2]`` and
        ``ego_his_masks [2]`` (float32, oldest first; before the scene start the earliest
        position repeats, mask 0). The cache is written with it, and the closed loop builds its
        history and command with it.
    """
    n = len(positions)
    fut = np.zeros((N_FUTURE + 1, 2))
    fut_mask = np.zeros(N_FUTURE, np.float32)
    for k in range(1, N_FUTURE + 1):
        if idx + k < n:
            fut[k] = positions[idx + k]
            fut_mask[k - 1] = 1.0
        else:
            fut[k] = fut[k - 1]
    his = np.zeros((N_HISTORY + 1, 2))  # oldest first, his[-1] = p_0 = 0
    his_mask = np.zeros(N_HISTORY, np.float32)
    for k in range(1, N_HISTORY + 1):
        j = N_HISTORY - k
        if idx - k >= 0:
            his[j] = positions[idx - k]
        else:
            his[j] = his[j + 1]
    for m in range(N_HISTORY):  # displacement m goes from his[m] to his[m + 1]
        his_mask[m] = 1.0 if idx - (N_HISTORY - m) >= 0 else 0.0
    return {
        "ego_fut_trajs": np.diff(fut, axis=0).astype(np.float32),
        "ego_fut_masks": fut_mask,
        "fut_valid": bool(fut_mask.all()),
        "cmd": command_from_future(round(float(fut[-1, 0]), CMD_DECIMALS)),
        "ego_his_trajs": np.diff(his, axis=0).astype(np.float32),
        "ego_his_masks": his_mask,
    }


def prepare_scene(scene_token: str) -> dict:
    """Records of every keyframe of one scene (uses the process's loaded devkit)."""
    nusc, prep = _STATE["nusc"], _STATE["prep"]
    scene = nusc.get("scene", scene_token)
    location = nusc.get("log", scene["log_token"])["location"]
    samples = _scene_samples(nusc, scene)
    n = len(samples)
    l2g = [sensor_to_global(nusc, nusc.get("sample_data", s["data"][LIDAR])) for s in samples]
    origins = np.stack([t[:3, 3] for t in l2g])  # [n, 3] global lidar origins
    rec: dict[str, list] = {k: [] for k in (
        "tokens", "timestamp", "ego_fut_trajs", "ego_fut_masks", "fut_valid", "cmd", "ego_his_trajs",
        "ego_his_masks", "cam_paths", "cam_intrinsic", "lidar2img", "img_size", "agent_count", "agent_boxes",
        "agent_category", "agent_num_pts", "agent_fut_boxes", "agent_fut_masks", "ring_is_hole", "ring_size",
        "ring_count", "mappt_xy", "bev", "map_fallback")}
    rng = prep["agent_range"]
    for idx, s in enumerate(samples):
        g2l = np.linalg.inv(l2g[idx])
        pos = (origins @ g2l[:3, :3].T + g2l[:3, 3])[:, :2]
        for k, v in ego_offsets(pos, idx).items():
            rec[k].append(v)
        rec["tokens"].append(s["token"])
        rec["timestamp"].append(s["timestamp"])
        # cameras
        paths, intr, l2i, size = [], [], [], []
        for cam in CAMERAS:
            if cam not in s["data"]:
                raise DataError(f"sample {s['token']} of scene {scene['name']} has no {cam} sample_data")
            sd = nusc.get("sample_data", s["data"][cam])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            k3 = np.asarray(cs["camera_intrinsic"], dtype=np.float64)
            if k3.shape != (3, 3):
                raise DataError(f"calibrated_sensor {cs['token']} ({cam}): camera_intrinsic is not 3x3")
            view = np.eye(4)
            view[:3, :3] = k3
            l2i.append(view @ np.linalg.inv(sensor_to_global(nusc, sd)) @ l2g[idx])
            paths.append(sd["filename"])
            intr.append(k3)
            size.append((sd["width"], sd["height"]))
        rec["cam_paths"].append(paths)
        rec["cam_intrinsic"].append(np.stack(intr))
        rec["lidar2img"].append(np.stack(l2i))
        rec["img_size"].append(size)
        # agents
        future_tokens = [samples[idx + k]["token"] if idx + k < n else None for k in range(1, N_FUTURE + 1)]
        count = 0
        for ann_tok in s["anns"]:
            ann = nusc.get("sample_annotation", ann_tok)
            b = box_in_frame(g2l, ann["translation"], ann["size"], ann["rotation"])
            if max(abs(b[0]), abs(b[1])) > rng:
                continue
            fut = np.repeat(b[None], N_FUTURE, axis=0)
            fmask = np.zeros(N_FUTURE, np.float32)
            cur, last = ann, b
            for k in range(N_FUTURE):
                if not cur["next"] or future_tokens[k] is None:
                    break
                cur = nusc.get("sample_annotation", cur["next"])
                if cur["sample_token"] != future_tokens[k]:
                    break
                last = box_in_frame(g2l, cur["translation"], cur["size"], cur["rotation"])
                fmask[k] = 1.0
                fut[k] = last
            fut[int(fmask.sum()):] = last
            inst = nusc.get("instance", ann["instance_token"])
            rec["agent_boxes"].append(b)
            rec["agent_category"].append(nusc.get("category", inst["category_token"])["name"])
            rec["agent_num_pts"].append(int(ann["num_lidar_pts"]) + int(ann["num_radar_pts"]))
            rec["agent_fut_boxes"].append(fut)
            rec["agent_fut_masks"].append(fmask)
            count += 1
        rec["agent_count"].append(count)
        # map
        geom, fallback = map_geometry(location, prep["map_layers"], prep["fallback_layers"], l2g[idx])
        rings = 0
        for poly in polygons_of(geom):
            for ring, hole in [(poly.exterior, False)] + [(r, True) for r in poly.interiors]:
                xy = np.asarray(ring.coords)[:-1, :2]
                rec["mappt_xy"].append(xy)
                rec["ring_size"].append(len(xy))
                rec["ring_is_hole"].append(hole)
                rings += 1
        rec["ring_count"].append(rings)
        rec["bev"].append(np.packbits(rasterize(geom).reshape(-1)))
        rec["map_fallback"].append(fallback)
    rec["scene_name"] = scene["name"]
    rec["location"] = location
    return rec


# ----------------------------------------------------------------------------- assembly


def _assemble(parts: list[dict]) -> tuple[dict, dict, np.ndarray]:
    """Concatenate per-scene records into (meta, arrays, packed bev)."""
    categories = sorted({c for p in parts for c in p["agent_category"]})
    cat_index = {c: i for i, c in enumerate(categories)}
    meta = {"tokens": [], "cam_paths": [], "scenes": [p["scene_name"] for p in parts],
            "scene_locations": [p["location"] for p in parts], "categories": categories}
    scene_idx, prev_idx = [], []
    start = 0
    for si, p in enumerate(parts):
        n = len(p["tokens"])
        meta["tokens"] += p["tokens"]
        meta["cam_paths"] += p["cam_paths"]
        scene_idx += [si] * n
        prev_idx += [-1] + list(range(start, start + n - 1))
        start += n
    prev_idx = np.asarray(prev_idx, np.int64)
    prev3 = np.arange(len(prev_idx))
    has_prev = np.ones(len(prev_idx), bool)
    for i in range(len(prev_idx)):
        j = i
        for _ in range(PREV_OFFSET):
            j = prev_idx[j] if j >= 0 else -1
        if j < 0:
            has_prev[i] = False
        else:
            prev3[i] = j

    def cat(key, dtype, shape):
        rows = [x for p in parts for x in p[key]]
        return np.asarray(rows, dtype).reshape((len(rows),) + shape) if rows else np.zeros((0,) + shape, dtype)

    def offsets(key):
        counts = [c for p in parts for c in p[key]]
        return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    ring_off = offsets("ring_count")
    ring_size = cat("ring_size", np.int64, ())
    ring_pt_end = np.concatenate([[0], np.cumsum(ring_size)]).astype(np.int64)
    mappt = [x for p in parts for x in p["mappt_xy"]]
    arrays = {
        "timestamp": cat("timestamp", np.int64, ()),
        "scene_idx": np.asarray(scene_idx, np.int64),
        "prev_idx": prev_idx,
        "prev3_idx": prev3.astype(np.int64),
        "has_prev": has_prev,
        "ego_fut_trajs": cat("ego_fut_trajs", np.float32, (N_FUTURE, 2)),
        "ego_fut_masks": cat("ego_fut_masks", np.float32, (N_FUTURE,)),
        "fut_valid": cat("fut_valid", bool, ()),
        "cmd": cat("cmd", np.int64, ()),
        "ego_his_trajs": cat("ego_his_trajs", np.float32, (N_HISTORY, 2)),
        "ego_his_masks": cat("ego_his_masks", np.float32, (N_HISTORY,)),
        "cam_intrinsic": cat("cam_intrinsic", np.float64, (len(CAMERAS), 3, 3)),
        "lidar2img": cat("lidar2img", np.float64, (len(CAMERAS), 4, 4)),
        "img_size": cat("img_size", np.int64, (len(CAMERAS), 2)),
        "agent_offsets": offsets("agent_count"),
        "agent_boxes": cat("agent_boxes", np.float32, (5,)),
        "agent_category": np.asarray([cat_index[c] for p in parts for c in p["agent_category"]], np.int64),
        "agent_num_pts": cat("agent_num_pts", np.int64, ()),
        "agent_fut_boxes": cat("agent_fut_boxes", np.float32, (N_FUTURE, 5)),
        "agent_fut_masks": cat("agent_fut_masks", np.float32, (N_FUTURE,)),
        "ring_offsets": ring_off,
        "ring_is_hole": cat("ring_is_hole", bool, ()),
        "ring_size": ring_size,
        "mappt_offsets": ring_pt_end[ring_off],
        "mappt_xy": np.concatenate(mappt).astype(np.float32) if mappt else np.zeros((0, 2), np.float32),
        "map_fallback": cat("map_fallback", bool, ()),
    }
    bev = np.stack([x for p in parts for x in p["bev"]]) if meta["tokens"] else np.zeros((0, 5000), np.uint8)
    return meta, arrays, bev


def _check_inputs(nusc, dataroot: Path, check_images: bool, prep: dict) -> None:
    """Map-expansion files for every location; every camera file (one line per problem)."""
    for log in nusc.log:
        f = dataroot / "maps" / "expansion" / f"{log['location']}.json"
        if not f.exists():
            raise DataError(f"map expansion {f} not found (needed for layers {prep['map_layers']} of location "
                            f"{log['location']})")
    if not check_images:
        return
    missing = []
    for s in nusc.sample:
        for cam in CAMERAS:
            if cam in s["data"]:
                p = dataroot / nusc.get("sample_data", s["data"][cam])["filename"]
                if not p.exists():
                    missing.append(p)
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise DataError(f"image file {missing[0]} not found{more}")


def prepare(dataroot: str | Path, version: str, out: str | Path, *, num_workers: int | None = None,
            progress: bool = True, **settings) -> Path:
    """Build (or find) the cache of ``<dataroot>/<version>`` under ``out``.

    Args:
        dataroot: nuScenes dataroot (holds ``<version>/``, ``maps/``, ``samples/``).
        version: table folder, e.g. ``v1.0-mini``, ``v1.0-trainval``, ``v1.0-synth``.
        out: parent folder of the caches.
        num_workers: processes over scenes; None: ``min(cpu_count, scenes, 8)``; 0/1: in-process.
        progress: show a tqdm bar.
        **settings: ``map_layers``, ``fallback_layers``, ``agent_range``,
            ``check_images`` (see :data:`DEFAULT_SETTINGS`).

    Returns:
        The cache folder ``<out>/<version>-<hash>``.

    Raises:
        DataError: one line naming the missing or bad path.
    """
    dataroot = Path(dataroot)
    validate_dataroot(dataroot, version)
    full = expected_settings(dataroot, version, **settings)
    path = cache_dir_for(out, version, full)
    if (path / "settings.json").exists():
        check_settings(path, full)
        return path
    prep = full["prepare"]
    t0 = time.time()
    _load_devkit(str(dataroot), version, prep)
    nusc = _STATE["nusc"]
    _check_inputs(nusc, dataroot, prep["check_images"], prep)
    scenes = [s["token"] for s in nusc.scene]
    if not scenes:
        raise DataError(f"{dataroot / version / 'scene.json'} has no scenes")
    workers = min(os.cpu_count() or 1, len(scenes), 8) if num_workers is None else num_workers
    from tqdm import tqdm

    bar = dict(total=len(scenes), desc=f"prepare {version}", unit="scene", disable=not progress)
    if workers <= 1:
        parts = [prepare_scene(s) for s in tqdm(scenes, **bar)]
    else:
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        ctx = mp.get_context(method)
        with ctx.Pool(workers, initializer=_load_devkit, initargs=(str(dataroot), version, prep)) as pool:
            parts = list(tqdm(pool.imap(prepare_scene, scenes), **bar))
    _STATE.clear()  # free the devkit tables: the trainer process (and its forked loaders) never need them
    meta, arrays, bev = _assemble(parts)
    meta["dataroot"] = str(dataroot.resolve())
    meta["build_seconds"] = round(time.time() - t0, 3)
    write_cache(path, full, meta, arrays, bev)
    return path


def cache_summary(path: str | Path) -> str:
    """One line: samples, scenes, build time and settings hash of a cache folder."""
    with open(Path(path) / "meta.json") as fh:
        meta = json.load(fh)
    with open(Path(path) / "settings.json") as fh:
        h = settings_hash(json.load(fh))
    return (f"{path}: {len(meta['tokens'])} samples, {len(meta['scenes'])} scenes, built in "
            f"{meta.get('build_seconds', float('nan')):.1f} s, hash {h}")
