"""The ST-P3 / VAD raster collision check, reproduced cell by cell (the VAD / ST-P3 evaluation protocol).

Published collision rates depend on this quantisation, so it is kept apart
from the exact geometry in :mod:`coirl.geometry`.  CPU / numpy.

What is reproduced, exactly:

- Agents: each box ``(x, y, length, width, yaw)`` (length along yaw) has its 4
  corners mapped to ``column = 2x + 100``, ``row = 100 - 2y``, each rounded with
  ``numpy.round`` (half to even) and cast to int32; the quadrilateral is filled
  into a 200 x 200 grid with the fill rule of ``cv2.fillPoly`` as of
  opencv-python 4.7.0.72, the version pinned by VAD, LAW and CoIRL-AD
  (:func:`fill_polygons`, points as (column, row), one polygon per agent box,
  so overlapping boxes OR, no even-odd holes).  The fill rule is implemented
  here in numpy rather than taken from the installed OpenCV because it is not
  stable across OpenCV releases: opencv-python 4.8.0 to 4.10.0 fill extra edge
  cells (on 20 000 random agent boxes, 5 154 boxes get 8 156 extra cells, up
  to 11 per box), 4.6, 4.7, 4.11, 4.12 and 4.13 agree with each other.  So a
  published collision rate would move with the OpenCV its author had; this
  module gives the VAD-era cells whatever OpenCV is installed.
- Ego footprint: the polygon with (forward, lateral) corners
  ``(+-length/2 + offset, +-width/2)`` (offset 0.5 m), each coordinate mapped
  by ``(c + 49.75) / 0.5``; its cells are those of scikit-image's
  ``draw.polygon(rows=forward, cols=lateral)`` (scikit-image >= 0.16): every
  integer grid point ``(r, c)`` with ``int(max(0, min)) <= r <= ceil(max)``
  (same for c) whose position relative to the polygon, by O'Rourke's
  crossing test ("Computational Geometry in C", ch. 7, as in
  ``skimage/_shared/geometry.pxd``), is inside, on an edge or on a vertex
  (vertex tolerance 1e-12).  :func:`skimage_polygon` is that function.
- For a waypoint ``(x lateral, y forward)``: ``row = int(200 - (2y + rr))``,
  ``col = int(2x + cc)`` (truncation toward zero, like numpy's
  ``astype(int32)``), both clipped into [0, 199]; the step collides if any of
  these cells is occupied at that step.

Self-consistency note (numbers): with the default footprint the cells are
``rr = 97..104``, ``cc = 98..101`` (8 x 4 = 32 cells), so the ego at the origin
covers rows 96..103 and columns 98..101, i.e. y in [-2.0, 2.0) and x in
[-1.0, 1.0) in the schema's cell convention.  Laterally that matches the box
(+-0.925 m); longitudinally the raster box is centred on the waypoint, not
0.5 m ahead of it (the true box spans y in [-1.542, 2.542]): the mapping
``200 - rr`` cancels the forward offset.  This is the protocol's behaviour and
is reproduced faithfully.
"""

from __future__ import annotations

import math

import numpy as np

from coirl.datamodules.schema import BEV_SIZE
from coirl.geometry import EGO_FORWARD_OFFSET, EGO_LENGTH, EGO_WIDTH

_FOOTPRINT_BX: float = 49.75  # -bx of the ST-P3 grid (cell centre of the first cell, negated)
_FOOTPRINT_DX: float = 0.5


def _orourke_position(xp: np.ndarray, yp: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Point position relative to a polygon: 0 outside, 1 inside, 2 vertex, 3 edge.

    Vectorised over points; ``xp, yp`` ``[V]`` polygon vertices, ``x, y`` ``[P]``.
    """
    eps = 1e-12
    x0 = xp[None, :] - x[:, None]  # [P, V] vertex i relative to the point
    y0 = yp[None, :] - y[:, None]
    x1 = np.roll(x0, 1, axis=1)  # vertex i - 1
    y1 = np.roll(y0, 1, axis=1)
    vertex = ((np.abs(x0) < eps) & (np.abs(y0) < eps)).any(axis=1)
    denom = np.where(y1 - y0 == 0, 1.0, y1 - y0)
    cross = (x0 * y1 - x1 * y0) / denom
    r_cross = (((y0 > 0) != (y1 > 0)) & (cross > 0)).sum(axis=1)
    l_cross = (((y0 < 0) != (y1 < 0)) & (cross < 0)).sum(axis=1)
    out = np.where(r_cross % 2 == 1, 1, 0)
    out = np.where((r_cross % 2) != (l_cross % 2), 3, out)
    return np.where(vertex, 2, out).astype(np.uint8)


#: Fixed-point precision of OpenCV's polygon filler (``XY_SHIFT`` in ``imgproc/src/drawing.cpp``).
_XY_SHIFT: int = 16
_XY_ONE: int = 1 << _XY_SHIFT
_NO_EDGE: int = 1 << 62  # sorts after every real edge abscissa, far from int64 overflow


def _trunc_div(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """C integer division (rounds toward zero) of int64 arrays; lanes with ``b == 0`` give 0."""
    safe = np.where(b == 0, 1, b)
    q = np.abs(a) // np.abs(safe)
    return np.where(b == 0, 0, np.where((a < 0) != (safe < 0), -q, q))


def _outcode(x: np.ndarray, y: np.ndarray, right: int, bottom: int) -> np.ndarray:
    """Cohen-Sutherland code of OpenCV's ``clipLine``: 1 left, 2 right, 4 above, 8 below."""
    return (x < 0) * 1 + (x > right) * 2 + (y < 0) * 4 + (y > bottom) * 8


def _clip_segments(x1: np.ndarray, y1: np.ndarray, x2: np.ndarray, y2: np.ndarray, height: int, width: int):
    """OpenCV's integer ``clipLine`` on ``[S]`` int64 segments (the same divisions, in the same order).

    Returns:
        ``(x1, y1, x2, y2, inside)``: the clipped end points and ``bool [S]``,
        False where the segment misses the image (nothing is drawn).
    """
    right, bottom = width - 1, height - 1
    c1, c2 = _outcode(x1, y1, right, bottom), _outcode(x2, y2, right, bottom)
    todo = ((c1 & c2) == 0) & ((c1 | c2) != 0)
    m = todo & ((c1 & 12) != 0)
    a = np.where(c1 < 8, 0, bottom)
    x1 = np.where(m, x1 + _trunc_div((a - y1) * (x2 - x1), y2 - y1), x1)
    y1 = np.where(m, a, y1)
    c1 = np.where(m, (x1 < 0) * 1 + (x1 > right) * 2, c1)
    m = todo & ((c2 & 12) != 0)
    a = np.where(c2 < 8, 0, bottom)
    x2 = np.where(m, x2 + _trunc_div((a - y2) * (x2 - x1), y2 - y1), x2)
    y2 = np.where(m, a, y2)
    c2 = np.where(m, (x2 < 0) * 1 + (x2 > right) * 2, c2)
    todo = todo & ((c1 & c2) == 0) & ((c1 | c2) != 0)
    m = todo & (c1 != 0)
    a = np.where(c1 == 1, 0, right)
    y1 = np.where(m, y1 + _trunc_div((a - x1) * (y2 - y1), x2 - x1), y1)
    x1 = np.where(m, a, x1)
    c1 = np.where(m, 0, c1)
    m = todo & (c2 != 0)
    a = np.where(c2 == 1, 0, right)
    y2 = np.where(m, y2 + _trunc_div((a - x2) * (y2 - y1), x2 - x1), y2)
    x2 = np.where(m, a, x2)
    c2 = np.where(m, 0, c2)
    return x1, y1, x2, y2, (c1 | c2) == 0


def _segment_cells(x1: np.ndarray, y1: np.ndarray, x2: np.ndarray, y2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells of OpenCV's 8-connected Bresenham line (``LineIterator``, left to right) of ``[S]`` segments.

    Along the major axis the k-th cell (k = 0..d_major) is offset by
    ``ceil((2 d_minor k - d_major) / (2 d_major))`` on the minor axis: the closed
    form of the iterator's error term ``d_major - 2 d_minor``, which steps the
    minor axis when it is negative.

    Returns:
        ``(segment, x, y)`` int64 ``[C]``: every drawn cell and its segment.
    """
    swap = x2 < x1
    xa, ya = np.where(swap, x2, x1), np.where(swap, y2, y1)
    dx, dy = np.abs(x2 - x1), np.where(swap, y1 - y2, y2 - y1)
    sy, ady = np.where(dy < 0, -1, 1), np.abs(dy)
    vert = ady > dx
    d_major, d_minor = np.where(vert, ady, dx), np.where(vert, dx, ady)
    k = np.arange(int(d_major.max(initial=0)) + 1)[None, :]
    keep = k <= d_major[:, None]
    minor = -((d_major[:, None] - 2 * d_minor[:, None] * k) // np.maximum(2 * d_major[:, None], 1))
    x = np.where(vert[:, None], xa[:, None] + minor, xa[:, None] + k)
    y = np.where(vert[:, None], ya[:, None] + sy[:, None] * k, ya[:, None] + sy[:, None] * minor)
    seg = np.broadcast_to(np.arange(len(x1))[:, None], keep.shape)
    return seg[keep], x[keep], y[keep]


def _outline_cells(xs: np.ndarray, ys: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells of the polygon outlines ``[K, V]`` (edge ``v[i-1] -> v[i]``, clipped to the image), as ``(polygon, row, col)``."""
    k, v = xs.shape
    x1, y1 = np.roll(xs, 1, axis=1).reshape(-1), np.roll(ys, 1, axis=1).reshape(-1)
    x1, y1, x2, y2, inside = _clip_segments(x1, y1, xs.reshape(-1), ys.reshape(-1), height, width)
    seg, x, y = _segment_cells(x1[inside], y1[inside], x2[inside], y2[inside])
    poly = np.nonzero(inside)[0][seg] // v
    return poly, y, x


def _interior_spans(xs: np.ndarray, ys: np.ndarray, height: int, width: int):
    """Scan-line spans of OpenCV's ``FillEdgeCollection`` for polygons ``[K, V]`` (integer vertices).

    Each non-horizontal edge covers rows ``y0 <= row < y1`` with the abscissa
    ``x0 * 2^16 + (row - y0) * trunc((x1 - x0) * 2^16 / (y1 - y0))`` (16-bit
    fixed point); on each row the active abscissae, sorted, pair up and each
    pair ``(a, b)`` fills columns ``ceil(a) .. floor(b)``.  Polygons with fewer
    than two such edges, or whose edges all lie off the image, get no span.

    Returns:
        ``(polygon, row, first_col, last_col)`` int64 ``[S]``, columns clipped to the image.
    """
    x0, y0 = np.roll(xs, 1, axis=1), np.roll(ys, 1, axis=1)
    edge = y0 != ys
    top, bottom = np.minimum(y0, ys), np.maximum(y0, ys)
    x_top = np.where(y0 < ys, x0, xs) << _XY_SHIFT
    slope = _trunc_div((xs - x0) << _XY_SHIFT, ys - y0)
    x_end = x_top + (bottom - top) * slope
    y_min = np.where(edge, top, _NO_EDGE).min(axis=1)
    y_max = np.where(edge, bottom, -_NO_EDGE).max(axis=1)
    x_min = np.where(edge, np.minimum(x_top, x_end), _NO_EDGE).min(axis=1)
    x_max = np.where(edge, np.maximum(x_top, x_end), -1).max(axis=1)
    drawn = (edge.sum(axis=1) >= 2) & (y_max >= 0) & (y_min < height) & (x_max >= 0) & (x_min < (width << _XY_SHIFT))
    row0, row1 = np.maximum(y_min, 0), np.minimum(y_max, height)
    n_rows = int(np.where(drawn, row1 - row0, 0).max(initial=0))
    rows = row0[:, None] + np.arange(n_rows)[None, :]  # [K, R]
    row_ok = drawn[:, None] & (rows < row1[:, None])
    r = rows[..., None]
    active = edge[:, None, :] & (r >= top[:, None, :]) & (r < bottom[:, None, :])  # [K, R, V]
    xfix = np.where(active, x_top[:, None, :] + (r - top[:, None, :]) * slope[:, None, :], _NO_EDGE)
    xfix.sort(axis=-1)
    n_active = active.sum(axis=-1)
    out = []
    for j in range(xs.shape[1] // 2):
        first = (xfix[..., 2 * j] + _XY_ONE - 1) >> _XY_SHIFT
        last = xfix[..., 2 * j + 1] >> _XY_SHIFT
        ok = row_ok & (n_active >= 2 * j + 2) & (first < width) & (last >= 0)
        first, last = np.maximum(first, 0), np.minimum(last, width - 1)
        ok &= first <= last
        poly = np.broadcast_to(np.arange(len(xs))[:, None], ok.shape)
        out.append((poly[ok], rows[ok], first[ok], last[ok]))
    return tuple(np.concatenate(parts) for parts in zip(*out))


def fill_polygons(polygons: np.ndarray, target: np.ndarray, n_rasters: int, size: tuple[int, int] = (BEV_SIZE, BEV_SIZE)) -> np.ndarray:
    """``cv2.fillPoly(raster, [polygon], 1)`` of opencv-python 4.7.0.72 (8-connected, no sub-pixel shift), in numpy.

    The cells are those OpenCV 4.7's ``fillPoly`` sets: every cell of each
    edge's 8-connected line (clipped to the raster by OpenCV's integer
    ``clipLine``) plus the scan-line interior of :func:`_interior_spans`.
    Checked cell for cell against opencv-python 4.7.0.72 on 20 000 random
    agent boxes and on boxes crossing the raster border (see the tests).

    Args:
        polygons: ``[K, V, 2]`` integer vertices as (column, row).
        target: ``[K]`` index of the raster each polygon is drawn into.
        n_rasters: number of rasters.
        size: raster ``(rows, columns)``.

    Returns:
        ``uint8 [n_rasters, rows, columns]``: 1 on every cell of any polygon drawn into that raster.
    """
    height, width = size
    polygons = np.asarray(polygons, dtype=np.int64)
    target = np.asarray(target, dtype=np.int64)
    if polygons.ndim != 3 or polygons.shape[-1] != 2 or polygons.shape[0] != target.shape[0]:
        raise ValueError(f"fill_polygons: polygons must be [K, V, 2] with K = len(target), got {polygons.shape} and {target.shape}")
    occ = np.zeros((n_rasters, height, width), np.uint8)
    if len(polygons) == 0:
        return occ
    xs, ys = polygons[..., 0], polygons[..., 1]
    poly, row, first, last = _interior_spans(xs, ys, height, width)
    occ.reshape(-1)[_span_cells((target[poly] * height + row) * width + first, last - first + 1)] = 1
    poly, row, col = _outline_cells(xs, ys, height, width)
    occ[target[poly], row, col] = 1
    return occ


def _span_cells(start: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Flat indices ``start[i] .. start[i] + length[i] - 1`` of every span, concatenated."""
    offset = np.arange(int(length.sum())) - np.repeat(np.cumsum(length) - length, length)
    return np.repeat(start, length) + offset


def skimage_polygon(r: np.ndarray, c: np.ndarray, shape: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Re-implementation of ``skimage.draw.polygon(r, c, shape)`` (see module docstring).

    Returns:
        ``(rr, cc)`` int arrays of the cells, row-major order like scikit-image.
    """
    r = np.atleast_1d(np.asarray(r, dtype=np.float64))
    c = np.atleast_1d(np.asarray(c, dtype=np.float64))
    minr, maxr = int(max(0, r.min())), int(math.ceil(r.max()))
    minc, maxc = int(max(0, c.min())), int(math.ceil(c.max()))
    if shape is not None:
        maxr, maxc = min(shape[0] - 1, maxr), min(shape[1] - 1, maxc)
    rows, cols = np.meshgrid(np.arange(minr, maxr + 1), np.arange(minc, maxc + 1), indexing="ij")
    rows, cols = rows.reshape(-1), cols.reshape(-1)
    keep = _orourke_position(c, r, cols.astype(np.float64), rows.astype(np.float64)) > 0
    return rows[keep].astype(np.intp), cols[keep].astype(np.intp)


def ego_footprint_cells(length: float = EGO_LENGTH, width: float = EGO_WIDTH,
                        forward_offset: float = EGO_FORWARD_OFFSET) -> tuple[np.ndarray, np.ndarray]:
    """The ST-P3 ego footprint cells ``(rr, cc)`` at the origin (rows from forward, columns from lateral)."""
    fwd = np.array([-length / 2 + forward_offset, length / 2 + forward_offset, length / 2 + forward_offset, -length / 2 + forward_offset])
    lat = np.array([width / 2, width / 2, -width / 2, -width / 2])
    return skimage_polygon((fwd + _FOOTPRINT_BX) / _FOOTPRINT_DX, (lat + _FOOTPRINT_BX) / _FOOTPRINT_DX)


def agent_corner_pixels(boxes: np.ndarray) -> np.ndarray:
    """Raster corners of agent boxes: ``[..., 5]`` -> int32 ``[..., 4, 2]`` as (column, row)."""
    boxes = np.asarray(boxes, dtype=np.float64)
    c, s = np.cos(boxes[..., 4]), np.sin(boxes[..., 4])
    hl, hw = boxes[..., 2:3] / 2, boxes[..., 3:4] / 2
    sl = np.array([1.0, -1.0, -1.0, 1.0])
    sw = np.array([1.0, 1.0, -1.0, -1.0])
    x = boxes[..., 0:1] + hl * sl * c[..., None] - hw * sw * s[..., None]
    y = boxes[..., 1:2] + hl * sl * s[..., None] + hw * sw * c[..., None]
    col = np.round(2.0 * x + 100.0)
    row = np.round(100.0 - 2.0 * y)
    return np.stack([col, row], axis=-1).astype(np.int32)


def rasterize_agents(boxes: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Per-step occupancy of agent future boxes.

    Args:
        boxes: ``[B, A, n, 5]`` future boxes (lidar frame of T).
        active: ``bool [B, A, n]``: which boxes to draw.

    Returns:
        ``uint8 [B, n, 200, 200]`` occupancy (1 = occupied).
    """
    b, a, n, _ = boxes.shape
    if a == 0:
        return np.zeros((b, n, BEV_SIZE, BEV_SIZE), dtype=np.uint8)
    pix = agent_corner_pixels(boxes)  # [B, A, n, 4, 2]
    bi, ai, ti = np.nonzero(active)
    occ = fill_polygons(pix[bi, ai, ti], bi * n + ti, b * n)
    return occ.reshape(b, n, BEV_SIZE, BEV_SIZE)


def raster_collisions(positions: np.ndarray, occupancy: np.ndarray, footprint: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Whether the ego footprint at each waypoint hits an occupied cell.

    Args:
        positions: ``[B, n, 2]`` (or ``[B, M, n, 2]``: M trajectories per sample) cumulative
            waypoints (x lateral, y forward).
        occupancy: ``uint8 [B, n, 200, 200]`` from :func:`rasterize_agents`.
        footprint: ``(rr, cc)`` from :func:`ego_footprint_cells`.

    Returns:
        ``bool [B, n]`` (or ``[B, M, n]``).
    """
    rr, cc = footprint
    pos = np.asarray(positions, dtype=np.float64)
    b, n = pos.shape[0], pos.shape[-2]
    flat = pos.reshape(b, -1, n, 2)  # [B, M, n, 2]
    rows = (BEV_SIZE - (2.0 * flat[..., 1:2] + rr)).astype(np.int32).clip(0, BEV_SIZE - 1)  # [B, M, n, K]
    cols = (2.0 * flat[..., 0:1] + cc).astype(np.int32).clip(0, BEV_SIZE - 1)
    bi = np.arange(b)[:, None, None, None]
    ti = np.arange(n)[None, None, :, None]
    return occupancy[bi, ti, rows, cols].any(axis=-1).reshape(pos.shape[:-1])
