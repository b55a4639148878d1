"""``rgb_array`` frames: a top-down map (walls, furniture, people, robots, trails) beside the four views."""

from __future__ import annotations

import cv2
import numpy as np

from comatrack.contract import VIEWS
from comatrack.sim.people import COLOURS
from comatrack.sim.tracking import TRACKER, TrackingSim

MAP_PIXELS_PER_METRE = 24


def _to_px(xy: np.ndarray, height: int) -> tuple[int, int]:
    return int(round(xy[0] * MAP_PIXELS_PER_METRE)), int(round(height - 1 - xy[1] * MAP_PIXELS_PER_METRE))


def _bgr(colour: tuple[float, float, float]) -> tuple[int, int, int]:
    return int(colour[2] * 255), int(colour[1] * 255), int(colour[0] * 255)


def top_down(sim: TrackingSim) -> np.ndarray:
    """An RGB (H, W, 3) uint8 map of the current state; the target is ringed in red, trails fade."""
    scene = sim.scene
    s = MAP_PIXELS_PER_METRE
    width, height = int(np.ceil(scene.size[0] * s)) + 1, int(np.ceil(scene.size[1] * s)) + 1
    image = np.full((height, width, 3), _bgr(scene.floor_colour), dtype=np.uint8)
    for block in scene.blocks:
        (cx, cy), (hx, hy) = block.center, block.half_extents
        cv2.rectangle(image, _to_px((cx - hx, cy + hy), height), _to_px((cx + hx, cy - hy), height),
                      (40, 40, 40) if block.kind == "wall" else _bgr(block.colour), -1)
    for name, trail in sim.trails.items():
        points = np.array([_to_px(p, height) for p in trail[-150:]], dtype=np.int32)
        colour = (60, 60, 230) if name == "target" else (200, 200, 200) if name in sim.robots else (150, 150, 150)
        if len(points) > 1:
            cv2.polylines(image, [points], False, colour, 1, cv2.LINE_AA)
    for walker in sim.walkers:
        centre = _to_px(walker.position, height)
        radius = max(int(walker.radius * s), 2)
        cv2.circle(image, centre, radius, _bgr(COLOURS[walker.appearance.shirt]), -1, cv2.LINE_AA)
        cv2.circle(image, centre, radius, _bgr(COLOURS[walker.appearance.trousers]), 1, cv2.LINE_AA)
        if walker is sim.target:
            cv2.circle(image, centre, radius + 3, (0, 0, 255), 2, cv2.LINE_AA)
    for name, robot in sim.robots.items():
        x, y, yaw = robot.pose
        corners = np.array([[0.35, 0], [-0.25, 0.18], [-0.25, -0.18]])
        rotated = corners @ np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]]) + [x, y]
        polygon = np.array([_to_px(p, height) for p in rotated], dtype=np.int32)
        cv2.fillPoly(image, [polygon], (230, 230, 230) if name == TRACKER else (20, 120, 240), cv2.LINE_AA)
    return image[:, :, ::-1].copy()


def render_frame(sim: TrackingSim, robot: str = TRACKER) -> np.ndarray:
    """The top-down map with a 2x2 grid of the robot's four views (front, left / rear, right) beside it;
    (H, W, 3) uint8 with even H and W."""
    images, _ = sim.render_views(robot)
    grid = np.vstack([np.hstack([images[VIEWS[0]], images[VIEWS[1]]]), np.hstack([images[VIEWS[2]], images[VIEWS[3]]])])
    topdown = top_down(sim)
    scale = topdown.shape[0] / grid.shape[0]
    grid = cv2.resize(grid, (int(grid.shape[1] * scale), topdown.shape[0]), interpolation=cv2.INTER_NEAREST)
    for view, (u, v) in zip(VIEWS, [(0, 0), (1, 0), (0, 1), (1, 1)]):
        origin = (int(u * grid.shape[1] / 2) + 4, int(v * grid.shape[0] / 2) + 14)
        cv2.putText(grid, view, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    frame = np.hstack([topdown, grid])
    # even sides, so the frame encodes as yuv420p video without resizing
    return np.pad(frame, ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0)))
