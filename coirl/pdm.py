"""The PDM score's one definition: thresholds, comfort bounds and formula.

Both the closed-loop metrics of ``coirl sim`` (:mod:`coirl.sim.metrics`, 10 Hz over a whole
scene) and the training reward of kind ``pdm`` (:mod:`coirl.rewards.pdm`, 0.5 s steps over the
3 s planning horizon) import these, so the two scores cannot drift apart:

==============  ========================================================================
nc              no at-fault collision: 1; at-fault with static objects only: 0.5; else 0
                (at fault: the ego moves, at least :data:`STOPPED_SPEED`, and the agent's
                centre is not behind the ego box's rear edge)
dac             drivable-area compliance: 1 iff the ego box stays on the drivable area
ep              ego progress / the expert's (clipped to [0, 1]; 1 when the expert moves less
                than :data:`MIN_EXPERT_PROGRESS`)
ttc             1 iff no step has a time-to-collision below :data:`TTC_HORIZON` (constant
                speed and heading projection every :data:`TTC_STEP`)
comfort         1 iff the accelerations, jerks and yaw rates stay in :data:`COMFORT`
                (Savitzky-Golay derivatives, :func:`savgol_derivative`)
pdms            ``nc * dac * (5 ep + 5 ttc + 2 comfort) / 12`` (NAVSIM's PDM score form)
==============  ========================================================================
"""

from __future__ import annotations

import math

import numpy as np

STOPPED_SPEED = 0.05  # m/s: an ego slower than this is not at fault for a collision, and has no TTC
MIN_EXPERT_PROGRESS = 5.0  # m (NAVSIM's threshold)
TTC_HORIZON = 1.0  # s
TTC_STEP = 0.1  # s
# nuPlan's ego_is_comfortable bounds (also NAVSIM's), SI units
COMFORT = {
    "min_lon_accel": -4.05, "max_lon_accel": 2.40, "max_abs_lat_accel": 4.89, "max_abs_yaw_rate": 0.95,
    "max_abs_yaw_accel": 1.93, "max_abs_lon_jerk": 4.13, "max_abs_mag_jerk": 8.37,
}
COMFORT_WINDOW = 7  # samples of the Savitzky-Golay derivative filter (0.7 s at 10 Hz, 3 s at 2 Hz)
COMFORT_ORDER = 3  # its polynomial degree
WEIGHTS = {"ep": 5.0, "ttc": 5.0, "comfort": 2.0}  # NAVSIM's weighted average
MULTIPLIERS = ("nc", "dac")
STATIC_NC = 0.5  # nc of at-fault collisions with static objects (barriers, cones) only


def ttc_offsets() -> np.ndarray:
    """``[k]`` look-ahead times (s) of the TTC check: ``TTC_STEP, 2 TTC_STEP, ..., TTC_HORIZON``."""
    return np.arange(1, int(round(TTC_HORIZON / TTC_STEP)) + 1) * TTC_STEP


def savgol_derivative(x: np.ndarray, deriv: int, dt: float, window: int = COMFORT_WINDOW,
                      order: int = COMFORT_ORDER) -> np.ndarray:
    """``deriv``-th time derivative ``[T]`` of samples ``x [T]`` spaced ``dt`` s by Savitzky-Golay: a
    degree-``order`` least-squares polynomial over each ``window``-sample window (the first / last
    window's polynomial at the ends, as ``scipy.signal.savgol_filter(mode="interp")``). Linear in
    ``x`` (the reward applies it as a matrix, :func:`savgol_matrix`)."""
    n = len(x)
    w = min(window, n if n % 2 else n - 1)
    if w <= order:
        return np.gradient(x, dt) if deriv == 1 else np.gradient(np.gradient(x, dt), dt)
    h = w // 2
    z = np.arange(-h, h + 1, dtype=float)
    coef = np.lib.stride_tricks.sliding_window_view(np.asarray(x, float), w) @ np.linalg.pinv(
        np.vander(z, order + 1, increasing=True)).T  # [n - 2h, order + 1]: polynomial per centre
    c = np.clip(np.arange(n), h, n - 1 - h)
    off = (np.arange(n) - c).astype(float)
    k = np.arange(order + 1)
    fall = np.where(k >= deriv, np.array([math.perm(int(i), deriv) for i in k], float), 0.0)
    powers = off[:, None] ** np.maximum(k - deriv, 0)
    return (coef[c - h] * fall * powers).sum(1) / dt ** deriv


def savgol_matrix(n: int, deriv: int, dt: float) -> np.ndarray:
    """``[n, n]`` matrix ``D`` with ``D @ x == savgol_derivative(x, deriv, dt)`` for any ``x [n]``."""
    return np.stack([savgol_derivative(e, deriv, dt) for e in np.eye(n)], axis=1)


def comfort_extremes(v: np.ndarray, yaw: np.ndarray, dt: float) -> dict[str, float]:
    """The extreme value of every :data:`COMFORT` quantity over speed ``v [T]`` (m/s) and unwrapped
    heading ``yaw [T]`` (rad) sampled every ``dt`` s; lateral jerk by central differences."""
    lon_a, lon_j = savgol_derivative(v, 1, dt), savgol_derivative(v, 2, dt)
    yaw_r, yaw_a = savgol_derivative(yaw, 1, dt), savgol_derivative(yaw, 2, dt)
    lat_a = v * yaw_r
    lat_j = np.gradient(lat_a, dt)
    return {"min_lon_accel": float(lon_a.min()), "max_lon_accel": float(lon_a.max()),
            "max_abs_lat_accel": float(np.abs(lat_a).max()), "max_abs_yaw_rate": float(np.abs(yaw_r).max()),
            "max_abs_yaw_accel": float(np.abs(yaw_a).max()), "max_abs_lon_jerk": float(np.abs(lon_j).max()),
            "max_abs_mag_jerk": float(np.hypot(lon_j, lat_j).max())}


def is_comfortable(ext: dict[str, float]) -> bool:
    """Whether every :data:`COMFORT` bound holds for the extremes ``ext`` (:func:`comfort_extremes`)."""
    return all(ext[k] >= b if k.startswith("min") else ext[k] <= b for k, b in COMFORT.items())


def pdm_score(m: dict) -> float:
    """``nc * dac * (5 ep + 5 ttc + 2 comfort) / 12`` of the sub-scores ``m``."""
    avg = sum(WEIGHTS[k] * m[k] for k in WEIGHTS) / sum(WEIGHTS.values())
    return float(np.prod([m[k] for k in MULTIPLIERS]) * avg)
