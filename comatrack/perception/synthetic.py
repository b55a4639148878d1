"""A tiny synthetic four-camera scene renderer (cv2) for tests and simulator-free training.

People are a legs rectangle (trousers colour) under a torso rectangle (shirt colour) with a skin-coloured
head circle, optional hat and backpack; robots are low dark boxes. Everything is drawn far-to-near into
each pinhole camera over a wall/floor background of a square room, with a matching segmentation mask
(ids per :mod:`comatrack.contract`) and a planar lidar that hits the bodies as discs.
All positions are in the robot frame (m); the robot stands at the origin.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from comatrack.contract import SEG_PERSON_BASE, SEG_ROBOT_BASE, VIEWS, CameraInfo, Observation

from .language import COLOUR_RGB, SKIN_RGB
from .projection import cylinder_silhouette

LEGS_TOP, TORSO_TOP, HEAD_RADIUS = 0.47, 0.80, 0.095
"""Body proportions as fractions of the person's height."""


def make_cameras(width: int = 128, height: int = 96, hfov_deg: float = 90.0, mount_height: float = 0.5,
                 mount_offset: float = 0.2) -> dict[str, CameraInfo]:
    """Four horizontal pinhole cameras (``VIEWS`` order, yaw 0, +pi/2, pi, -pi/2) at ``mount_height`` m,
    ``mount_offset`` m out from the base centre; square pixels, principal point at the image centre."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2.0)
    k = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV camera axes -> robot
    cameras = {}
    for view, yaw in zip(VIEWS, (0.0, np.pi / 2, np.pi, -np.pi / 2)):
        c, s = np.cos(yaw), np.sin(yaw)
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        t = np.eye(4)
        t[:3, :3] = rz @ base
        t[:3, 3] = (mount_offset * c, mount_offset * s, mount_height)
        cameras[view] = CameraInfo(view, width, height, k.copy(), t)
    return cameras


@dataclass(frozen=True)
class SyntheticPerson:
    """A person at ``(x, y)`` (m, robot frame) facing ``yaw`` (rad); colours are words of ``COLOUR_RGB``."""

    x: float
    y: float
    shirt: str = "red"
    trousers: str = "blue"
    height: float = 1.75
    radius: float = 0.25
    hat: str | None = None
    backpack: str | None = None
    yaw: float = 0.0


@dataclass(frozen=True)
class SyntheticRobot:
    """A robot dog at ``(x, y)`` (m, robot frame): a dark box ``height`` m tall."""

    x: float
    y: float
    height: float = 0.4
    radius: float = 0.3


@dataclass(frozen=True)
class SyntheticScene:
    """People, robots and the room (square, ``room_half`` m from the robot to each wall)."""

    people: tuple[SyntheticPerson, ...] = ()
    robots: tuple[SyntheticRobot, ...] = ()
    room_half: float = 8.0
    wall_rgb: tuple[int, int, int] = (200, 195, 185)
    floor_rgb: tuple[int, int, int] = (110, 100, 90)
    instruction: str = ""
    shading: dict[int, float] = field(default_factory=dict)


def _rgb(colour: str, shade: float = 1.0) -> tuple[int, int, int]:
    r, g, b = COLOUR_RGB[colour] if colour in COLOUR_RGB else SKIN_RGB
    return tuple(int(np.clip(v * shade, 0, 255)) for v in (r, g, b))  # type: ignore[return-value]


def _silhouette(camera: CameraInfo, x: float, y: float, radius: float, z0: float, z1: float):
    """Pixel rectangle (u0, v0, u1, v1) of a vertical cylinder section, or None if behind the camera."""
    uv = cylinder_silhouette(camera, np.array([x, y]), radius, z0, z1)
    if uv is None:
        return None
    uv = np.clip(uv, -2000, 2000)
    return uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()


def _fill(image: np.ndarray, seg: np.ndarray, rect, colour, seg_id: int) -> None:
    u0, v0, u1, v1 = rect
    p0 = (int(np.floor(u0 + 0.5)), int(np.floor(v0 + 0.5)))
    p1 = (int(np.floor(u1 - 0.5)), int(np.floor(v1 - 0.5)))
    if p1[0] < p0[0] or p1[1] < p0[1]:
        p1 = (max(p0[0], p1[0]), max(p0[1], p1[1]))
    cv2.rectangle(image, p0, p1, colour, -1)
    cv2.rectangle(seg, p0, p1, int(seg_id), -1)


def _background(camera: CameraInfo, scene: SyntheticScene) -> np.ndarray:
    """Wall above, floor below the per-column wall/floor boundary of the square room."""
    h, w = camera.height, camera.width
    image = np.empty((h, w, 3), dtype=np.uint8)
    image[:] = scene.wall_rgb
    rays = camera.pixel_rays(np.column_stack([np.arange(w) + 0.5, np.full(w, camera.height / 2.0)]))
    horizontal = rays[:, :2] / np.linalg.norm(rays[:, :2], axis=1, keepdims=True)
    with np.errstate(divide="ignore"):
        tx = (np.sign(horizontal[:, 0]) * scene.room_half - camera.position[0]) / horizontal[:, 0]
        ty = (np.sign(horizontal[:, 1]) * scene.room_half - camera.position[1]) / horizontal[:, 1]
    t = np.minimum(np.where(np.isfinite(tx) & (tx > 0), tx, np.inf), np.where(np.isfinite(ty) & (ty > 0), ty, np.inf))
    for u in range(w):
        wall_point = camera.position + t[u] * np.array([horizontal[u, 0], horizontal[u, 1], 0.0])
        wall_point[2] = 0.0
        uv, depth = camera.project(wall_point)
        row = int(np.clip(np.ceil(uv[0, 1]), 0, h)) if depth[0] > 0 else h
        image[row:, u] = scene.floor_rgb
    return image


def render_view(camera: CameraInfo, scene: SyntheticScene) -> tuple[np.ndarray, np.ndarray]:
    """RGB (H, W, 3) uint8 and segmentation (H, W) int32 of one camera."""
    image = _background(camera, scene)
    seg = np.zeros((camera.height, camera.width), dtype=np.int32)
    bodies = [(p, SEG_PERSON_BASE + i) for i, p in enumerate(scene.people)]
    bodies += [(r, SEG_ROBOT_BASE + j) for j, r in enumerate(scene.robots)]
    depth = [float(np.linalg.norm(np.array([b.x, b.y]) - camera.position[:2])) for b, _ in bodies]
    for k in np.argsort(depth)[::-1]:
        body, seg_id = bodies[k]
        shade = scene.shading.get(seg_id, 1.0)
        if isinstance(body, SyntheticRobot):
            rect = _silhouette(camera, body.x, body.y, body.radius, 0.05, body.height)
            if rect is not None:
                _fill(image, seg, rect, (50, 52, 58), seg_id)
            continue
        h, r = body.height, body.radius
        parts = [(0.0, LEGS_TOP * h, r * 0.8, _rgb(body.trousers, shade)),
                 (LEGS_TOP * h, TORSO_TOP * h, r, _rgb(body.shirt, shade))]
        rects = [_silhouette(camera, body.x, body.y, pr, z0, z1) for z0, z1, pr, _ in parts]
        if any(rect is None for rect in rects):
            continue
        for rect, (_, _, _, colour) in zip(rects, parts):
            _fill(image, seg, rect, colour, seg_id)
        if body.backpack is not None:
            away = np.array([body.x, body.y]) - camera.position[:2]
            facing = np.array([np.cos(body.yaw), np.sin(body.yaw)])
            if float(np.dot(away, facing)) > 0:  # seen from behind
                pack = _silhouette(camera, body.x, body.y, 0.6 * r, 0.52 * h, 0.76 * h)
                if pack is not None:
                    _fill(image, seg, pack, _rgb(body.backpack, shade), seg_id)
        head_z = TORSO_TOP * h + HEAD_RADIUS * h
        (uv, dz) = camera.project(np.array([body.x, body.y, head_z]))
        if dz[0] > 0.1:
            radius_px = max(1, int(round(camera.intrinsics[0, 0] * HEAD_RADIUS * h / dz[0])))
            centre = tuple(int(round(c)) for c in np.clip(uv[0], -2000, 2000))
            cv2.circle(image, centre, radius_px, _rgb("skin", shade), -1)
            cv2.circle(seg, centre, radius_px, int(seg_id), -1)
            if body.hat is not None:
                hat = _silhouette(camera, body.x, body.y, HEAD_RADIUS * h * 1.05, head_z + 0.3 * HEAD_RADIUS * h,
                                  head_z + 1.15 * HEAD_RADIUS * h)
                if hat is not None:
                    _fill(image, seg, hat, _rgb(body.hat, shade), seg_id)
    return image, seg


def lidar_scan(scene: SyntheticScene, n_rays: int = 360, max_range: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Planar scan from the origin: ranges (n_rays,) m at angles (n_rays,) rad; misses read ``max_range``."""
    angles = np.linspace(-np.pi, np.pi, n_rays, endpoint=False)
    d = np.column_stack([np.cos(angles), np.sin(angles)])
    with np.errstate(divide="ignore"):
        walls = np.minimum(np.abs(scene.room_half / d[:, 0]), np.abs(scene.room_half / d[:, 1]))
    ranges = np.minimum(walls, max_range)
    discs = [(p.x, p.y, p.radius * 0.8) for p in scene.people] + [(r.x, r.y, r.radius) for r in scene.robots]
    for cx, cy, rad in discs:
        b = d @ np.array([cx, cy])
        disc = b * b - (cx * cx + cy * cy - rad * rad)
        hit = (disc >= 0) & (b > 0)
        t = b - np.sqrt(np.where(hit, disc, 0.0))
        ranges = np.where(hit & (t > 0) & (t < ranges), t, ranges)
    return ranges, angles


def render(scene: SyntheticScene, cameras: dict[str, CameraInfo] | None = None, noise: float = 0.0,
           rng: np.random.Generator | None = None, segmentation: bool = True) -> Observation:
    """An :class:`Observation` of ``scene`` from all four cameras, with lidar and (optionally) segmentation.

    ``noise``: standard deviation (in 0..255 units) of Gaussian pixel noise drawn from ``rng``.
    """
    cameras = cameras or make_cameras()
    images, segs = {}, {}
    for view in VIEWS:
        image, seg = render_view(cameras[view], scene)
        if noise > 0:
            rng = rng or np.random.default_rng(0)
            image = np.clip(image + rng.normal(0.0, noise, image.shape), 0, 255).astype(np.uint8)
        images[view], segs[view] = image, seg
    ranges, angles = lidar_scan(scene)
    return Observation(images=images, lidar=ranges, lidar_angles=angles, lidar_max_range=10.0,
                       odometry=np.zeros(3), cameras=cameras, instruction=scene.instruction,
                       segmentation=segs if segmentation else None)


def random_scene(rng: np.random.Generator, n_people: int = 3, n_robots: int = 0, max_distance: float = 6.0,
                 distinct: bool = True) -> SyntheticScene:
    """A random scene: people at 1-``max_distance`` m in any direction, at least 0.7 m apart, with
    (if ``distinct``) pairwise different (shirt, trousers) colours; random lighting per body."""
    colours = list(COLOUR_RGB)
    people: list[SyntheticPerson] = []
    looks: set[tuple[str, str]] = set()
    positions: list[np.ndarray] = []
    tries = 0
    while len(people) < n_people and tries < 500:
        tries += 1
        r, a = rng.uniform(1.0, max_distance), rng.uniform(-np.pi, np.pi)
        p = np.array([r * np.cos(a), r * np.sin(a)])
        if any(np.linalg.norm(p - q) < 0.7 for q in positions):
            continue
        shirt, trousers = (str(c) for c in rng.choice(colours, 2, replace=True))
        if distinct and (shirt, trousers) in looks:
            continue
        looks.add((shirt, trousers))
        positions.append(p)
        people.append(SyntheticPerson(
            float(p[0]), float(p[1]), shirt, trousers, height=float(rng.uniform(1.6, 1.9)),
            hat=str(rng.choice(colours)) if rng.random() < 0.25 else None,
            backpack=str(rng.choice(colours)) if rng.random() < 0.25 else None,
            yaw=float(rng.uniform(-np.pi, np.pi))))
    robots = []
    for _ in range(n_robots):
        r, a = rng.uniform(1.0, max_distance), rng.uniform(-np.pi, np.pi)
        robots.append(SyntheticRobot(float(r * np.cos(a)), float(r * np.sin(a))))
    shading = {SEG_PERSON_BASE + i: float(rng.uniform(0.7, 1.05)) for i in range(len(people))}
    wall = tuple(int(v) for v in rng.integers(150, 230, 3))
    floor = tuple(int(v) for v in rng.integers(60, 140, 3))
    return SyntheticScene(tuple(people), tuple(robots), float(rng.uniform(6.0, 10.0)), wall, floor, shading=shading)
