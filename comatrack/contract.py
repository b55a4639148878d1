"""The shared data contract: what flows between sim and the stages.

Every stage (perception, memory, planning) sees only these types, never the simulator, so the same
policy runs on a real robot's sensor stream. Conventions (DESIGN §2):

* units are metres, radians and seconds; angles are wrapped to (-pi, pi];
* world frame: x, y on the floor, z up; robot frame: origin on the floor under the base centre,
  x forward, y left, z up, theta counter-clockwise;
* camera frame (OpenCV): x right, y down, z along the optical axis;
* the policy runs at ``CONTROL_DT`` and re-plans ``N_WAYPOINTS`` waypoints spaced ``WAYPOINT_DT`` apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

VIEWS: tuple[str, ...] = ("front", "left", "rear", "right")
"""Camera names, in the order their yaw offsets 0, +pi/2, pi, -pi/2 (robot frame)."""

CONTROL_DT: float = 0.1
"""Policy/control step (s): 10 Hz."""

N_WAYPOINTS: int = 5
WAYPOINT_DT: float = 0.2
"""Waypoint ``k`` (1-based) is the pose planned ``k * WAYPOINT_DT`` seconds after the prediction."""

SUITES: tuple[str, ...] = ("stt", "dt", "at", "duel-static", "duel-random", "duel-competitive")
"""The benchmark suites (EVT-Bench's three, CoMaTrack-Bench's duels), as sim and the learning commands name them."""
SPLITS: tuple[str, ...] = ("train", "val", "test")

MAX_SPEED: tuple[float, float, float] = (2.0, 1.0, 2.0)
"""Robot-dog body-velocity limits ``(vx m/s, vy m/s, wz rad/s)``; a normalised action of 1 means this."""

MAX_ACCEL: tuple[float, float, float] = (4.0, 4.0, 8.0)
"""Acceleration limits ``(m/s^2, m/s^2, rad/s^2)`` applied by the simulated base."""

ROBOT_RADIUS: float = 0.3
"""Radius (m) of the disc that bounds a robot dog's footprint."""

SEG_BACKGROUND: int = 0
SEG_PERSON_BASE: int = 1000
SEG_ROBOT_BASE: int = 2000
"""Segmentation values: 0 for the scene, ``1000 + i`` for person ``i`` and ``2000 + j`` for robot ``j``.
Person indices are shuffled per episode, so a mask never reveals which person is the target."""


_INVERSES: dict[tuple[str, tuple[int, ...], bytes], np.ndarray] = {}


def _inverse_transposed(matrix: np.ndarray) -> np.ndarray:
    """``np.linalg.inv(matrix).T``, read-only, cached by the matrix's contents (a camera's intrinsics stay
    fixed within an episode, while each observation builds its own :class:`CameraInfo`)."""
    matrix = np.asarray(matrix)
    key = (matrix.dtype.str, matrix.shape, matrix.tobytes())
    found = _INVERSES.get(key)
    if found is None:
        if len(_INVERSES) >= 64:
            _INVERSES.clear()
        found = np.linalg.inv(matrix).T
        found.setflags(write=False)
        _INVERSES[key] = found
    return found


@dataclass(frozen=True)
class CameraInfo:
    """A pinhole camera rigidly mounted on the robot.

    ``intrinsics`` (3, 3): K in pixels. ``extrinsics`` (4, 4): the camera's pose in the robot frame,
    mapping camera-frame points (OpenCV axes) to robot-frame points: ``p_robot = T @ p_cam``.
    """

    name: str
    width: int
    height: int
    intrinsics: np.ndarray
    extrinsics: np.ndarray

    def project(self, points_robot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project robot-frame points (N, 3) to pixels (N, 2); also returns depth (N,) along the axis."""
        points = np.atleast_2d(np.asarray(points_robot, dtype=float))
        inverse = np.linalg.inv(self.extrinsics)
        cam = points @ inverse[:3, :3].T + inverse[:3, 3]
        depth = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (cam @ self.intrinsics.T)[:, :2] / depth[:, None]
        return uv, depth

    def pixel_rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit rays (N, 3) in the robot frame through pixels (N, 2)."""
        pixels = np.atleast_2d(np.asarray(pixels, dtype=float))
        homogeneous = np.column_stack([pixels, np.ones(len(pixels))])
        rays_cam = homogeneous @ _inverse_transposed(self.intrinsics)
        rays = rays_cam @ self.extrinsics[:3, :3].T
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    @property
    def position(self) -> np.ndarray:
        """Optical centre (3,) in the robot frame (m)."""
        return self.extrinsics[:3, 3]


@dataclass(frozen=True)
class Observation:
    """What the robot senses at one control step.

    ``images``: view name -> (H, W, 3) uint8 RGB; may be empty in state-only mode.
    ``lidar``: (N,) float ranges (m), ``lidar_angles``: (N,) ray directions (rad, robot frame);
    a ray that hits nothing reads ``lidar_max_range``.
    ``odometry``: (3,) pose (x, y, theta) in the odometry frame (drifts if noisy).
    ``segmentation``: view name -> (H, W) int32 body ids; privileged, present only when asked for.
    """

    images: Mapping[str, np.ndarray]
    lidar: np.ndarray
    lidar_angles: np.ndarray
    lidar_max_range: float
    odometry: np.ndarray
    cameras: Mapping[str, CameraInfo]
    instruction: str
    step: int = 0
    segmentation: Mapping[str, np.ndarray] | None = None

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], step: int = 0) -> "Observation":
        """Build from the env's observation dict.

        Keys: ``rgb`` (4, H, W, 3) uint8 in ``VIEWS`` order (or absent/empty in state-only mode),
        ``lidar`` (N,), ``lidar_angles`` (N,), ``lidar_max_range`` (1,), ``odometry`` (3,),
        ``intrinsics`` (4, 3, 3), ``extrinsics`` (4, 4, 4), ``image_size`` (2,) ``(width, height)``,
        ``instruction`` str, and optionally ``segmentation`` (4, H, W) int32.
        """
        missing = [key for key in ("lidar", "lidar_angles", "odometry", "intrinsics", "extrinsics", "instruction")
                   if key not in data]
        if missing:
            raise KeyError(f"observation dict lacks {', '.join(missing)}")
        width, height = (int(v) for v in np.asarray(data["image_size"]).ravel()[:2])
        cameras = {
            view: CameraInfo(view, width, height, np.asarray(data["intrinsics"][i], dtype=float),
                             np.asarray(data["extrinsics"][i], dtype=float))
            for i, view in enumerate(VIEWS)
        }
        rgb = data.get("rgb")
        seg = data.get("segmentation")
        for key, stack in (("rgb", rgb), ("segmentation", seg)):
            if stack is not None and len(stack) not in (0, len(VIEWS)):
                raise ValueError(f"observation {key} holds {len(stack)} views, expected {len(VIEWS)} ({', '.join(VIEWS)})")
        images = {} if rgb is None or len(rgb) == 0 else {view: rgb[i] for i, view in enumerate(VIEWS)}
        segmentation = None if seg is None or len(seg) == 0 else {view: seg[i] for i, view in enumerate(VIEWS)}
        return cls(
            images=images,
            lidar=np.asarray(data["lidar"], dtype=float),
            lidar_angles=np.asarray(data["lidar_angles"], dtype=float),
            lidar_max_range=float(np.asarray(data["lidar_max_range"]).ravel()[0]),
            odometry=np.asarray(data["odometry"], dtype=float),
            cameras=cameras,
            instruction=str(data["instruction"]),
            step=step,
            segmentation=segmentation,
        )


@dataclass(frozen=True)
class Detection:
    """One person or robot seen by the robot.

    ``box``: (4,) pixels ``(x0, y0, x1, y1)`` in ``view``. ``embedding``: (D,) L2-normalised appearance
    vector or ``None``. ``floor_xy``: (2,) floor point under the object in the robot frame (m) and
    ``floor_cov`` its (2, 2) covariance (m^2). ``extra`` holds anything a stage wants to pass on.
    """

    view: str
    box: np.ndarray
    score: float
    label: str = "person"
    embedding: np.ndarray | None = None
    floor_xy: np.ndarray | None = None
    floor_cov: np.ndarray | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TargetBelief:
    """Where the memory believes the target is, in the robot frame at the current step.

    ``position`` (2,) m, ``velocity`` (2,) m/s, ``covariance`` (4, 4) over (x, y, vx, vy).
    ``visible``: matched to a detection this step. ``steps_since_seen``: 0 when visible.
    ``identity_confidence`` in [0, 1]: how sure the memory is that this track is the target.
    """

    position: np.ndarray
    velocity: np.ndarray
    covariance: np.ndarray
    visible: bool
    steps_since_seen: int
    identity_confidence: float
    track_id: int = -1
    box: np.ndarray | None = None
    view: str | None = None


@dataclass(frozen=True)
class OpponentBelief:
    """Belief about the opponent robot in the robot frame; same units as :class:`TargetBelief`."""

    position: np.ndarray
    velocity: np.ndarray
    covariance: np.ndarray
    visible: bool
    steps_since_seen: int
    radius: float = ROBOT_RADIUS
    track_id: int = -1


@dataclass(frozen=True)
class MemoryOutput:
    """One memory update: the target and opponent beliefs (``None`` when unknown) and the last
    ``k`` target beliefs, oldest first (the proposer's history window)."""

    target: TargetBelief | None
    opponent: OpponentBelief | None
    window: tuple[TargetBelief, ...] = ()


@dataclass(frozen=True)
class ProposerInput:
    """Everything a waypoint proposer may condition on.

    ``lidar`` (N,) ranges (m) at ``lidar_angles`` (N,) rad; ``features`` holds optional extras
    (e.g. the target's box and image size for visual servoing).
    """

    window: tuple[TargetBelief, ...]
    opponent: OpponentBelief | None
    lidar: np.ndarray
    lidar_angles: np.ndarray
    lidar_max_range: float
    features: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RobotState:
    """The robot's own state as the policy knows it: body-frame velocity (3,) ``(vx, vy, wz)``."""

    velocity: np.ndarray


@dataclass(frozen=True)
class Obstacles:
    """What the safety filter must keep clear of: the opponent belief, obstacle points (M, 2) and the
    target belief (kept at a following distance, not merely clear of contact), in the robot frame (m)."""

    opponent: OpponentBelief | None
    points: np.ndarray
    target: TargetBelief | None = None


@dataclass(frozen=True)
class CertifiedPlan:
    """A velocity plan a safety filter vouches for.

    ``velocities`` (H, 3) body-frame ``(vx, vy, wz)`` per ``WAYPOINT_DT`` interval; ``waypoints`` (H, 3)
    the poses they reach (robot frame). ``success`` is False when a fallback produced the plan;
    ``correction`` is the size of the change to the proposal, ``slack`` the keep-out slack used (m),
    ``source`` names what produced it ("qp", "previous", "brake", "passthrough", ...).
    """

    velocities: np.ndarray
    waypoints: np.ndarray
    success: bool
    correction: float = 0.0
    slack: float = 0.0
    source: str = "passthrough"


@runtime_checkable
class Detector(Protocol):
    """Finds people and robots in an observation."""

    def detect(self, observation: Observation) -> list[Detection]: ...


@runtime_checkable
class Embedder(Protocol):
    """Adds an L2-normalised appearance embedding to each detection."""

    def embed(self, observation: Observation, detections: Sequence[Detection]) -> list[Detection]: ...


@runtime_checkable
class Grounder(Protocol):
    """Scores each detection against the instruction; higher means more likely the target."""

    def score(self, instruction: str, observation: Observation, detections: Sequence[Detection]) -> np.ndarray: ...


@runtime_checkable
class TargetMemory(Protocol):
    """Turns each step's detections into target and opponent beliefs."""

    def reset(self) -> None: ...

    def update(self, detections: Sequence[Detection], grounding: np.ndarray, odometry: np.ndarray) -> MemoryOutput: ...


@runtime_checkable
class WaypointProposer(Protocol):
    """Proposes ``N_WAYPOINTS`` waypoints (5, 3) ``(x, y, theta)`` in the robot frame."""

    def propose(self, inputs: ProposerInput) -> np.ndarray: ...


@runtime_checkable
class SafetyFilter(Protocol):
    """Certifies a waypoint proposal against obstacles; never raises inside an episode."""

    def certify(self, waypoints: np.ndarray, state: RobotState, obstacles: Obstacles) -> CertifiedPlan: ...


@runtime_checkable
class Controller(Protocol):
    """Turns a certified plan into the env's normalised action (3,) in [-1, 1]."""

    def command(self, plan: CertifiedPlan, state: RobotState) -> np.ndarray: ...
