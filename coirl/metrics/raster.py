"""The ST-P3 / VAD raster collision check, reproduced cell by cell (REFERENCE section 3).

Published collision rates depend on this quantisation, so it is kept apart
from the exact geometry in :mod:`coirl.rewards.geometry`.  CPU / numpy.

What is reproduced, exactly:

- Agents: each box ``(x, y, length, width, yaw)`` (length along yaw) has its 4
  corners mapped to ``column = 2x + 100``, ``row = 100 - 2y``, each rounded with
  ``numpy.round`` (half to even) and cast to int32; the quadrilateral is filled
  into a 200 x 200 ``uint8`` grid with ``cv2.fillPoly`` (points as (column,
  row)), one call per agent box (so overlapping boxes OR, no even-odd holes).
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

import cv2
import numpy as np

from coirl.datamodules.schema import BEV_SIZE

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


def ego_footprint_cells(length: float = 4.084, width: float = 1.85, forward_offset: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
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
    occ = np.zeros((b, n, BEV_SIZE, BEV_SIZE), dtype=np.uint8)
    if a == 0:
        return occ
    pix = agent_corner_pixels(boxes)  # [B, A, n, 4, 2]
    for bi, ai, ti in zip(*np.nonzero(active)):
        cv2.fillPoly(occ[bi, ti], [pix[bi, ai, ti]], 1)
    return occ


def raster_collisions(positions: np.ndarray, occupancy: np.ndarray, footprint: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Whether the ego footprint at each waypoint hits an occupied cell.

    Args:
        positions: ``[B, n, 2]`` cumulative waypoints (x lateral, y forward).
        occupancy: ``uint8 [B, n, 200, 200]`` from :func:`rasterize_agents`.
        footprint: ``(rr, cc)`` from :func:`ego_footprint_cells`.

    Returns:
        ``bool [B, n]``.
    """
    rr, cc = footprint
    pos = np.asarray(positions, dtype=np.float64)
    rows = (BEV_SIZE - (2.0 * pos[..., 1:2] + rr)).astype(np.int32).clip(0, BEV_SIZE - 1)  # [B, n, K]
    cols = (2.0 * pos[..., 0:1] + cc).astype(np.int32).clip(0, BEV_SIZE - 1)
    b, n = pos.shape[:2]
    bi = np.arange(b)[:, None, None]
    ti = np.arange(n)[None, :, None]
    return occupancy[bi, ti, rows, cols].any(axis=-1)
