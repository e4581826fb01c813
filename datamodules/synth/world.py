"""Road network of one synthetic scene: arms around an intersection, lanes, map.

A scene's world is one 3- or 4-way intersection (a "plaza" of half-size
``h = W / 2 + r_c`` with rounded kerb corners) and straight or curved arms.
The ego's route enters by the south arm and leaves by the arm its maneuver
names (left / right / straight).  Everything is built in a local frame with
the intersection at the origin, then moved to the scene's global placement.

City styles (:data:`CITIES`) set the traffic side, lane widths and counts,
corner radii, speed limits, parking and the colour palette.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from shapely import affinity
from shapely.geometry import MultiPolygon, Point, Polygon, box
from shapely.ops import unary_union

from coirl.datamodules.synth.writer import MapBuilder, resample_polyline

PATH_DS = 0.5  # m, sampling of every path

# ----------------------------------------------------------------------------- cities


@dataclass(frozen=True)
class CityStyle:
    """Road design and palette of one map location (colours are BGR uint8)."""

    location: str
    lht: bool  # left-hand traffic
    lane_width: float
    lanes_per_dir: tuple[int, ...]  # per road class, aligned with speed_limits
    corner_radius: tuple[float, float]
    walk_width: float
    speed_limits: tuple[float, ...]  # m/s, one per road class, slowest first
    parking_prob: float
    p_four_way: float
    curve_radius: tuple[float, float]
    asphalt: tuple[int, int, int]
    marking: tuple[int, int, int]
    centre_line: tuple[int, int, int]
    sidewalk: tuple[int, int, int]
    offroad: tuple[int, int, int]
    sky_top: tuple[int, int, int]
    sky_horizon: tuple[int, int, int]
    crossing: tuple[int, int, int]
    double_centre: bool


CITIES: dict[str, CityStyle] = {
    "singapore-onenorth": CityStyle(
        "singapore-onenorth", True, 3.2, (1, 2), (7.0, 9.0), 3.0, (11.1, 13.9), 0.5, 0.5, (45.0, 90.0),
        (92, 92, 96), (225, 225, 225), (230, 230, 230), (170, 178, 182), (70, 125, 80),
        (215, 170, 120), (235, 220, 205), (235, 235, 235), False),
    "singapore-hollandvillage": CityStyle(
        "singapore-hollandvillage", True, 3.0, (1, 2), (6.0, 8.0), 3.5, (8.3, 11.1), 0.7, 0.4, (35.0, 70.0),
        (84, 86, 92), (220, 220, 220), (225, 225, 225), (150, 165, 180), (60, 115, 70),
        (210, 165, 110), (230, 215, 200), (230, 230, 230), False),
    "singapore-queenstown": CityStyle(
        "singapore-queenstown", True, 3.3, (1, 2), (7.0, 10.0), 2.5, (11.1, 16.7), 0.35, 0.6, (50.0, 110.0),
        (98, 98, 100), (230, 230, 230), (235, 235, 235), (175, 175, 175), (75, 130, 95),
        (220, 175, 125), (240, 225, 210), (240, 240, 240), False),
    "boston-seaport": CityStyle(
        "boston-seaport", False, 3.6, (1, 2, 2), (9.0, 12.0), 4.0, (11.2, 13.4, 15.6), 0.45, 0.55, (60.0, 120.0),
        (58, 60, 64), (205, 205, 210), (40, 190, 225), (135, 140, 150), (95, 105, 110),
        (190, 180, 170), (215, 215, 215), (215, 215, 215), True),
}
SINGAPORE = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown")
BOSTON = ("boston-seaport",)


def centre_style(style: CityStyle, road_class: int) -> str:
    """How the centre line of a road of class ``road_class`` looks: the slowest class (residential)
    is ``dashed``, the fastest class of a city with double centre lines ``double``, else ``solid``.
    With the lane count (:attr:`CityStyle.lanes_per_dir`) this makes a road's class, and so its
    speed limit, visible in the cameras, as on real roads."""
    if road_class == 0:
        return "dashed"
    if style.double_centre and road_class == len(style.speed_limits) - 1:
        return "double"
    return "solid"


def city_of(location: str) -> str:
    """'singapore' or 'boston' for a nuScenes location."""
    return "boston" if location.startswith("boston") else "singapore"


# ----------------------------------------------------------------------------- paths


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class Path:
    """A polyline sampled every ``PATH_DS`` m: ``xy`` [J, 2], ``s`` [J], ``yaw`` [J], ``kappa`` [J]."""

    def __init__(self, xy, resample: bool = True):
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        if resample:
            keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
            xy = resample_polyline(xy[keep], PATH_DS)
        if len(xy) < 2:
            raise ValueError("Path: needs at least 2 distinct points")
        self.xy = xy
        d = np.diff(xy, axis=0)
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(d, axis=1))])
        g = np.gradient(xy, axis=0)
        self.yaw = np.arctan2(g[:, 1], g[:, 0])
        dyaw = np.gradient(np.unwrap(self.yaw))
        ds = np.gradient(self.s)
        self.kappa = dyaw / np.maximum(ds, 1e-6)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose(self, s):
        """(x, y, yaw) arrays at arc lengths ``s`` (clipped to the path)."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        uy = np.unwrap(self.yaw)
        return x, y, _wrap(np.interp(s, self.s, uy))

    def offset(self, d) -> "Path":
        """Lateral offset by ``d`` metres (left positive; scalar or per-sample [J])."""
        n = np.stack([-np.sin(self.yaw), np.cos(self.yaw)], axis=1)
        return Path(self.xy + n * np.broadcast_to(np.asarray(d, float), self.s.shape)[:, None], resample=False)

    def reversed(self) -> "Path":
        return Path(self.xy[::-1])

    def project(self, xy) -> np.ndarray:
        """Arc length of the nearest path sample for each point [K, 2]."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        d2 = ((xy[:, None, :] - self.xy[None]) ** 2).sum(-1)
        return self.s[np.argmin(d2, axis=1)]

    def transformed(self, rot: float, origin) -> "Path":
        c, s_ = math.cos(rot), math.sin(rot)
        xy = self.xy @ np.array([[c, s_], [-s_, c]]) + np.asarray(origin, float)
        return Path(xy, resample=False)


def concat(paths: list[Path]) -> Path:
    """Join paths end to start (duplicate joint points dropped)."""
    pts = [paths[0].xy]
    for p in paths[1:]:
        pts.append(p.xy[1:] if np.linalg.norm(p.xy[0] - pts[-1][-1]) < 1e-3 else p.xy)
    return Path(np.concatenate(pts), resample=True)


def centreline(start, heading: float, pieces: list[tuple]) -> tuple[np.ndarray, list[dict]]:
    """Polyline from ``pieces`` (``('S', L)`` or ``('A', R, signed angle)``) and their arclines.

    Returns (xy [J, 2], arcline records in nuScenes' arcline_path_3 form).
    """
    x, y, h = float(start[0]), float(start[1]), float(heading)
    pts = [(x, y)]
    arcs = []
    for pc in pieces:
        if pc[0] == "S":
            L = float(pc[1])
            n = max(int(L / PATH_DS), 1)
            for i in range(1, n + 1):
                pts.append((x + math.cos(h) * L * i / n, y + math.sin(h) * L * i / n))
            arcs.append({"start_pose": [x, y, h], "shape": "LSL", "radius": 999.0, "segment_length": [0.0, L, 0.0]})
            x, y = pts[-1]
        else:
            R, ang = float(pc[1]), float(pc[2])
            sgn = 1.0 if ang > 0 else -1.0
            cx, cy = x - sgn * R * math.sin(h), y + sgn * R * math.cos(h)
            n = max(int(R * abs(ang) / PATH_DS), 2)
            a0 = h - sgn * math.pi / 2
            for i in range(1, n + 1):
                a = a0 + ang * i / n
                pts.append((cx + R * math.cos(a), cy + R * math.sin(a)))
            arcs.append({"start_pose": [x, y, h], "shape": "LSL" if sgn > 0 else "RSR", "radius": R,
                         "segment_length": [R * abs(ang), 0.0, 0.0]})
            h += ang
            x, y = pts[-1]
    for a in arcs:
        a["start_pose"][2] = float(_wrap(a["start_pose"][2]))
    return np.asarray(pts), arcs


# ----------------------------------------------------------------------------- world

DIRS = {"S": -math.pi / 2, "E": 0.0, "N": math.pi / 2, "W": math.pi}
MANEUVER_EXIT = {"straight": "N", "left": "W", "right": "E"}


@dataclass
class Arm:
    """One road leaving the intersection; ``centre`` starts at the plaza edge going outward."""

    name: str
    centre: Path
    pieces: list
    n_out: int
    n_in: int
    speed_limit: float
    parking: tuple[float, float] | None  # outward arc-length range of kerb parking (both sides)
    lanes_out: list[Path] = field(default_factory=list)
    lanes_in: list[Path] = field(default_factory=list)


@dataclass
class World:
    """A scene's road network in global coordinates."""

    style: CityStyle
    route: str
    h: float  # plaza half-size
    width: float  # full road width W
    arms: dict[str, Arm]
    drivable: Polygon | MultiPolygon
    plaza: Polygon
    arm_polys: dict[str, Polygon]
    walkway: Polygon | MultiPolygon
    crossings: list[Polygon]
    stop_lines: list[Polygon]
    parking_polys: list[Polygon]
    road_dividers: list[np.ndarray]
    lane_dividers: list[np.ndarray]
    edge_lines: list[np.ndarray]
    connectors: dict[tuple[str, int, str], Path]  # (from arm, lane, to arm) -> path
    ego_lane: int
    rot: float
    origin: np.ndarray
    road_class: int = 0  # index into style.speed_limits / lanes_per_dir
    centre: str = "solid"  # centre-line look, see centre_style

    def to_global(self, xy) -> np.ndarray:
        c, s = math.cos(self.rot), math.sin(self.rot)
        return np.asarray(xy, float) @ np.array([[c, s], [-s, c]]) + self.origin

    def lane_offset(self, k: int) -> float:
        """Lateral offset of outward lane k (left positive) from the arm centreline."""
        side = 1.0 if self.style.lht else -1.0
        return side * (k + 0.5) * self.style.lane_width

    def route_path(self, src: str, lane: int, dst: str) -> Path:
        """Inward lane of ``src`` -> connector -> outward lane of ``dst``."""
        return concat([self.arms[src].lanes_in[lane], self.connectors[(src, lane, dst)],
                       self.arms[dst].lanes_out[lane]])


def _strip(path: Path, left: float, right: float, s0: float = 0.0, s1: float | None = None) -> Polygon:
    """Polygon between lateral offsets ``right`` < ``left`` of ``path`` over [s0, s1]."""
    s1 = path.length if s1 is None else s1
    ss = np.linspace(s0, s1, max(int((s1 - s0) / PATH_DS), 1) + 1)
    x, y, yaw = path.pose(ss)
    xy = np.stack([x, y], axis=1)
    n = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    ring = np.concatenate([xy + n * left, (xy + n * right)[::-1]])
    poly = Polygon(ring)
    return poly if poly.is_valid else poly.buffer(0)


def _connector(p0, h0, p1, h1) -> Path:
    """Straight line or near-circular cubic Bezier from pose (p0, h0) to (p1, h1)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    t0 = np.array([math.cos(h0), math.sin(h0)])
    t1 = np.array([math.cos(h1), math.sin(h1)])
    if abs(_wrap(h1 - h0)) < 1e-3:
        return Path(np.stack([p0, p1]))
    # radius from the turn geometry: the distance to the corner point along each tangent
    A = np.stack([t0, -t1], axis=1)
    lam = np.linalg.solve(A, p1 - p0)
    d0, d1 = abs(lam[0]), abs(lam[1])
    k = 0.5523
    c = np.stack([p0, p0 + t0 * d0 * k, p1 - t1 * d1 * k, p1])
    t = np.linspace(0, 1, 80)[:, None]
    pts = (1 - t) ** 3 * c[0] + 3 * (1 - t) ** 2 * t * c[1] + 3 * (1 - t) * t ** 2 * c[2] + t ** 3 * c[3]
    return Path(pts)


def build_world(rng: np.random.Generator, style: CityStyle, route: str, origin, rot: float,
                pre_len: float, post_len: float, curve_in: float = 0.0, curve_out: float = 0.0,
                force_parking: tuple[str, ...] = (), road_class: int | None = None) -> World:
    """Build a scene's network (``force_parking``: arms that get kerb parking).

    The road class (drawn when ``road_class`` is None) sets the lane count, the centre-line look
    and the speed limit together: the approach arm S gets exactly the class's limit, the other
    arms 90-100 % of it.

    Args:
        route: the ego maneuver, ``left`` / ``right`` / ``straight``.
        pre_len, post_len: lengths of the ego's approach (south) and exit arms.
        curve_in, curve_out: signed curve angles (rad, + = left for the ego's direction
            of travel) on the approach / exit arm; 0 = straight arm.
    """
    if route not in MANEUVER_EXIT:
        raise ValueError(f"route: {route!r} is not one of {sorted(MANEUVER_EXIT)}")
    w = style.lane_width
    if len(style.lanes_per_dir) != len(style.speed_limits):
        raise ValueError(f"{style.location}: lanes_per_dir and speed_limits must align (one per road class)")
    if road_class is None:
        road_class = int(rng.integers(len(style.speed_limits)))
    if not 0 <= road_class < len(style.speed_limits):
        raise ValueError(f"road_class: {road_class} is not in [0, {len(style.speed_limits)})")
    n_lanes = int(style.lanes_per_dir[road_class])
    W = 2 * n_lanes * w
    rc = float(rng.uniform(*style.corner_radius))
    h = W / 2 + rc
    exit_arm = MANEUVER_EXIT[route]
    four = rng.random() < style.p_four_way
    arms_present = {"S", exit_arm}
    others = [a for a in ("E", "N", "W") if a != exit_arm]
    if four:
        arms_present |= set(others)
    else:
        arms_present.add(others[int(rng.integers(len(others)))])
    limit = float(style.speed_limits[road_class])
    arms: dict[str, Arm] = {}
    for name in ("S", "E", "N", "W"):
        if name not in arms_present:
            continue
        hd = DIRS[name]
        start = (h * math.cos(hd), h * math.sin(hd))
        if name == "S":
            length = pre_len
            # ego travels inward: an ego-left curve is a right (negative) curve outward
            ang = -curve_in
        elif name == exit_arm:
            length, ang = post_len, curve_out
        else:
            length, ang = float(rng.uniform(70, 110)), 0.0
        if abs(ang) > 1e-3:
            R = float(rng.uniform(*style.curve_radius))
            a = float(rng.uniform(8.0, 16.0))  # v2: curves start nearer the junction (longer turns)
            arc = R * abs(ang)
            pieces = [("S", a), ("A", R, ang), ("S", max(length - a - arc, 10.0))]
        else:
            pieces = [("S", length)]
        xy, _ = centreline(start, hd, pieces)
        parking = None
        if rng.random() < style.parking_prob or name in force_parking:
            parking = (15.0, min(15.0 + float(rng.uniform(40, 90)), length - 10.0))
        arm_limit = limit if name == "S" else limit * float(rng.uniform(0.9, 1.0))
        arms[name] = Arm(name, Path(xy), pieces, n_lanes, n_lanes, arm_limit, parking)

    def lane_off(k: int) -> float:
        side = 1.0 if style.lht else -1.0
        return side * (k + 0.5) * w

    for arm in arms.values():
        arm.lanes_out = [arm.centre.offset(lane_off(k)) for k in range(n_lanes)]
        arm.lanes_in = [arm.centre.offset(-lane_off(k)).reversed() for k in range(n_lanes)]

    connectors: dict[tuple[str, int, str], Path] = {}
    for a in arms.values():
        for b in arms.values():
            if a.name == b.name:
                continue
            for k in range(n_lanes):
                pin, pout = a.lanes_in[k], b.lanes_out[k]
                connectors[(a.name, k, b.name)] = _connector(pin.xy[-1], pin.yaw[-1], pout.xy[0], pout.yaw[0])

    # ---- polygons (local frame)
    plaza = box(-h, -h, h, h)
    for cx in (-h, h):
        for cy in (-h, h):
            plaza = plaza.difference(Point(cx, cy).buffer(rc, 64))
    for name, hd in DIRS.items():
        if name not in arms:
            d = np.array([math.cos(hd), math.sin(hd)])
            far = 10 * h
            # keep the half plane dot(p, d) <= W / 2
            n = np.array([-d[1], d[0]])
            cut = Polygon([W / 2 * d + far * n, W / 2 * d - far * n, far * d - far * n, far * d + far * n])
            plaza = plaza.difference(cut)
    arm_polys, parking_polys = {}, []
    for arm in arms.values():
        ext = Path(np.concatenate([arm.centre.xy[:1] - 0.5 * np.array([math.cos(DIRS[arm.name]),
                                                                        math.sin(DIRS[arm.name])]), arm.centre.xy]))
        arm_polys[arm.name] = _strip(ext, W / 2, -W / 2)
        if arm.parking is not None:
            for sgn in (1, -1):
                parking_polys.append(_strip(arm.centre, sgn * (W / 2 + 2.3) if sgn > 0 else -W / 2,
                                            W / 2 if sgn > 0 else -(W / 2 + 2.3), *arm.parking))
    drivable = unary_union([plaza, *arm_polys.values(), *parking_polys]).buffer(0.02, join_style=2).buffer(-0.02, join_style=2)
    walk = drivable.buffer(style.walk_width, join_style=2).difference(drivable)
    crossings, stop_lines = [], []
    for arm in arms.values():
        crossings.append(_strip(arm.centre, W / 2, -W / 2, 1.0, 4.0))
        left, right = (0.0, -W / 2) if style.lht else (W / 2, 0.0)
        stop_lines.append(_strip(arm.centre, left, right, 5.0, 5.5))
    # ---- markings
    road_div, lane_div, edges = [], [], []
    for arm in arms.values():
        m = arm.centre.s >= 5.4
        road_div.append(arm.centre.xy[m])
        for k in range(1, n_lanes):
            for sgn in (1, -1):
                lane_div.append(arm.centre.offset(sgn * k * w).xy[m])
        for sgn in (1, -1):
            edges.append(arm.centre.offset(sgn * (W / 2 - 0.25)).xy[arm.centre.s >= 1.0])

    # ---- to global
    origin = np.asarray(origin, float)
    c, s = math.cos(rot), math.sin(rot)

    def G(geom):
        return affinity.affine_transform(geom, [c, -s, s, c, origin[0], origin[1]])

    def Gxy(xy):
        return np.asarray(xy, float) @ np.array([[c, s], [-s, c]]) + origin

    for arm in arms.values():
        arm.centre = arm.centre.transformed(rot, origin)
        arm.lanes_out = [p.transformed(rot, origin) for p in arm.lanes_out]
        arm.lanes_in = [p.transformed(rot, origin) for p in arm.lanes_in]
    connectors = {k: p.transformed(rot, origin) for k, p in connectors.items()}
    world = World(style, route, h, W, arms, G(drivable), G(plaza), {k: G(v) for k, v in arm_polys.items()},
                  G(walk), [G(p) for p in crossings], [G(p) for p in stop_lines], [G(p) for p in parking_polys],
                  [Gxy(x) for x in road_div], [Gxy(x) for x in lane_div], [Gxy(x) for x in edges],
                  connectors, 0, rot, origin, road_class, centre_style(style, road_class))
    return world


def world_ok(world: World) -> bool:
    """Arms must not overlap each other away from the plaza (curved arms can)."""
    names = list(world.arm_polys)
    core = world.plaza.buffer(2.0)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            inter = world.arm_polys[a].intersection(world.arm_polys[b]).difference(core)
            if inter.area > 0.5:
                return False
    return True


# ----------------------------------------------------------------------------- map export


def _polys(geom, min_area: float = 0.5) -> list[Polygon]:
    """The polygons of ``geom`` with area above ``min_area`` m^2 (slivers dropped)."""
    parts = [geom] if isinstance(geom, Polygon) else list(getattr(geom, "geoms", []))
    return [g for g in parts if isinstance(g, Polygon) and g.area > min_area]


def _add_poly(mb: MapBuilder, poly: Polygon) -> str:
    poly = poly.simplify(0.05)
    holes = [np.asarray(r.coords)[:-1] for r in poly.interiors if Polygon(r).area > 0.5]
    return mb.add_polygon(np.asarray(poly.exterior.coords)[:-1], [hl for hl in holes if len(hl) >= 3])


def _lane_arclines(arm: Arm, offset: float, inward: bool, world: World) -> list[dict]:
    """Arclines of one lane of ``arm`` in its travel direction (from the arm's pieces)."""
    hd = DIRS[arm.name]
    pieces = []
    for pc in arm.pieces:
        if pc[0] == "S":
            pieces.append(pc)
        else:
            R, ang = pc[1], pc[2]
            pieces.append(("A", R - offset * (1 if ang > 0 else -1), ang))
    start = (world.h * math.cos(hd) - offset * math.sin(hd), world.h * math.sin(hd) + offset * math.cos(hd))
    xy, arcs = centreline(start, hd, pieces)
    if inward:
        end_h = hd + sum(pc[2] for pc in pieces if pc[0] == "A")
        rev = [pc if pc[0] == "S" else ("A", pc[1], -pc[2]) for pc in pieces[::-1]]
        xy, arcs = centreline(xy[-1], end_h + math.pi, rev)
    ends = [a["start_pose"] for a in arcs[1:]]
    last_h = float(_wrap(math.atan2(*(xy[-1] - xy[-2])[::-1])))
    ends.append([float(xy[-1, 0]), float(xy[-1, 1]), last_h])
    out = []
    for a, e in zip(arcs, ends):
        s = world.to_global([a["start_pose"][:2]])[0]
        g = world.to_global([e[:2]])[0]
        out.append({**a, "start_pose": [float(s[0]), float(s[1]), float(_wrap(a["start_pose"][2] + world.rot))],
                    "end_pose": [float(g[0]), float(g[1]), float(_wrap(e[2] + world.rot))]})
    return out


def add_world_to_map(mb: MapBuilder, world: World) -> None:
    """Append this world's records to a location's :class:`MapBuilder` (every layer the map expansion defines)."""
    da_polys = [_add_poly(mb, p) for p in _polys(world.drivable)]
    da = mb.add_record("drivable_area", polygon_tokens=da_polys)
    mb.add_record("road_segment", polygon_token=_add_poly(mb, _polys(world.plaza)[0]),
                              is_intersection=True, drivable_area_token=da)
    seg_of = {}
    for name, poly in world.arm_polys.items():
        seg_of[name] = mb.add_record("road_segment", polygon_token=_add_poly(mb, _polys(poly)[0]),
                                     is_intersection=False, drivable_area_token=da)
    for p in _polys(world.walkway):
        mb.add_record("walkway", polygon_token=_add_poly(mb, p))
    cross_tokens = []
    for name, p in zip(world.arms, world.crossings):
        cross_tokens.append(mb.add_record("ped_crossing", polygon_token=_add_poly(mb, p),
                                          road_segment_token=seg_of[name]))
    for p, ct in zip(world.stop_lines, cross_tokens):
        mb.add_record("stop_line", polygon_token=_add_poly(mb, p), stop_line_type="PED_CROSSING",
                      ped_crossing_tokens=[ct], traffic_light_tokens=[], road_block_token="")
    for name, arm in world.arms.items():
        line, _ = mb.add_line(arm.centre.xy[arm.centre.s >= 5.4], spacing=1.5)
        mb.add_record("road_divider", line_token=line, road_segment_token=seg_of[name])
    for xy in world.lane_dividers:
        line, nodes = mb.add_line(xy, spacing=1.5)
        mb.add_record("lane_divider", line_token=line,
                      lane_divider_segments=[{"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"}
                                             for n in nodes])
    for p in world.parking_polys:
        mb.add_record("carpark_area", polygon_token=_add_poly(mb, p), orientation=0.0, road_block_token="")
    # lanes
    w = world.style.lane_width
    lane_tok: dict[tuple[str, str, int], str] = {}
    for name, arm in world.arms.items():
        for direction, lanes in (("out", arm.lanes_out), ("in", arm.lanes_in)):
            for k, lp in enumerate(lanes):
                poly = _strip(lp, w / 2, -w / 2)
                left_nodes = mb._nodes(resample_polyline(lp.offset(w / 2).xy, 1.5))
                right_nodes = mb._nodes(resample_polyline(lp.offset(-w / 2).xy, 1.5))
                l_type = "DOUBLE_DASHED_WHITE" if k > 0 or direction == "in" else "SINGLE_SOLID_WHITE"
                e0, _ = mb.add_line([lp.offset(w / 2).xy[0], lp.offset(-w / 2).xy[0]], spacing=None)
                e1, _ = mb.add_line([lp.offset(w / 2).xy[-1], lp.offset(-w / 2).xy[-1]], spacing=None)
                tok = mb.add_record(
                    "lane", polygon_token=_add_poly(mb, poly), lane_type="CAR",
                    from_edge_line_token=e0, to_edge_line_token=e1,
                    left_lane_divider_segments=[{"node_token": n, "segment_type": l_type} for n in left_nodes],
                    right_lane_divider_segments=[{"node_token": n, "segment_type": "NIL"} for n in right_nodes])
                lane_tok[(name, direction, k)] = tok
                off = world.lane_offset(k) * (1 if direction == "out" else -1)
                mb.layers["arcline_path_3"][tok] = _lane_arclines(arm, off, direction == "in", world)
    conn = mb.layers["connectivity"]
    for tok in lane_tok.values():
        conn[tok] = {"incoming": [], "outgoing": []}
    for (a, k, b), path in world.connectors.items():
        poly = _strip(path, w / 2, -w / 2)
        tok = mb.add_record("lane_connector", polygon_token=_add_poly(mb, poly))
        src, dst = lane_tok[(a, "in", k)], lane_tok[(b, "out", k)]
        conn[tok] = {"incoming": [src], "outgoing": [dst]}
        conn[src]["outgoing"].append(tok)
        conn[dst]["incoming"].append(tok)
        x0, y0, h0 = path.pose(0.0)
        turn = float(_wrap(path.yaw[-1] - path.yaw[0]))
        if abs(turn) < 1e-3:
            arc = {"shape": "LSL", "radius": 999.0, "segment_length": [0.0, path.length, 0.0]}
        else:
            R = path.length / abs(turn)
            arc = {"shape": "LSL" if turn > 0 else "RSR", "radius": R, "segment_length": [path.length, 0.0, 0.0]}
        mb.layers["arcline_path_3"][tok] = [{"start_pose": [float(x0), float(y0), float(h0)], "end_pose":
                                             [float(path.xy[-1, 0]), float(path.xy[-1, 1]), float(path.yaw[-1])],
                                             **arc}]
