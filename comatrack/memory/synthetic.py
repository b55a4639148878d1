"""Synthetic detection streams with known ground truth, for tests and benchmarks (no simulator).

People walk world-frame floor paths; a robot follows its own pose path; each step every visible person
becomes a :class:`Detection` in the robot frame with Gaussian floor noise, a noisy L2-normalised embedding of
its appearance, a grounder score and ``extra["gt_id"]``. Odometry is the robot pose in an odometry frame
offset from the world by ``odom_origin``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from comatrack.contract import CONTROL_DT, VIEWS, Detection
from comatrack.geometry import relative_pose, world_to_body, wrap_angle
from comatrack.memory.evaluation import Episode

VIEW_YAW: dict[str, float] = dict(zip(VIEWS, (0.0, math.pi / 2, math.pi, -math.pi / 2)))


@dataclass
class Walker:
    """A person (or robot) with a world path (T, 2) m, a visibility mask (T,), an appearance (D,),
    and a mean grounder score."""

    gt_id: int
    path: np.ndarray
    appearance: np.ndarray
    grounding: float = 0.0
    visible: np.ndarray | None = None
    label: str = "person"


@dataclass(frozen=True)
class Noise:
    """Sensor noise of a synthetic stream: floor position (m), embedding (per-dimension std before
    normalising), grounder score (std), probability of a missed detection."""

    position_std: float = 0.08
    embedding_std: float = 0.03
    grounding_std: float = 0.0
    miss_rate: float = 0.0


def line(start: tuple[float, float], velocity: tuple[float, float], steps: int, dt: float = CONTROL_DT) -> np.ndarray:
    """World path (steps, 2) of constant velocity (m/s) from ``start`` (m)."""
    t = np.arange(steps)[:, None] * dt
    return np.asarray(start, dtype=float) + t * np.asarray(velocity, dtype=float)


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def appearance(rng: np.random.Generator, dim: int = 32) -> np.ndarray:
    """A random unit appearance vector (dim,)."""
    return unit(rng.standard_normal(dim))


def view_of(xy: np.ndarray) -> str:
    """The camera whose 90-degree field contains robot-frame point (2,)."""
    b = math.atan2(float(xy[1]), float(xy[0]))
    return min(VIEWS, key=lambda v: abs(wrap_angle(b - VIEW_YAW[v])))


def box_of(xy: np.ndarray, view: str) -> np.ndarray:
    """A pinhole-like box (4,) (x0, y0, x1, y1) px of a 1.7 m person at robot-frame point (2,) in ``view``."""
    yaw = VIEW_YAW[view]
    c, s = math.cos(yaw), math.sin(yaw)
    depth = max(0.2, c * xy[0] + s * xy[1])
    lateral = -s * xy[0] + c * xy[1]
    u = 320.0 - 320.0 * lateral / depth
    h = 320.0 * 1.7 / depth
    w = 0.35 * h
    return np.array([u - w / 2, 240.0 - 0.3 * h, u + w / 2, 240.0 + 0.7 * h])


def render(walkers: list[Walker], robot_poses: np.ndarray, rng: np.random.Generator, target_id: int,
           noise: Noise = Noise(), odom_origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
           max_range: float = 10.0) -> Episode:
    """Turn world paths into an :class:`Episode` of per-step detections seen from ``robot_poses`` (T, 3)."""
    steps = len(robot_poses)
    origin = np.asarray(odom_origin, dtype=float)
    detections: list[list[Detection]] = []
    grounding: list[np.ndarray] = []
    odometry = np.array([relative_pose(p, origin) for p in robot_poses])
    target_xy = np.full((steps, 2), np.nan)
    for t in range(steps):
        pose = robot_poses[t]
        dets: list[Detection] = []
        scores: list[float] = []
        for w in walkers:
            xy_true = world_to_body(w.path[t], pose)
            if w.gt_id == target_id:
                target_xy[t] = xy_true
            if w.visible is not None and not w.visible[t]:
                continue
            if np.hypot(*xy_true) > max_range or rng.random() < noise.miss_rate:
                continue
            xy = xy_true + rng.normal(0.0, noise.position_std, 2)
            view = view_of(xy_true)
            emb = unit(w.appearance + rng.normal(0.0, noise.embedding_std, w.appearance.shape))
            dets.append(Detection(view=view, box=box_of(xy_true, view), score=0.9, label=w.label, embedding=emb,
                                  floor_xy=xy, floor_cov=np.eye(2) * noise.position_std**2,
                                  extra={"gt_id": w.gt_id}))
            scores.append(w.grounding + (rng.normal(0.0, noise.grounding_std) if noise.grounding_std else 0.0))
        order = rng.permutation(len(dets))
        detections.append([dets[k] for k in order])
        grounding.append(np.asarray(scores, dtype=float)[order] if dets else np.zeros(0))
    return Episode(detections=detections, grounding=grounding, odometry=odometry, target_id=target_id,
                   target_xy=target_xy)


def static_robot(steps: int, pose: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Robot poses (steps, 3) standing still."""
    return np.tile(np.asarray(pose, dtype=float), (steps, 1))


def crowd(rng: np.random.Generator, n: int, steps: int, radius: float = 6.0, speed: float = 1.0,
          clones: bool = False, dim: int = 32) -> list[Walker]:
    """``n`` random walkers around the origin (smooth random headings), distinct or identical looks."""
    look = appearance(rng, dim)
    walkers = []
    for i in range(n):
        start = rng.uniform(-radius, radius, 2)
        heading = rng.uniform(-math.pi, math.pi)
        turn = rng.normal(0.0, 0.3, steps)
        headings = heading + np.cumsum(turn) * CONTROL_DT
        vel = speed * np.column_stack([np.cos(headings), np.sin(headings)])
        path = start + np.cumsum(vel, axis=0) * CONTROL_DT
        walkers.append(Walker(i, path, look if clones else appearance(rng, dim), grounding=0.0))
    return walkers



def line_of_sight(walkers: list[Walker], robot_poses: np.ndarray, radius: float = 0.25,
                  overlap: float = 0.5) -> None:
    """Hide (in place, in ``visible``) each walker whose angular extent (half-width atan(radius / r)) is more
    than ``overlap`` covered by a nearer walker's, as seen from the robot at each step."""
    steps = len(robot_poses)
    for w in walkers:
        if w.visible is None:
            w.visible = np.ones(steps, dtype=bool)
    for t in range(steps):
        xy = np.array([world_to_body(w.path[t], robot_poses[t]) for w in walkers])
        r = np.hypot(xy[:, 0], xy[:, 1])
        b = np.arctan2(xy[:, 1], xy[:, 0])
        half = np.arctan2(radius, np.maximum(r, 1e-6))
        for i, w in enumerate(walkers):
            for k in range(len(walkers)):
                if k == i or r[k] >= r[i]:
                    continue
                gap = abs(wrap_angle(b[i] - b[k]))
                covered = max(0.0, half[i] + half[k] - gap)
                if covered > overlap * 2 * half[i]:
                    w.visible[t] = False
                    break


def follower_poses(path: np.ndarray, distance: float = 2.0, start: tuple[float, float, float] = (0.0, 0.0, 0.0),
                   gain: float = 1.0, dt: float = CONTROL_DT) -> np.ndarray:
    """Robot poses (T, 3) of a simple pursuer that faces ``path`` (T, 2) and closes to ``distance`` (m),
    within the robot dog's speed limits (2 m/s, 2 rad/s)."""
    poses = np.zeros((len(path), 3))
    pose = np.asarray(start, dtype=float)
    for t in range(len(path)):
        poses[t] = pose
        rel = world_to_body(path[t], pose)
        yaw_rate = float(np.clip(2.0 * math.atan2(rel[1], rel[0]), -2.0, 2.0))
        speed = float(np.clip(gain * (np.hypot(*rel) - distance), -1.0, 2.0))
        theta = pose[2] + yaw_rate * dt
        pose = np.array([pose[0] + speed * math.cos(pose[2]) * dt, pose[1] + speed * math.sin(pose[2]) * dt,
                         wrap_angle(theta)])
    return poses


def separate(paths: list[np.ndarray], min_gap: float = 0.6, iterations: int = 3) -> list[np.ndarray]:
    """Push paths (each (T, 2)) apart in place of a crowd model so no two people are closer than
    ``min_gap`` (m) at any step (people in the simulator avoid each other too); the first path is kept."""
    out = [p.copy() for p in paths]
    steps = len(out[0])
    for t in range(steps):
        for _ in range(iterations):
            for i in range(len(out)):
                for k in range(i + 1, len(out)):
                    d = out[k][t] - out[i][t]
                    dist = float(np.hypot(*d))
                    if dist < min_gap:
                        push = (d / max(dist, 1e-6)) * (min_gap - dist)
                        if i == 0:
                            out[k][t:] += push
                        else:
                            out[i][t:] -= push / 2
                            out[k][t:] += push / 2
    return out


def tracking_episode(rng: np.random.Generator, clones: int = 4, steps: int = 200, noise: Noise = Noise(),
                     distinct: bool = False, walls: int = 2) -> Episode:
    """An AT-like episode (``distinct=False``: every person looks like the target, grounder scores tie) or a
    DT-like one (distinct looks, the target scored 0.8 and others 0.3): the target walks a smooth random
    route ahead of a robot that pursues it; ``clones`` others roam nearby, kept ``separate``; people hide
    behind each other
    (line of sight) and behind ``walls`` random 1-2 s occlusions of the target. The target (id 0) starts
    nearest the front axis."""
    look = appearance(rng)
    heading = rng.normal(0.0, 0.5)
    turn = np.cumsum(rng.normal(0.0, 0.4, steps)) * CONTROL_DT
    speed = rng.uniform(0.6, 1.2)
    vel = speed * np.column_stack([np.cos(heading + turn), np.sin(heading + turn)])
    path = np.array([2.5, 0.0]) + np.cumsum(vel, axis=0) * CONTROL_DT
    target = Walker(0, path, look, grounding=0.8 if distinct else 0.5)
    walkers = [target]
    poses = follower_poses(path)
    for i in range(1, clones + 1):
        t0 = int(rng.integers(0, steps // 2))
        anchor = path[t0] + rng.uniform(-3.0, 3.0, 2)
        h = rng.uniform(-math.pi, math.pi)
        turn_i = np.cumsum(rng.normal(0.0, 0.4, steps)) * CONTROL_DT
        v_i = rng.uniform(0.3, 1.2) * np.column_stack([np.cos(h + turn_i), np.sin(h + turn_i)])
        p_i = anchor + np.cumsum(v_i, axis=0) * CONTROL_DT - np.sum(v_i[:t0], axis=0) * CONTROL_DT
        start_xy = world_to_body(p_i[0], poses[0])
        if abs(math.atan2(start_xy[1], start_xy[0])) < 0.3 and start_xy[0] > 0:
            p_i = p_i + np.array([0.0, 2.5])          # keep the target first in view
        walkers.append(Walker(i, p_i, appearance(rng) if distinct else look, grounding=0.3 if distinct else 0.5))
    for w, p in zip(walkers, separate([w.path for w in walkers])):
        w.path = p
    line_of_sight(walkers, poses)
    for _ in range(walls):
        start = int(rng.integers(20, steps - 30))
        target.visible[start:start + int(rng.integers(10, 21))] = False
    return render(walkers, poses, rng, target_id=0, noise=noise, odom_origin=tuple(rng.uniform(-2, 2, 3)))
