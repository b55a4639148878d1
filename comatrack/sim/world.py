"""The PyBullet world: one ``BulletClient`` in DIRECT mode per instance, bodies addressed by name.

Bodies are static or kinematic (moved with ``set_pose``); PyBullet is used for rendering, the
segmentation mask and lidar ray casts. Two worlds in one process never share state.
"""

from __future__ import annotations

import numpy as np
import pybullet
from pybullet_utils import bullet_client

from comatrack.contract import SEG_BACKGROUND, SEG_PERSON_BASE, SEG_ROBOT_BASE
from comatrack.sim.people import COLOURS, PERSON_RADIUS, SKIN_TONES, Appearance
from comatrack.sim.scene import Scene

_IDENTITY = (0.0, 0.0, 0.0, 1.0)


def _rgba(colour: tuple[float, float, float]) -> list[float]:
    return [float(colour[0]), float(colour[1]), float(colour[2]), 1.0]


class World:
    """Owns a PyBullet client and the named bodies of one scene."""

    def __init__(self) -> None:
        self.client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        self.bodies: dict[str, int] = {}
        self._seg_values: dict[int, int] = {}
        self._lut = np.zeros(1, dtype=np.int32)
        self._heights: dict[str, float] = {}

    # -- building -------------------------------------------------------------------------------
    def clear(self) -> None:
        """Remove every body (and every saved state)."""
        self.client.resetSimulation()
        self.bodies.clear()
        self._seg_values.clear()
        self._heights.clear()
        self._lut = np.zeros(1, dtype=np.int32)

    def build_scene(self, scene: Scene) -> None:
        """Clear the world and add the floor, walls and furniture of ``scene``."""
        self.clear()
        c = self.client
        w, h = scene.size
        floor = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=[w / 2 + 1, h / 2 + 1, 0.01],
                                    rgbaColor=_rgba(scene.floor_colour))
        self._add("floor", c.createMultiBody(0, -1, floor, basePosition=[w / 2, h / 2, -0.01]))
        for block in scene.blocks:
            half = [block.half_extents[0], block.half_extents[1], block.height / 2]
            col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half)
            vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=half, rgbaColor=_rgba(block.colour))
            body = c.createMultiBody(0, col, vis, basePosition=[block.center[0], block.center[1], block.height / 2])
            self._add(block.name, body)

    def add_person(self, name: str, appearance: Appearance, seg_index: int) -> int:
        """Add a person built from primitives; its segmentation value is ``SEG_PERSON_BASE + seg_index``."""
        c = self.client
        s = appearance.height / 1.75
        leg_h, torso_h, head_r = 0.82 * s, 0.58 * s, 0.11 * s
        skin = _rgba(SKIN_TONES[appearance.skin])
        col = c.createCollisionShape(pybullet.GEOM_CYLINDER, radius=PERSON_RADIUS, height=appearance.height)
        legs = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=[0.1, 0.17, leg_h / 2],
                                   rgbaColor=_rgba(COLOURS[appearance.trousers]),
                                   visualFramePosition=[0, 0, leg_h / 2 - appearance.height / 2])
        links = [  # (visual shape, position relative to the base centre)
            (c.createVisualShape(pybullet.GEOM_BOX, halfExtents=[0.12, 0.21, torso_h / 2],
                                 rgbaColor=_rgba(COLOURS[appearance.shirt])),
             [0, 0, leg_h + torso_h / 2 - appearance.height / 2]),
            (c.createVisualShape(pybullet.GEOM_SPHERE, radius=head_r, rgbaColor=skin),
             [0, 0, leg_h + torso_h + head_r - appearance.height / 2]),
        ]
        if appearance.hat is not None:
            links.append((c.createVisualShape(pybullet.GEOM_CYLINDER, radius=head_r * 1.15, length=0.08,
                                              rgbaColor=_rgba(COLOURS[appearance.hat])),
                          [0, 0, leg_h + torso_h + 1.8 * head_r - appearance.height / 2]))
        if appearance.backpack is not None:
            links.append((c.createVisualShape(pybullet.GEOM_BOX, halfExtents=[0.08, 0.16, 0.2 * s],
                                              rgbaColor=_rgba(COLOURS[appearance.backpack])),
                          [-0.19, 0, leg_h + torso_h * 0.55 - appearance.height / 2]))
        n = len(links)
        body = c.createMultiBody(
            0, col, legs, basePosition=[0, 0, appearance.height / 2],
            linkMasses=[0] * n, linkCollisionShapeIndices=[-1] * n,
            linkVisualShapeIndices=[v for v, _ in links], linkPositions=[p for _, p in links],
            linkOrientations=[_IDENTITY] * n, linkInertialFramePositions=[[0, 0, 0]] * n,
            linkInertialFrameOrientations=[_IDENTITY] * n, linkParentIndices=[0] * n,
            linkJointTypes=[pybullet.JOINT_FIXED] * n, linkJointAxis=[[0, 0, 1]] * n)
        self._heights[name] = appearance.height / 2
        return self._add(name, body, SEG_PERSON_BASE + seg_index)

    def add_robot(self, name: str, colour: tuple[float, float, float], seg_index: int) -> int:
        """Add a robot dog (body, head, legs) whose segmentation value is ``SEG_ROBOT_BASE + seg_index``."""
        c = self.client
        col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[0.3, 0.15, 0.2])
        body_vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=[0.3, 0.15, 0.08], rgbaColor=_rgba(colour),
                                       visualFramePosition=[0, 0, 0.1])
        dark = [0.12, 0.12, 0.12, 1.0]
        parts = [(c.createVisualShape(pybullet.GEOM_BOX, halfExtents=[0.08, 0.1, 0.07], rgbaColor=dark), [0.3, 0, 0.2])]
        for dx in (0.22, -0.22):
            for dy in (0.12, -0.12):
                parts.append((c.createVisualShape(pybullet.GEOM_BOX, halfExtents=[0.03, 0.03, 0.12], rgbaColor=dark),
                              [dx, dy, -0.08]))
        n = len(parts)
        body = c.createMultiBody(
            0, col, body_vis, basePosition=[0, 0, 0.2],
            linkMasses=[0] * n, linkCollisionShapeIndices=[-1] * n,
            linkVisualShapeIndices=[v for v, _ in parts], linkPositions=[p for _, p in parts],
            linkOrientations=[_IDENTITY] * n, linkInertialFramePositions=[[0, 0, 0]] * n,
            linkInertialFrameOrientations=[_IDENTITY] * n, linkParentIndices=[0] * n,
            linkJointTypes=[pybullet.JOINT_FIXED] * n, linkJointAxis=[[0, 0, 1]] * n)
        self._heights[name] = 0.2
        return self._add(name, body, SEG_ROBOT_BASE + seg_index)

    def _add(self, name: str, body: int, seg_value: int = SEG_BACKGROUND) -> int:
        if name in self.bodies:
            raise ValueError(f"a body named {name!r} already exists")
        self.bodies[name] = body
        self._seg_values[body] = seg_value
        self._lut = np.zeros(max(self._seg_values) + 2, dtype=np.int32)
        for body_id, value in self._seg_values.items():
            self._lut[body_id + 1] = value
        return body

    # -- state ----------------------------------------------------------------------------------
    def set_pose(self, name: str, x: float, y: float, yaw: float) -> None:
        """Place a body's base at floor point (x, y) with heading ``yaw`` (rad)."""
        self.client.resetBasePositionAndOrientation(
            self.bodies[name], [x, y, self._heights.get(name, 0.0)], [0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])

    def pose(self, name: str) -> np.ndarray:
        """A body's floor pose (x, y, yaw)."""
        position, orientation = self.client.getBasePositionAndOrientation(self.bodies[name])
        yaw = self.client.getEulerFromQuaternion(orientation)[2]
        return np.array([position[0], position[1], yaw])

    def save_state(self) -> int:
        """Snapshot every body pose; returns an id for :meth:`restore_state`."""
        return self.client.saveState()

    def restore_state(self, state_id: int) -> None:
        self.client.restoreState(stateId=state_id)

    def remove_state(self, state_id: int) -> None:
        self.client.removeState(state_id)

    # -- sensing --------------------------------------------------------------------------------
    def segmentation_value(self, name: str) -> int:
        return self._seg_values[self.bodies[name]]

    def render(self, view: list[float], projection: list[float], width: int, height: int,
               segmentation: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """RGB (H, W, 3) uint8 and, if asked, the (H, W) int32 mask in the contract's id convention."""
        flags = 0 if segmentation else pybullet.ER_NO_SEGMENTATION_MASK
        _, _, rgba, _, seg = self.client.getCameraImage(
            width, height, view, projection, renderer=pybullet.ER_TINY_RENDERER, flags=flags,
            lightDirection=[0.4, 0.3, 1.0], shadow=0)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3]
        if not segmentation:
            return rgb, None
        ids = np.asarray(seg, dtype=np.int64).reshape(height, width)
        return rgb, self._lut[np.clip(ids + 1, 0, len(self._lut) - 1)]

    def ray_cast(self, starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cast rays (N, 3) -> (N, 3); returns hit fractions (N,) in [0, 1] and hit body ids (-1: none)."""
        results = self.client.rayTestBatch(starts.tolist(), ends.tolist())
        fractions = np.array([r[2] for r in results])
        ids = np.array([r[0] for r in results])
        return fractions, ids

    def close(self) -> None:
        """Disconnect the client; the world cannot be used afterwards."""
        if self.client is not None:
            self.client.disconnect()
            self.client = None  # type: ignore[assignment]

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass
