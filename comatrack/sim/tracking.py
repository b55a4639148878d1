"""The tracking simulation: a scene, people, robot dogs, sensors and the metric step record.

:class:`TrackingSim` is the engine under the gymnasium and PettingZoo environments. It runs at
``CONTROL_DT`` per step; robots integrate in ``substeps`` kinematic sub-steps. Per step: robots move
(actions in [-1, 1]^3), then people walk, then sensors and the metric record are read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from comatrack.contract import CONTROL_DT, VIEWS
from comatrack.geometry import relative_pose, rotation, world_to_body, wrap_angle
from comatrack.sim.episodes import Episode, PersonSpec
from comatrack.sim.metrics import StepRecord
from comatrack.sim.paths import SearchGrid, keep_away_penalty
from comatrack.sim.people import PEOPLE_KEEP_AWAY, PERSON_RADIUS, Walker
from comatrack.sim.robot import RobotBase
from comatrack.sim.scene import Scene, generate_scene
from comatrack.sim.sensors import (CameraConfig, LidarConfig, camera_infos, lidar_rays, projection_matrix,
                                   view_matrix)
from comatrack.sim.world import World

TRACKER, OPPONENT = "tracker", "opponent"
ROBOT_COLOURS = {TRACKER: (0.85, 0.85, 0.88), OPPONENT: (0.95, 0.45, 0.05)}
SENSOR_MODES = ("all", "front", "lidar", "none")
METRIC_SOURCES = ("segmentation", "analytic")


@dataclass(frozen=True)
class SimConfig:
    """Simulation options.

    ``sensors``: "all" renders the four RGB views and casts the lidar; "front" renders only the front
    view (the others read black) and casts the lidar; "lidar" only casts the lidar; "none" is the
    state-only mode (no rendering, no rays). ``metric_source``: "segmentation" counts the
    target's pixels in a rendered front-camera mask (EVT-Bench's rule); "analytic" estimates the share
    from the target's projected silhouette and a few occlusion rays (for state-only runs).
    ``odometry_noise``: std of the multiplicative noise on each step's odometry increment.
    """

    camera: CameraConfig = field(default_factory=CameraConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    sensors: str = "all"
    observe_segmentation: bool = False
    metric_source: str = "segmentation"
    substeps: int = 4
    odometry_noise: float = 0.0

    def __post_init__(self) -> None:
        if self.sensors not in SENSOR_MODES:
            raise ValueError(f"sensors={self.sensors!r} is not one of {SENSOR_MODES}")
        if self.metric_source not in METRIC_SOURCES:
            raise ValueError(f"metric_source={self.metric_source!r} is not one of {METRIC_SOURCES}")
        if self.observe_segmentation and self.sensors != "all":
            raise ValueError("observe_segmentation=True needs sensors='all' (masks come from the rendered views)")
        if self.substeps < 1:
            raise ValueError(f"substeps={self.substeps} must be at least 1")
        if self.odometry_noise < 0:
            raise ValueError(f"odometry_noise={self.odometry_noise} must be non-negative")


@lru_cache(maxsize=16)
def _scene(seed: int, params) -> Scene:
    return generate_scene(seed, params)


class TrackingSim:
    """Runs one episode at a time; call :meth:`load` to start an episode."""

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config or SimConfig()
        self.world = World()
        self.cameras = camera_infos(self.config.camera)
        self._projection = projection_matrix(self.config.camera)
        self.episode: Episode | None = None
        self.scene: Scene | None = None
        self.walkers: list[Walker] = []
        self.robots: dict[str, RobotBase] = {}
        self.step_count = 0
        self.contacts: dict[str, set[str]] = {}
        self.trails: dict[str, list[np.ndarray]] = {}
        self.rng = np.random.default_rng(0)
        self._odometry: dict[str, np.ndarray] = {}
        self._people_grid: SearchGrid | None = None  # where people plan their legs
        self._last_front: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
        self._appearances: dict[str, dict] = {}

    # -- episode set-up ---------------------------------------------------------------------------
    def load(self, episode: Episode, seed: int | None = None) -> None:
        """Build the episode's scene and place everyone at their start; ``seed`` drives all randomness."""
        self.episode = episode
        self.rng = np.random.default_rng([episode.seed if seed is None else int(seed), 0x7EAC])
        self.scene = _scene(episode.scene_seed, episode.scene_params)
        self.world.build_scene(self.scene)
        self._people_grid = SearchGrid(self.scene.free_mask(PERSON_RADIUS + 0.05),
                                       keep_away_penalty(self.scene, PEOPLE_KEEP_AWAY))
        specs = [episode.target, *episode.distractors]
        seg_order = self.rng.permutation(len(specs))
        self.walkers = []
        for i, spec in enumerate(specs):
            name = "target" if i == 0 else f"person_{i}"
            walker = self._walker(name, spec, loop=i > 0)
            self.world.add_person(name, spec.appearance, int(seg_order[i]))
            self.walkers.append(walker)
        self.robots = {TRACKER: RobotBase(TRACKER, np.array(episode.tracker_start, dtype=float))}
        if episode.opponent is not None:
            self.robots[OPPONENT] = RobotBase(OPPONENT, np.array(episode.opponent.start, dtype=float))
        for name, robot in self.robots.items():
            self._check_start(name, robot.pose[:2], robot.radius)
        for index, name in enumerate(self.robots):
            self.world.add_robot(name, ROBOT_COLOURS[name], index)
        self.step_count = 0
        self.contacts = {name: set() for name in self.robots}
        self._odometry = {name: np.zeros(3) for name in self.robots}
        self._appearances = {w.name: w.appearance.to_dict() for w in self.walkers}
        self.trails = {w.name: [w.position.copy()] for w in self.walkers}
        self.trails.update({name: [r.pose[:2].copy()] for name, r in self.robots.items()})
        self._last_front = {}
        self._sync_world()

    def _check_start(self, name: str, xy: np.ndarray, radius: float) -> None:
        """Raise ``ValueError`` naming the episode if a robot would start outside its scene or in a wall."""
        width, height = self.scene.size
        if not (radius <= xy[0] <= width - radius and radius <= xy[1] <= height - radius):
            raise ValueError(f"episode {self.episode.episode_id}: the {name} starts at {xy.tolist()}, outside its "
                             f"{width:.1f} x {height:.1f} m scene")
        if self.scene.touching(xy, radius) is not None:
            raise ValueError(f"episode {self.episode.episode_id}: the {name} starts at {xy.tolist()}, inside a wall "
                             "or furniture")

    def _walker(self, name: str, spec: PersonSpec, loop: bool) -> Walker:
        walker = Walker(name, spec.appearance, np.array(spec.start[:2], dtype=float), float(spec.start[2]),
                        np.array(spec.route, dtype=float), float(spec.speed), spec.wait_steps, loop=loop)
        if not walker.plan_leg(self.scene, self._people_grid):
            raise ValueError(f"episode {self.episode.episode_id}: {name}'s route is unreachable in its scene")
        return walker

    # -- stepping -------------------------------------------------------------------------------
    @property
    def target(self) -> Walker:
        return self.walkers[0]

    def step(self, actions: dict[str, np.ndarray]) -> None:
        """Advance one control step: robots move under ``actions`` (robot name -> (3,) normalised), then people."""
        for name, robot in self.robots.items():
            action = np.asarray(actions.get(name, np.zeros(3)), dtype=float)
            before = robot.pose.copy()
            self.contacts[name] = robot.step(action, CONTROL_DT, self.config.substeps,
                                             lambda xy, me=name: self._robot_contact(me, xy))
            self._advance_odometry(name, before, robot.pose)
        self._share_robot_contacts()
        bodies = [(w.position, w.radius, w is self.target) for w in self.walkers]
        bodies += [(r.pose[:2], r.radius, False) for r in self.robots.values()]
        for i, walker in enumerate(self.walkers):
            others = bodies[:i] + bodies[i + 1:]
            walker.step(CONTROL_DT, self.scene, self._people_grid, others)
            bodies[i] = (walker.position, walker.radius, walker is self.target)
        self.step_count += 1
        for walker in self.walkers:
            self.trails[walker.name].append(walker.position.copy())
        for name, robot in self.robots.items():
            self.trails[name].append(robot.pose[:2].copy())
        self._last_front = {}
        self._sync_world()

    def _share_robot_contacts(self) -> None:
        """A robot that drove into another one touched it: the other robot's contacts get ``"robot"`` too (the
        robots move one after the other, and each records only what its own move met)."""
        for name, robot in self.robots.items():
            if "robot" not in self.contacts.get(name, ()):
                continue
            others = [(math.hypot(*(other.pose[:2] - robot.pose[:2])), other_name)
                      for other_name, other in self.robots.items() if other_name != name]
            if others:
                self.contacts.setdefault(min(others)[1], set()).add("robot")

    def _robot_contact(self, me: str, xy: np.ndarray) -> str | None:
        radius = self.robots[me].radius
        x, y = float(xy[0]), float(xy[1])
        for walker in self.walkers:
            if math.hypot(walker.position[0] - x, walker.position[1] - y) < radius + walker.radius:
                return "person"
        for name, other in self.robots.items():
            if name != me and math.hypot(other.pose[0] - x, other.pose[1] - y) < radius + other.radius:
                return "robot"
        index = self.scene.touching(xy, radius)
        if index is None:
            return None
        return "wall" if self.scene.blocks[index].kind == "wall" else "furniture"

    def _advance_odometry(self, name: str, before: np.ndarray, after: np.ndarray) -> None:
        increment = relative_pose(after, before)
        if self.config.odometry_noise > 0:
            increment = increment * (1 + self.config.odometry_noise * self.rng.standard_normal(3))
        odo = self._odometry[name]
        xy = odo[:2] + rotation(float(odo[2])) @ increment[:2]
        self._odometry[name] = np.array([xy[0], xy[1], wrap_angle(float(odo[2]) + float(increment[2]))])

    def _sync_world(self) -> None:
        for walker in self.walkers:
            self.world.set_pose(walker.name, walker.position[0], walker.position[1], walker.yaw)
        for name, robot in self.robots.items():
            self.world.set_pose(name, *robot.pose)

    # -- sensing --------------------------------------------------------------------------------
    def render_views(self, robot: str, views: tuple[str, ...] = VIEWS, segmentation: tuple[str, ...] = ()
                     ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """RGB images of ``views`` and masks of the views in ``segmentation``, seen from ``robot`` with its
        own body hidden."""
        pose = self.robots[robot].pose
        self.world.set_pose(robot, -100.0, -100.0, 0.0)
        images, masks = {}, {}
        cam = self.config.camera
        try:
            for view in views:
                rgb, mask = self.world.render(view_matrix(pose, view, cam), self._projection, cam.width, cam.height,
                                              view in segmentation)
                images[view] = rgb
                if mask is not None:
                    masks[view] = mask
        finally:
            self.world.set_pose(robot, *pose)
        return images, masks

    def lidar(self, robot: str) -> np.ndarray:
        """Ranges (rays,) in metres from the robot's centre; ``max_range`` where nothing is hit."""
        lidar = self.config.lidar
        starts, ends = lidar_rays(self.robots[robot].pose, lidar)
        fractions, _ = self.world.ray_cast(starts, ends)
        return (lidar.min_range + fractions * (lidar.max_range - lidar.min_range)).astype(np.float32)

    def observe(self, robot: str) -> tuple[dict[str, np.ndarray | str], dict[str, np.ndarray]]:
        """The robot's observation dict (see :meth:`comatrack.contract.Observation.from_dict`) and the
        segmentation masks rendered with it (view -> mask; empty if none)."""
        cfg = self.config
        cam = cfg.camera
        obs: dict[str, np.ndarray | str] = {}
        masks: dict[str, np.ndarray] = {}
        if cfg.sensors in ("all", "front"):
            views = VIEWS if cfg.sensors == "all" else ("front",)
            images, masks = self.render_views(robot, views, VIEWS if cfg.observe_segmentation else ("front",))
            black = np.zeros((cam.height, cam.width, 3), dtype=np.uint8)
            obs["rgb"] = np.stack([images.get(v, black) for v in VIEWS])
            self._last_front[robot] = (images["front"], masks["front"])
        else:
            obs["rgb"] = np.zeros((4, cam.height, cam.width, 3), dtype=np.uint8)
        if cfg.sensors in ("all", "front", "lidar"):
            obs["lidar"] = self.lidar(robot)
        else:
            obs["lidar"] = np.full(cfg.lidar.rays, cfg.lidar.max_range, dtype=np.float32)
        obs["lidar_angles"] = cfg.lidar.angles.astype(np.float32)
        obs["lidar_max_range"] = np.array([cfg.lidar.max_range], dtype=np.float32)
        obs["odometry"] = self._odometry[robot].copy()
        obs["intrinsics"] = np.stack([self.cameras[v].intrinsics for v in VIEWS])
        obs["extrinsics"] = np.stack([self.cameras[v].extrinsics for v in VIEWS])
        obs["image_size"] = np.array([cam.width, cam.height], dtype=np.int64)
        obs["instruction"] = self.episode.instruction
        if cfg.observe_segmentation:
            obs["segmentation"] = np.stack([masks[v] for v in VIEWS]).astype(np.int32)
        return obs, masks

    def front_mask(self, robot: str = TRACKER) -> np.ndarray:
        """The front camera's segmentation mask (H, W) from ``robot`` (rendered once per step)."""
        cached = self._last_front.get(robot)
        if cached is None or cached[1] is None:
            images, masks = self.render_views(robot, ("front",), segmentation=("front",))
            cached = (images["front"], masks["front"])
            self._last_front[robot] = cached
        return cached[1]

    def target_pixel_fraction(self, robot: str = TRACKER) -> float:
        """The target's share of the front image of ``robot`` (see ``SimConfig.metric_source``)."""
        if self.config.metric_source == "segmentation":
            mask = self.front_mask(robot)
            return float(np.count_nonzero(mask == self.target_seg_id)) / mask.size
        return self._analytic_fraction(robot)

    def _analytic_fraction(self, robot: str) -> float:
        """The target's silhouette box in the front image (a cylinder 1.2x its radius wide), times a fill
        factor of 0.55 and the share of four rays (feet to head) that reach it unblocked."""
        target, pose = self.target, self.robots[robot].pose
        cam = self.cameras["front"]  # at the robot's centre, looking along its x axis (see sensors.py)
        f, cx, cy = cam.intrinsics[0, 0], cam.intrinsics[0, 2], cam.intrinsics[1, 2]
        mount = float(cam.position[2])
        c, s_ = math.cos(pose[2]), math.sin(pose[2])
        dx, dy = target.position[0] - pose[0], target.position[1] - pose[1]
        ahead, left = c * dx + s_ * dy, -s_ * dx + c * dy
        if ahead <= 0.1:
            return 0.0
        half = target.radius * 1.2 / math.hypot(ahead, left)
        forwards = (ahead - left * half, ahead + left * half)  # the silhouette's two edges, each (ahead, left)
        lefts = (left + ahead * half, left - ahead * half)
        if min(forwards) <= 0.05:
            return 0.0
        us = [cx - f * lf / fw for fw, lf in zip(forwards, lefts)]
        height = target.appearance.height
        vs = [cy + f * (mount - z) / fw for fw in forwards for z in (0.0, height)]
        u0, u1 = max(min(us), 0.0), min(max(us), cam.width)
        v0, v1 = max(min(vs), 0.0), min(max(vs), cam.height)
        area = max(u1 - u0, 0.0) * max(v1 - v0, 0.0) / (cam.width * cam.height) * 0.55
        if area <= 0:
            return 0.0
        eye = np.array([pose[0], pose[1], mount])
        heights = np.linspace(0.15, height - 0.1, 4)
        ends = np.column_stack([np.repeat(target.position[None], len(heights), 0), heights])
        _, hits = self.world.ray_cast(np.repeat(eye[None], len(heights), 0), ends + (ends - eye) * 0.05)
        visible = float(np.mean(hits == self.world.bodies["target"]))
        return float(area * visible)

    @property
    def target_seg_id(self) -> int:
        return self.world.segmentation_value("target")

    def distance(self, robot: str = TRACKER) -> float:
        """Straight-line distance (m) between the robot's base and the target's."""
        return float(np.hypot(*(self.robots[robot].pose[:2] - self.target.position)))

    def step_record(self, robot: str = TRACKER) -> StepRecord:
        """The metric record of the current step for ``robot``."""
        contacts = self.contacts.get(robot, set())
        return StepRecord(distance=self.distance(robot), target_pixel_fraction=self.target_pixel_fraction(robot),
                          target_stopped=self.target.stopped, robot_contact="robot" in contacts,
                          scene_contact=bool(contacts & {"wall", "furniture"}))

    def privileged(self, robot: str = TRACKER) -> dict[str, object]:
        """True state for ``info``: poses, people, the target's segmentation value and contacts."""
        people = [{"name": w.name, "seg_id": self.world.segmentation_value(w.name), "position": w.position.copy(),
                   "yaw": w.yaw, "velocity": w.velocity.copy(), "appearance": self._appearances[w.name],
                   "is_target": w is self.target} for w in self.walkers]
        info: dict[str, object] = {
            "robot_pose": self.robots[robot].pose.copy(),
            "robot_velocity": self.robots[robot].velocity.copy(),
            "target_pose": np.r_[self.target.position, self.target.yaw],
            "target_velocity": self.target.velocity.copy(),
            "target_seg_id": self.target_seg_id,
            "target_stopped": self.target.stopped,
            "people": people,
            "contacts": sorted(self.contacts.get(robot, set())),
            "step": self.step_count,
        }
        other = OPPONENT if robot == TRACKER else TRACKER
        if other in self.robots:
            info["other_robot_pose"] = self.robots[other].pose.copy()
        return info

    def close(self) -> None:
        self.world.close()


__all__ = ["TrackingSim", "SimConfig", "TRACKER", "OPPONENT"]
