"""Kinematic bicycle model and the tracker that drives it along a plan.

State (rear axle, the nuScenes ego-frame origin): ``[x, y, yaw, v, steer]``. Per 0.1 s control
step the tracker picks an acceleration and a front-wheel angle; the model integrates

    x' = v cos(yaw),  y' = v sin(yaw),  yaw' = v tan(steer) / wheelbase,  v' = a

with :data:`INTEGRATION_SUBSTEPS` Euler steps, after the limits of :class:`Limits`
(acceleration in ``[-max_decel, max_accel]``, ``|steer| <= max_steer``, ``|steer'| <=
max_steer_rate``, ``0 <= v <= max_speed``: no reversing).

Tracking (:func:`track`): the plan's lidar positions at 0, 0.5, ..., 3 s become rear-axle
positions (each moved back by the lidar's 0.94 m along the plan's heading there), a polyline
with the arc length ``S(t)`` reached at each node's time (linear in between), continued past
its end by :func:`extend_reference` (the last step's speed and turn).

- longitudinal: the constant acceleration that reaches ``S(t + T)`` in ``T = horizon_lon``
  from the current arc length ``s`` (the ego's projection on the polyline, continued backwards
  before its start) and speed ``v``: ``a = 2 (S(t + T) - s - v T) / T^2`` (exact feed-forward of
  a constant-acceleration plan; damping ratio 0.71 on position errors). Speed and acceleration
  are taken along the polyline (times ``cos`` of the heading error), so a plan that points
  backwards brakes the ego to a stop: it never reverses;
- lateral: pure pursuit of the point ``L_d = max(lookahead_min, lookahead_time * v)`` ahead on
  the polyline, curvature ``2 y_g / (x_g^2 + y_g^2)`` in the
  ego frame, ``steer = atan(wheelbase * curvature)``; a plan shorter than 0.3 m holds the wheel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from coirl.datamodules.synth.rig import LIDAR_TRANSLATION
from coirl.datamodules.synth.traffic import B_MAX, DT  # DT: the control step is the world's simulation step

INTEGRATION_SUBSTEPS = 10
PLAN_DT = 0.5  # s between plan points
EXTEND_NODES = 4  # plan nodes added past its end (2 s), see extend_reference
MIN_CHORD = 0.2  # m: plan chords shorter than this (near standstill) keep the previous heading
BACK_EXTENSION = 50.0  # m of polyline before the plan's start (an ego past it projects to s < 0)
STATE = ("x", "y", "yaw", "v", "steer")


@dataclass(frozen=True)
class Limits:
    """The ego's actuation limits (SI units, front-wheel angle in rad)."""

    wheelbase: float = 2.588  # m, nuScenes' Renault Zoe
    max_steer: float = 0.6  # rad (34 deg)
    max_steer_rate: float = 0.8  # rad/s
    max_accel: float = 3.0  # m/s^2
    max_decel: float = B_MAX  # m/s^2, the world's hardest braking
    max_speed: float = 25.0  # m/s


@dataclass(frozen=True)
class Gains:
    """Tracker settings."""

    horizon_lon: float = 0.8  # s
    lookahead_min: float = 3.0  # m
    lookahead_time: float = 0.8  # s
    min_plan_length: float = 0.3  # m: shorter plans hold the steering wheel


def bicycle_step(state: np.ndarray, accel: float, steer_cmd: float, limits: Limits = Limits(),
                 dt: float = DT) -> tuple[np.ndarray, float]:
    """One control step: ``state [5]`` -> (next state ``[5]``, acceleration actually applied)."""
    x, y, yaw, v, steer = (float(a) for a in state)
    a = min(max(accel, -limits.max_decel), limits.max_accel)
    d = min(max(steer_cmd - steer, -limits.max_steer_rate * dt), limits.max_steer_rate * dt)
    steer = min(max(steer + d, -limits.max_steer), limits.max_steer)
    h = dt / INTEGRATION_SUBSTEPS
    v0 = v
    k = math.tan(steer) / limits.wheelbase
    for _ in range(INTEGRATION_SUBSTEPS):
        v_new = min(max(v + a * h, 0.0), limits.max_speed)
        vm = 0.5 * (v + v_new)
        x += vm * math.cos(yaw + 0.5 * vm * k * h) * h
        y += vm * math.sin(yaw + 0.5 * vm * k * h) * h
        yaw += vm * k * h
        v = v_new
    return np.array([x, y, math.remainder(yaw, 2 * math.pi), v, steer]), (v - v0) / dt


def rear_reference(lidar_pts: np.ndarray, yaw0: float) -> np.ndarray:
    """Plan lidar positions ``[K + 1, 2]`` (row 0 the lidar now) -> rear-axle positions ``[K + 1, 2]``."""
    p = np.asarray(lidar_pts, float)
    n = len(p)
    head = np.empty(n)
    head[0] = yaw0
    for k in range(1, n):
        if k < n - 1:  # central chord: the tangent's direction on a circle
            d = p[k + 1] - p[k - 1]
            h = math.atan2(d[1], d[0]) if np.hypot(*d) > MIN_CHORD else head[k - 1]
        else:  # last node: last chord plus half its turn
            d, d0 = p[k] - p[k - 1], p[k - 1] - p[max(k - 2, 0)]
            if np.hypot(*d) <= MIN_CHORD / 2:
                h = head[k - 1]
            else:
                h = math.atan2(d[1], d[0])
                if np.hypot(*d0) > MIN_CHORD / 2 and k >= 2:
                    h += 0.5 * math.remainder(h - math.atan2(d0[1], d0[0]), 2 * math.pi)
        if math.cos(h - head[k - 1]) < 0.0:  # the plan runs backwards: the car keeps its orientation
            h += math.pi
        head[k] = h
    off = LIDAR_TRANSLATION[0]
    return p - off * np.stack([np.cos(head), np.sin(head)], axis=1)


def extend_reference(ref: np.ndarray, n: int) -> np.ndarray:
    """``ref [K + 1, 2]`` continued by ``n`` nodes at its last step's length and turn (an arc at the
    last speed and heading change; a stop stays a stop) -> ``[K + 1 + n, 2]``."""
    if len(ref) < 3 or n <= 0:
        return ref
    d1, d0 = ref[-1] - ref[-2], ref[-2] - ref[-3]
    L = float(np.hypot(*d1))
    if L < 1e-6:
        return np.concatenate([ref, np.repeat(ref[-1:], n, axis=0)])
    h = math.atan2(d1[1], d1[0])
    dh = math.remainder(h - math.atan2(d0[1], d0[0]), 2 * math.pi) if np.hypot(*d0) > 1e-6 else 0.0
    out = [ref]
    p = ref[-1].copy()
    for _ in range(n):
        h += dh
        p = p + L * np.array([math.cos(h), math.sin(h)])
        out.append(p[None])
    return np.concatenate(out)


def _polyline(ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(points ``[J, 2]``, cumulative arc length ``[J]``) with repeated points dropped."""
    keep = [0]
    for k in range(1, len(ref)):
        if np.hypot(*(ref[k] - ref[keep[-1]])) > 1e-6:
            keep.append(k)
    pts = ref[keep]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]) if len(pts) > 1 else np.zeros(1)
    return pts, s


def _project(pts: np.ndarray, s: np.ndarray, xy: np.ndarray) -> tuple[float, float]:
    """(arc length, direction) of the point of the polyline nearest ``xy``."""
    a, b = pts[:-1], pts[1:]
    ab = b - a
    L2 = np.maximum((ab ** 2).sum(1), 1e-12)
    u = np.clip(((xy - a) * ab).sum(1) / L2, 0.0, 1.0)
    d2 = ((a + u[:, None] * ab - xy) ** 2).sum(1)
    j = int(np.argmin(d2))
    return float(s[j] + u[j] * math.sqrt(L2[j])), math.atan2(ab[j, 1], ab[j, 0])


def _point_at(pts: np.ndarray, s: np.ndarray, q: float) -> np.ndarray:
    """The polyline's point at arc length ``q`` (straight on past its end)."""
    if q >= s[-1]:
        d = pts[-1] - pts[-2]
        return pts[-1] + d / max(np.hypot(*d), 1e-9) * (q - s[-1])
    return np.array([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])])


def track(state: np.ndarray, lidar_pts: np.ndarray, steps: int = 5, limits: Limits = Limits(),
          gains: Gains = Gains()) -> tuple[np.ndarray, np.ndarray]:
    """Follow a plan for ``steps`` control steps of :data:`DT`.

    Args:
        state: ``[5]`` rear-axle state at the plan's time 0.
        lidar_pts: the plan's global lidar positions ``[K + 1, 2]`` at 0, 0.5, ..., 0.5 K s.

    Returns:
        (states ``[steps, 5]`` after each step, accelerations ``[steps]`` applied).
    """
    ref = rear_reference(lidar_pts, float(state[2]))
    ref[0] = state[:2]
    ref = extend_reference(ref, EXTEND_NODES)
    t_nodes = np.arange(len(ref)) * PLAN_DT
    node_s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ref, axis=0).T))])
    pts, s_pts = _polyline(ref)
    moving_plan = s_pts[-1] >= gains.min_plan_length
    if moving_plan:  # continued backwards from its start, so an ego beyond the start has s < 0
        u0 = (pts[1] - pts[0]) / (s_pts[1] - s_pts[0])
        pts = np.concatenate([pts[:1] - BACK_EXTENSION * u0, pts])
        s_pts = np.concatenate([[-BACK_EXTENSION], s_pts])
    out, acc = np.empty((steps, 5)), np.empty(steps)
    st = np.asarray(state, float).copy()
    T = gains.horizon_lon
    for i in range(steps):
        t = i * DT
        x, y, yaw, v, steer = st
        if moving_plan:
            s_now, direction = _project(pts, s_pts, st[:2])
            along = math.cos(yaw - direction)  # 1 driving along the plan, -1 against it
        else:  # a stop plan: the distance run past its point along the heading at its start
            s_now = math.cos(state[2]) * (x - state[0]) + math.sin(state[2]) * (y - state[1])
            along = 1.0
        s_goal = float(np.interp(t + T, t_nodes, node_s))
        a_cmd = along * 2.0 * (s_goal - s_now - along * v * T) / (T * T)
        steer_cmd = steer
        if moving_plan:
            ld = max(gains.lookahead_min, gains.lookahead_time * v)
            g = _point_at(pts, s_pts, s_now + ld) - st[:2]
            gx = math.cos(yaw) * g[0] + math.sin(yaw) * g[1]
            gy = -math.sin(yaw) * g[0] + math.cos(yaw) * g[1]
            kappa = 2.0 * gy / max(gx * gx + gy * gy, 1e-6) if gx > 0.1 else 0.0
            steer_cmd = math.atan(limits.wheelbase * kappa)
        st, acc[i] = bicycle_step(st, a_cmd, steer_cmd, limits)
        out[i] = st
    return out, acc
