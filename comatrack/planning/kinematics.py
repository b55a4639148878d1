"""The robot's planar kinematics over a waypoint horizon, shared by every planning stage.

A plan is ``H`` body-frame velocities ``u_k = (vx, vy, wz)`` (m/s, m/s, rad/s), each held for ``dt``
seconds (default ``WAYPOINT_DT``), from the pose ``(0, 0, 0)`` of the robot frame at prediction time.
One interval of the model (midpoint heading, second order in ``dt``)::

    theta+ = theta + dt * wz
    p+     = p + dt * R(theta + dt * wz / 2) @ (vx, vy)

It is written once as a casadi expression (:func:`casadi_step`, used by the MPC for rollouts and
Jacobians) and mirrored in numpy (:func:`rollout`) for cheap checks; :func:`waypoints_to_velocities` is
its exact inverse, so ``rollout(waypoints_to_velocities(w)) == w``.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from comatrack.contract import CONTROL_DT, MAX_ACCEL, WAYPOINT_DT
from comatrack.geometry import wrap_angle


def casadi_step(dt: float = WAYPOINT_DT) -> ca.Function:
    """casadi Function ``step(x (3,), u (3,)) -> x+ (3,)`` of the model above."""
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u", 3)
    heading = x[2] + 0.5 * dt * u[2]
    c, s = ca.cos(heading), ca.sin(heading)
    nxt = ca.vertcat(x[0] + dt * (c * u[0] - s * u[1]), x[1] + dt * (s * u[0] + c * u[1]), x[2] + dt * u[2])
    return ca.Function("step", [x, u], [nxt], ["x", "u"], ["x_next"])


def rollout(velocities: np.ndarray, dt: float = WAYPOINT_DT, wrap: bool = True) -> np.ndarray:
    """Poses (H, 3) reached by body velocities (H, 3) from ``(0, 0, 0)``; ``theta`` wrapped unless ``wrap=False``."""
    u = np.asarray(velocities, dtype=float).reshape(-1, 3)
    # a few steps: Python floats are cheaper than numpy calls (same operations, in the same order)
    half = 0.5 * dt
    poses = []
    x = y = theta = 0.0
    for k, (vx, vy, w) in enumerate(u.tolist()):
        heading = theta + half * w
        c, s = math.cos(heading), math.sin(heading)
        dx, dy, dtheta = dt * (c * vx - s * vy), dt * (s * vx + c * vy), dt * w
        x, y, theta = (dx, dy, dtheta) if k == 0 else (x + dx, y + dy, theta + dtheta)
        poses.append((x, y, theta))
    out = np.array(poses, dtype=float).reshape(-1, 3)
    if wrap:
        out[:, 2] = wrap_angle(out[:, 2])
    return out


def waypoints_to_velocities(waypoints: np.ndarray, dt: float = WAYPOINT_DT) -> np.ndarray:
    """Body velocities (H, 3) that make :func:`rollout` pass exactly through ``waypoints`` (H, 3)."""
    w = np.asarray(waypoints, dtype=float).reshape(-1, 3)
    out = []
    px = py = pt = 0.0
    for x, y, theta in w.tolist():  # Python floats, as in rollout
        dtheta = wrap_angle(theta - pt)
        heading = pt + 0.5 * dtheta
        dx, dy = (x - px) / dt, (y - py) / dt
        c, s = math.cos(heading), math.sin(heading)
        out.append((c * dx + s * dy, -s * dx + c * dy, dtheta / dt))
        px, py, pt = x, y, theta
    return np.array(out, dtype=float).reshape(-1, 3)


def unwrap_headings(waypoints: np.ndarray) -> np.ndarray:
    """Headings (H,) of ``waypoints`` made continuous from the start heading 0 (rad)."""
    theta = np.asarray(waypoints, dtype=float).reshape(-1, 3)[:, 2].tolist()
    out, previous, total = [], 0.0, 0.0
    for k, t in enumerate(theta):
        step = wrap_angle(t - previous)
        total = step if k == 0 else total + step
        out.append(total)
        previous = t
    return np.array(out, dtype=float)


def brake_velocities(current: np.ndarray, horizon: int, dt: float = WAYPOINT_DT,
                     max_accel: tuple[float, float, float] = MAX_ACCEL) -> np.ndarray:
    """Velocities (H, 3) decelerating ``current`` (3,) to rest at the acceleration limits."""
    v0 = np.nan_to_num(np.asarray(current, dtype=float).reshape(3), nan=0.0, posinf=0.0, neginf=0.0)
    k = np.arange(1, horizon + 1)[:, None]
    return np.sign(v0) * np.maximum(np.abs(v0) - k * dt * np.asarray(max_accel), 0.0)


def shift_velocities(velocities: np.ndarray, shift: float = CONTROL_DT, dt: float = WAYPOINT_DT,
                     max_accel: tuple[float, float, float] = MAX_ACCEL) -> np.ndarray:
    """A velocity plan (H, 3) advanced by ``shift`` seconds (0 <= shift <= dt).

    Each new interval is the time-average of the old piecewise-constant profile over its window; the
    profile is extended past its end by braking from its last velocity.
    """
    u = np.asarray(velocities, dtype=float).reshape(-1, 3)
    extended = np.vstack([u, brake_velocities(u[-1], 1, dt, max_accel)])
    a = float(np.clip(shift / dt, 0.0, 1.0))
    return (1.0 - a) * extended[:-1] + a * extended[1:]


def hold_waypoints(horizon: int) -> np.ndarray:
    """The stand-still plan: ``horizon`` copies of the current pose ``(0, 0, 0)``."""
    return np.zeros((horizon, 3))


def lidar_points(ranges: np.ndarray, angles: np.ndarray, max_range: float, stride: int = 1) -> np.ndarray:
    """Robot-frame obstacle points (M, 2) from lidar rays; rays at or beyond ``max_range``, or not finite,
    are dropped; ``stride`` keeps every n-th ray."""
    r = np.asarray(ranges, dtype=float).reshape(-1)[::stride]
    a = np.asarray(angles, dtype=float).reshape(-1)[::stride]
    if r.shape != a.shape:
        raise ValueError(f"lidar ranges {r.shape} and angles {a.shape} differ in length")
    keep = np.isfinite(r) & np.isfinite(a) & (r < max_range) & (r >= 0)
    return np.column_stack([r[keep] * np.cos(a[keep]), r[keep] * np.sin(a[keep])])
