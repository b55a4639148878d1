"""Frozen configuration dataclasses of the memory stage; invalid values raise ``ValueError`` naming the field."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from comatrack.contract import CONTROL_DT
from comatrack.registry import is_finite_number as _finite
from comatrack.registry import is_integer

SELECTIONS: tuple[str, ...] = ("auto", "grounding", "first_in_view")
"""How the target is locked: ``grounding`` (described instruction: highest grounder score), ``first_in_view``
(generic "first person in your line of sight": the person nearest the front camera axis), ``auto`` (grounding
as soon as the grounder's scores of one step differ, else first-in-view)."""


def _positive(cfg: object, *names: str) -> None:
    for name in names:
        if not (_finite(getattr(cfg, name)) and getattr(cfg, name) > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {getattr(cfg, name)!r}")


def _non_negative(cfg: object, *names: str) -> None:
    for name in names:
        if not (_finite(getattr(cfg, name)) and getattr(cfg, name) >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {getattr(cfg, name)!r}")


def _unit(cfg: object, *names: str, open_low: bool = False) -> None:
    for name in names:
        value = getattr(cfg, name)
        if not (_finite(value) and ((0 < value <= 1) if open_low else (0 <= value <= 1))):
            raise ValueError(f"{name} must be in {'(0' if open_low else '[0'}, 1], got {value!r}")


def _integers(cfg: object, *names: str, minimum: int = 1) -> None:
    """Require integers >= ``minimum``; a numpy integer is stored as a Python one (counts and sizes)."""
    for name in names:
        value = getattr(cfg, name)
        if not is_integer(value) or value < minimum:
            raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
        object.__setattr__(cfg, name, int(value))


@dataclass(frozen=True)
class KalmanMemoryConfig:
    """Parameters of the ``kalman`` memory. Steps are control steps of ``dt`` seconds."""

    dt: float = CONTROL_DT
    """Time between updates (s)."""
    process_noise: float = 0.3
    """Spectral density q of the white-noise acceleration of the constant-velocity model (m^2/s^3);
    Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]] per axis."""
    measurement_std: float = 0.15
    """Floor-position noise (m, 1 sigma) used when a detection carries no ``floor_cov``."""
    min_measurement_std: float = 0.03
    """Noise floor (m) added in quadrature to every detection's covariance, so R is never singular."""
    initial_velocity_std: float = 1.0
    """Velocity uncertainty (m/s, 1 sigma) of a newborn track."""
    coast_velocity_decay: float = 0.99
    """Factor applied to the velocity per step while a track coasts (people slow down and stop)."""
    gate_chi2: float = 9.21
    """Mahalanobis gate on d^2 = y' S^-1 y (chi-square, 2 dof; 9.21 = 99 %)."""
    generic_appearance: bool = False
    """Use appearance in association under a generic instruction too (AT: the others are clones of the
    target, so an embedder's differences between them are noise; off by default)."""
    appearance_weight: float = 0.5
    """Weight lambda of appearance in the cost (1 - lambda) (d^2 + log det S)/gate + lambda d_app/appearance_gate."""
    birth_density: float = 0.05
    """Density (1/m^2) of a person newly appearing (or a false floor point) near a track: a detection may
    only match a track whose predicted likelihood N(z; Hx, S) beats it (0: chi-square gate only)."""
    appearance_gate: float = 0.35
    """Largest cosine distance 1 - max_k <g_k, e> to a track's gallery that may match."""
    ambiguity_d2: float = 8.0
    """A match whose swap with another track costs less than this much more (in d^2 + log det S units,
    summed over the steps held so far) is ambiguous: both tracks coast instead of updating (two look-alikes
    crossing, or one hiding the other) until the evidence separates them."""
    ambiguity_hold: int = 16
    """Most consecutive steps a track may be held back as ambiguous before it commits (0: never hold). The
    `cnn` detector's floor points are noisier than the oracle's, so a crossing takes longer to separate:
    with 16 instead of 8, AT replays (40 expert-driven episodes each, steps on the target) went 78.8 ->
    80.4 % (val `cnn`) and 69.7 -> 72.4 % (train `cnn`), val and train `oracle` and both DT val
    recordings stayed the same (90.8, 85.2, 95.3, 94.1 %); 12-20 also gained on both `cnn` recordings."""
    ambiguity_max_unseen: int = 3
    """Only tracks seen within this many steps can make a match ambiguous (a held track also beyond it, but
    only the match of a track held with it)."""
    cascade: bool = True
    """Match confirmed tracks in order of steps unseen (DeepSORT's matching cascade) instead of all at once."""
    rescue_distance: float = 0.5
    """With ``cascade``: a track seen within ``rescue_max_unseen`` steps and left unmatched takes a free
    detection within this distance (m) of its prediction, even outside the gate (not one that looks
    different, see ``rescue_appearance_gate``), before longer-coasting tracks are matched (0: off)."""
    rescue_bearing: float = 0.1
    """A rescue also takes a free detection within this bearing (rad, seen from the robot) of the track and
    within ``rescue_range`` times its range (floor points err mostly in range; 0: distance only)."""
    rescue_range: float = 0.5
    """Largest range error (fraction of the track's range) of a bearing rescue."""
    rescue_appearance_gate: float = 0.35
    """A rescue takes no detection whose appearance distance to the track exceeds this, where appearance is
    used (described instructions; 0: appearance never vetoes a rescue). Replays of 40 expert-driven DT val
    episodes, `cnn` perception: steps on the target 88.7 -> 94.1 %, identity switches per episode 3.12 ->
    1.52; the rescue had been taking people who look nothing alike (cosine distance up to 1.1). It needs
    an embedder whose distances hold up when a body is partly hidden: with `hsv` it also refuses the
    target's own thrown floor points (DT val, `oracle` detector: 96.8 -> 95.3 %), so the `classical` and
    `oracle` presets turn it off. Robot tracks never apply it (see :meth:`for_robots`)."""
    rescue_max_unseen: int = 1
    """Steps unseen up to which a track can be rescued (see ``rescue_distance``)."""
    robust_d2: float = 4.0
    """A match with d^2 above this updates with R scaled by d^2 / robust_d2, so one thrown floor point does
    not drag the track and its velocity (heavy-tailed floor noise)."""
    gallery_size: int = 30
    """Embeddings kept per track for re-identification."""
    reid_speed: float = 1.5
    """Walking speed (m/s) bounding how far from its prediction a coasting track can reappear for appearance
    re-id: radius reid_speed * steps unseen * dt + 3 sigma of the detection."""
    reid_appearance_gate: float = 0.15
    """Cosine distance under which an out-of-gate detection re-identifies a coasting track (described
    instructions only: clones make appearance meaningless)."""
    n_init: int = 3
    """Consecutive hits that confirm a tentative track."""
    max_age: int = 30
    """Coasting steps after which a track is deleted."""
    target_max_age: int = 80
    """Coasting steps after which the locked target's track is deleted and the lock released."""
    opponent_max_age: int = 10
    """Coasting steps after which a robot track (the opponent's included) is deleted. Held as long as the
    target's (80 steps) at the walkers' velocity decay, the coasting opponent belief drifted metres from
    the robot (duel-competitive val, oracle perception: median error 2-6 m on coasting steps with the
    opponent within 1.5 m), and the stale track kept a fresh detection from starting a new one. Without a
    belief the safety filter still keeps clear of the robot's lidar returns."""
    opponent_velocity_decay: float = 0.8
    """``coast_velocity_decay`` of robot tracks: an agent that turns and brakes, not a walker."""
    opponent_process_noise: float = 0.3
    """``process_noise`` of robot tracks (m^2/s^3). At 3.0 the opponent's belief lags its detections less
    (duel-competitive val, robots within 1.5 m, oracle perception: error p50 / p90 0.054 / 0.153 m at 0.3,
    0.033 / 0.109 m at 3.0) and duel-competitive robot contact fell (test: oracle 7 -> 0, learned 4 -> 1),
    but learned SR fell on duel-random (86 -> 75) and duel-static (80 -> 75), so the default is the
    walkers' value."""
    opponent_n_init: int = 3
    """``n_init`` of robot tracks: consecutive hits before a robot is reported as the opponent belief (the
    safety filter keeps clear of the opponent only once it is reported)."""
    merge_distance: float = 0.35
    """Detections of one label in different views closer than this (m) are fused (overlapping cameras)."""
    lock_settle: int = 5
    """Steps at the episode start during which a first-in-view lock may still move to a track born in them
    with a smaller bearing at birth (the first-in-view person may be missed in the very first frame)."""
    window: int = 10
    """Number k of past target beliefs returned in ``MemoryOutput.window``."""
    selection: str = "auto"
    """Target-lock rule, one of ``SELECTIONS``; ``reset(selection=...)`` overrides it per episode."""
    grounding_tie_tol: float = 1e-3
    """Grounder scores of one step that spread less than this are a tie (generic instruction)."""
    grounding_margin: float = 0.1
    """Score difference that counts as clear grounding evidence (scales confidence and switching)."""
    grounding_rate: float = 0.2
    """EMA rate of each track's grounding score."""
    confidence_rate: float = 0.15
    """EMA rate with which identity confidence follows the per-step evidence."""
    coast_confidence_decay: float = 0.98
    """Factor on identity confidence per step the target is unseen."""
    ambiguity_penalty: float = 0.15
    """Largest per-step loss of confidence when a look-alike lies inside the target's gate."""
    reacquire_newcomers_only: bool = True
    """Generic instruction, the locked track deleted: re-acquire only a newcomer, a track born (or resumed, see
    ``resume_gap``) after the target was last seen (someone tracked while the target was seen cannot be it);
    until one appears there is no lock."""
    reacquire_threshold: float = 0.35
    """Identity confidence under which the lock may be re-acquired."""
    resume_gap: int = 10
    """A track matched again after coasting more than this many steps counts as a newcomer from then on, like
    a track born then (for re-acquiring a generic lock): its detections may be someone else's."""
    release_unseen: int = 20
    """Generic instruction: once the locked track has been unseen this many steps, the lock moves to a visible
    confirmed newcomer (born or resumed after the target was last seen) that began within walking reach of
    where the target was last seen (``reid_speed`` times the time between, plus ``release_margin``), instead
    of holding a coasting prediction until ``target_max_age`` (0: only then). A target that comes back off
    its prediction (it turned while hidden) starts a new track; without this the lock stayed on the stale
    one."""
    release_margin: float = 0.3
    """Floor-point error (m) allowed on top of the walking reach of ``release_unseen``."""
    grounded_release_unseen: int = 10
    """Described instruction: once the locked track has been unseen this many steps, the lock moves to the
    best-grounded visible confirmed newcomer (born or resumed since the target was last seen) whose grounding
    EMA is within ``grounding_margin`` of the lock's and beats every other visible track's by it (0: only the
    confidence-based switch and the deletion re-acquire). The target back on a new track scores like the
    stale lock, so the confidence-based switch, which needs a margin over the lock, never took it (DT val,
    ``learned``: the lock coasted 50 steps while the target, detected behind the robot, scored 0.95)."""
    gait_window: int = 10
    """Generic instruction: steps over which the locked track's walking speed is measured for the gait
    check (0: off). The clones of AT look alike but walk at their own speeds; when the locked track is
    matched again after a gap or held at a crossing, a track that then walks at another speed than the
    target's is a clone, and the lock moves to the track that walks like the target (see
    :meth:`TargetSelector._gait`). Replays of expert-driven AT episodes, steps on the target: val
    `oracle` (40) 88.6 -> 90.8 %, train `oracle` 80.9 -> 85.2 % (episodes 0-39) and 79.3 -> 85.1 %
    (40-99), val `cnn` 76.7 -> 78.8 %, train `cnn` 69.2 -> 69.7 %."""
    gait_trail: int = 30
    """Matched floor points each track keeps for its walking speed (more than ``gait_window``)."""
    gait_margin: float = 0.3
    """Walking-speed difference (m/s) that tells the target from a clone."""
    gait_min_gap: int = 3
    """Steps unseen after which the locked track's next match opens a gait check."""
    gait_probation: int = 40
    """Steps after that match during which a gait mismatch can move the lock."""
    gait_candidate_span: int = 5
    """Steps a newcomer must have been tracked before its walking speed counts."""
    gait_rate: float = 0.2
    """EMA rate of the target's walking speed towards a faster measurement."""
    gait_decay: float = 0.01
    """EMA rate towards a slower one: a walker slowed by the people ahead keeps its own pace in mind (the
    estimate follows the target's unhindered speed, not its slowest stretch)."""
    gait_moving: float = 0.25
    """Speed (m/s) under which a track is standing: its speed says nothing about who it is."""

    def __post_init__(self) -> None:
        _positive(self, "dt", "process_noise", "measurement_std", "initial_velocity_std", "gate_chi2",
                  "appearance_gate", "reid_speed", "grounding_margin", "ambiguity_d2", "robust_d2",
                  "opponent_process_noise", "gait_margin")
        _non_negative(self, "min_measurement_std", "merge_distance", "grounding_tie_tol", "reid_appearance_gate",
                      "rescue_distance", "rescue_bearing", "rescue_range", "birth_density", "release_margin",
                      "rescue_appearance_gate", "gait_moving")
        _unit(self, "appearance_weight", "ambiguity_penalty", "reacquire_threshold")
        _unit(self, "coast_velocity_decay", "opponent_velocity_decay", "grounding_rate", "confidence_rate",
              "coast_confidence_decay", "gait_rate", "gait_decay", open_low=True)
        _integers(self, "gallery_size", "n_init", "max_age", "target_max_age", "opponent_max_age", "window",
                  "opponent_n_init")
        _integers(self, "ambiguity_hold", "lock_settle", "resume_gap", "release_unseen", "grounded_release_unseen",
                  minimum=0)
        _integers(self, "ambiguity_max_unseen", "rescue_max_unseen", "gait_trail", "gait_candidate_span")
        _integers(self, "gait_window", "gait_min_gap", "gait_probation", minimum=0)
        if self.gait_trail <= self.gait_window:
            raise ValueError(f"gait_trail ({self.gait_trail}) must exceed gait_window ({self.gait_window})")
        for name in ("generic_appearance", "cascade", "reacquire_newcomers_only"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {', '.join(SELECTIONS)}, got {self.selection!r}")

    def for_robots(self) -> "KalmanMemoryConfig":
        """The config robot tracks run with: ``opponent_max_age`` for every robot track (the opponent's
        too: it is not held like the locked target), ``opponent_velocity_decay`` while coasting,
        ``opponent_n_init`` hits to confirm and ``opponent_process_noise``; appearance never vetoes a
        robot's rescue (the robots look alike, and one looks different from every side); and robot tracks are
        never held at a near-tie (``ambiguity_hold`` 0): two confirmed tracks of the one opponent, born of a
        duplicate detection, would otherwise coast it while it drives into us (duel-competitive test episodes
        36, 56 and 80)."""
        return replace(self, max_age=self.opponent_max_age, target_max_age=self.opponent_max_age,
                       coast_velocity_decay=self.opponent_velocity_decay, n_init=self.opponent_n_init,
                       process_noise=self.opponent_process_noise, rescue_appearance_gate=0.0, ambiguity_hold=0)


@dataclass(frozen=True)
class NoneMemoryConfig:
    """Parameters of the ``none`` baseline (no persistence: the best-scoring detection of each step)."""

    measurement_std: float = 0.15
    """Floor-position noise (m) reported when a detection carries no ``floor_cov``."""
    velocity_std: float = 2.0
    """Velocity uncertainty (m/s) reported in the belief covariance (velocity is unknown, reported 0)."""
    grounding_tie_tol: float = 1e-3
    """Scores closer than this to the best are a tie, broken by the smallest bearing (first in view)."""
    window: int = 10
    """Number k of past beliefs returned in ``MemoryOutput.window``."""

    def __post_init__(self) -> None:
        _positive(self, "measurement_std", "velocity_std")
        _non_negative(self, "grounding_tie_tol")
        _integers(self, "window")


def config_fields(cls: type) -> tuple[str, ...]:
    """Names of a config dataclass's fields (for CLIs and docs)."""
    return tuple(f.name for f in fields(cls))
