"""The condition vector a learned proposer sees: :func:`encode_condition` of a :class:`ProposerInput`.

Layout (``D = condition_dim(config)``), all in the robot frame at the current step:

* target window, ``window`` slots, oldest first, the newest in the last slot; fewer beliefs are
  left-padded with empty slots. Per slot (``BELIEF_FEATURES = 10``): ``valid`` (1/0), position (2, m),
  velocity (2, m/s), position std (2, m; sqrt of the covariance diagonal), ``visible`` (1/0),
  ``steps_since_seen / max_steps_since_seen`` clipped to 1, ``identity_confidence``;
* opponent (``OPPONENT_FEATURES = 8``): ``present``, position (2), velocity (2), position std (2), radius (m);
* lidar: ``lidar_bins`` equal sectors covering (-pi, pi] (sector ``i`` starts at ``-pi + i * 2 pi / bins``),
  each the smallest range in the sector divided by ``lidar_max_range`` (1 = free; empty sector = 1;
  non-finite ranges count as no return).

The function is strict (``ValueError`` with the offending field) so bad data never trains a model
silently; :func:`check_inputs` reports the same problems without raising, for proposers that must keep
an episode going.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from comatrack.contract import OpponentBelief, ProposerInput, TargetBelief
from comatrack.planning import _checks

BELIEF_FEATURES = 10
OPPONENT_FEATURES = 8


@dataclass(frozen=True)
class ConditionConfig:
    """Shape of the condition vector."""

    window: int = 8
    """Target beliefs kept (the newest ``window``)."""
    lidar_bins: int = 36
    """Angular sectors the lidar scan is reduced to."""
    max_steps_since_seen: int = 30
    """Steps-since-seen that maps to 1."""

    def __post_init__(self) -> None:
        _checks.positive_int("window", self.window)
        _checks.positive_int("lidar_bins", self.lidar_bins)
        _checks.positive_int("max_steps_since_seen", self.max_steps_since_seen)


def condition_dim(config: ConditionConfig) -> int:
    """Length ``D`` of the condition vector."""
    return config.window * BELIEF_FEATURES + OPPONENT_FEATURES + config.lidar_bins


def _finite(name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} is not finite: {array.tolist()}")
    return array


def _std(cov: np.ndarray, name: str) -> np.ndarray:
    cov = _finite(name, cov)
    return np.sqrt(np.maximum(np.diag(cov.reshape(cov.shape[0], -1))[:2], 0.0))


def _belief_features(belief: TargetBelief, index: int, config: ConditionConfig) -> np.ndarray:
    name = f"window[{index}]"
    pos = _finite(f"{name}.position", belief.position).reshape(2)
    vel = _finite(f"{name}.velocity", belief.velocity).reshape(2)
    std = _std(belief.covariance, f"{name}.covariance")
    conf = float(_finite(f"{name}.identity_confidence", belief.identity_confidence))
    seen = min(max(int(belief.steps_since_seen), 0) / config.max_steps_since_seen, 1.0)
    return np.concatenate([[1.0], pos, vel, std, [float(bool(belief.visible)), seen, conf]])


def _window_features(window: list[TargetBelief], first: int, config: ConditionConfig) -> np.ndarray:
    """Features (len(window), BELIEF_FEATURES) of consecutive beliefs, the first at window index ``first``:
    the rows of :func:`_belief_features`, from one array per field instead of a dozen small ones per
    belief. Fields of an unusual shape, or not finite, go through :func:`_belief_features`, which says
    which one is wrong."""
    n = len(window)
    try:
        pos = np.array([b.position for b in window], dtype=float)
        vel = np.array([b.velocity for b in window], dtype=float)
        cov = np.array([b.covariance for b in window], dtype=float)
        conf = np.array([b.identity_confidence for b in window], dtype=float)
    except (ValueError, TypeError):  # ragged or not numeric
        pos = None
    if (pos is None or pos.shape != (n, 2) or vel.shape != (n, 2) or cov.shape not in ((n, 2, 2), (n, 4, 4))
            or conf.shape != (n,) or not (np.isfinite(pos).all() and np.isfinite(vel).all()
                                          and np.isfinite(cov).all() and np.isfinite(conf).all())):
        return np.array([_belief_features(b, first + i, config) for i, b in enumerate(window)]).reshape(n, -1)
    out = np.empty((n, BELIEF_FEATURES))
    out[:, 0] = 1.0
    out[:, 1:3], out[:, 3:5] = pos, vel
    out[:, 5:7] = np.sqrt(np.maximum(cov[:, [0, 1], [0, 1]], 0.0))
    out[:, 7] = [float(bool(b.visible)) for b in window]
    out[:, 8] = [min(max(int(b.steps_since_seen), 0) / config.max_steps_since_seen, 1.0) for b in window]
    out[:, 9] = conf
    return out


def _opponent_features(opponent: OpponentBelief | None) -> np.ndarray:
    if opponent is None:
        return np.zeros(OPPONENT_FEATURES)
    pos = _finite("opponent.position", opponent.position).reshape(2)
    vel = _finite("opponent.velocity", opponent.velocity).reshape(2)
    std = _std(opponent.covariance, "opponent.covariance")
    radius = _finite("opponent.radius", opponent.radius).reshape(1)
    return np.concatenate([[1.0], pos, vel, std, radius])


def lidar_sectors(ranges: np.ndarray, angles: np.ndarray, max_range: float, bins: int) -> np.ndarray:
    """Scan (N,) at angles (N,) rad -> (bins,) smallest range per sector / ``max_range`` in [0, 1]."""
    r = np.asarray(ranges, dtype=float).reshape(-1)
    a = np.asarray(angles, dtype=float).reshape(-1)
    if r.size == 0:
        raise ValueError("lidar is empty: the condition needs a scan")
    if r.shape != a.shape:
        raise ValueError(f"lidar ranges {r.shape} and lidar_angles {a.shape} differ in length")
    if not (np.isfinite(max_range) and max_range > 0):
        raise ValueError(f"lidar_max_range must be finite and > 0, got {max_range!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError("lidar_angles is not finite")
    r = np.where(np.isfinite(r), np.clip(r, 0.0, max_range), max_range) / max_range
    sector = np.floor((np.mod(a + np.pi, 2 * np.pi)) / (2 * np.pi) * bins).astype(int) % bins
    out = np.ones(bins)
    np.minimum.at(out, sector, r)
    return out


def encode_condition(inputs: ProposerInput, config: ConditionConfig = ConditionConfig()) -> np.ndarray:
    """Condition vector (D,) float32 of ``inputs``; raises ``ValueError`` naming the bad field."""
    window = list(inputs.window)[-config.window:]
    slots = np.zeros((config.window, BELIEF_FEATURES))
    offset = config.window - len(window)
    if window:
        slots[offset:] = _window_features(window, len(inputs.window) - len(window), config)
    lidar = lidar_sectors(inputs.lidar, inputs.lidar_angles, float(inputs.lidar_max_range), config.lidar_bins)
    return np.concatenate([slots.reshape(-1), _opponent_features(inputs.opponent), lidar]).astype(np.float32)


def check_inputs(inputs: ProposerInput, config: ConditionConfig = ConditionConfig()) -> str | None:
    """``None`` if :func:`encode_condition` accepts ``inputs``, else its error message."""
    try:
        encode_condition(inputs, config)
    except (ValueError, TypeError) as error:
        return str(error)
    return None
