"""The ``flow`` proposer: conditional flow matching over the five waypoints."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from comatrack.contract import ProposerInput
from comatrack.planning import _checks
from comatrack.planning.condition import ConditionConfig, condition_dim, encode_condition
from comatrack.planning.flow_model import FlowWaypointModel, load_checkpoint
from comatrack.planning.kinematics import hold_waypoints
from comatrack.planning.pursuit import PursuitConfig, PursuitProposer
from comatrack.registry import make_config, register

DEFAULT_CHECKPOINT = str(Path(__file__).resolve().parent / "data" / "flow_default.pt")
"""The shipped SFT checkpoint (see the README for the commands that reproduce it)."""


@dataclass(frozen=True)
class FlowProposerConfig:
    """Parameters of the flow proposer."""

    checkpoint: str | None = DEFAULT_CHECKPOINT
    """Path of a :func:`~comatrack.planning.flow_model.save_checkpoint` file (or pass ``model=``); defaults
    to the shipped checkpoint."""
    n_steps: int = 10
    """Euler steps from noise (t=0) to waypoints (t=1)."""
    seed: int = 0
    """Seed of the proposer's ``torch.Generator`` (reset by :meth:`FlowProposer.reset`)."""
    temperature: float = 0.0
    """Scale of the initial noise of :meth:`FlowProposer.propose`: 0 (default) integrates the flow from the
    noise mean, one deterministic plan per input, which drives better than random samples (STT val, 12
    episodes, classical perception: SR 58 vs 42 at 1); 1 samples the trained distribution.
    :meth:`FlowProposer.propose_stochastic` takes its own temperature (1 unless given; GRPO rollouts use 0)."""
    condition: ConditionConfig = field(default_factory=ConditionConfig)
    """Condition layout, used when the checkpoint does not carry one."""
    seek_sight: bool = True
    """While lidar walls hide the predicted target (its own body too, unless ``sight.body_sweep``),
    :meth:`FlowProposer.propose` returns the ``pursuit`` plan to a viewpoint
    (:meth:`~comatrack.planning.pursuit.PursuitProposer.sight_plan`) instead of a flow sample; with a
    clear view the plan is the flow's. :meth:`FlowProposer.propose_stochastic` never
    defers (GRPO trains the flow alone)."""
    sight: PursuitConfig = field(default_factory=lambda: PursuitConfig(follow_distance=2.25,
                                                                       opponent_follow_distance=None))
    """The pursuit parameters used with ``seek_sight`` (viewpoints ranked by closeness to 2.25 m, the
    distance the shipped checkpoint was tuned with)."""

    def __post_init__(self) -> None:
        _checks.positive_int("n_steps", self.n_steps)
        if not isinstance(self.seed, int):
            raise ValueError(f"seed must be an int, got {self.seed!r}")
        if not 0.0 <= self.temperature <= 2.0:
            raise ValueError(f"temperature must be in [0, 2], got {self.temperature!r}")
        if not isinstance(self.sight, PursuitConfig):
            raise ValueError(f"sight must be a PursuitConfig, got {type(self.sight).__name__}")


@dataclass(frozen=True)
class StochasticProposal:
    """A noisy sample for GRPO: ``waypoints`` (B, H, 3) numpy, ``chain`` (B, K+1, d) normalised torch,
    ``log_prob`` (B,) torch, ``conditions`` (B, D) torch (raw), ``noise_std`` the per-step std used."""

    waypoints: np.ndarray
    chain: torch.Tensor
    log_prob: torch.Tensor
    conditions: torch.Tensor
    noise_std: float


@register("proposer", "flow")
class FlowProposer:
    """``propose(inputs) -> (H, 3)`` by Euler-sampling the flow model conditioned on
    :func:`~comatrack.planning.condition.encode_condition`. Inputs that cannot be encoded (NaN belief,
    empty lidar, no target belief) give the stand-still plan and set ``last_error``; the same seed gives
    the same samples. With ``seek_sight`` (default) an input whose target walls hide gets pursuit's
    viewpoint plan; ``last_deferred`` (B,) says which inputs of the last batch did."""

    def __init__(self, config: FlowProposerConfig | None = None, model: FlowWaypointModel | None = None,
                 **overrides: Any) -> None:
        self.config = make_config(FlowProposerConfig, config, overrides)
        condition = self.config.condition
        if model is None:
            if self.config.checkpoint is None:
                raise ValueError("checkpoint must name a flow checkpoint when no model is given")
            model, stored = load_checkpoint(self.config.checkpoint)
            condition = stored or condition
        if model.config.cond_dim != condition_dim(condition):
            raise ValueError(f"condition layout gives {condition_dim(condition)} features, model expects "
                             f"{model.config.cond_dim}")
        self.model = model.eval()
        self.condition = condition
        self.last_error: str | None = None
        self.last_deferred = np.zeros(0, dtype=bool)
        self._sight = PursuitProposer(replace(self.config.sight, horizon=model.config.horizon)) \
            if self.config.seek_sight else None
        self._generator = torch.Generator().manual_seed(self.config.seed)

    def reset(self, seed: int | None = None) -> None:
        """Re-seed the sampler (``seed`` defaults to the config's)."""
        self._generator = torch.Generator().manual_seed(self.config.seed if seed is None else int(seed))
        self.last_error = None
        if self._sight is not None:
            self._sight.reset()  # its steps and whether an opponent was seen are per episode

    def encode(self, inputs: Sequence[ProposerInput]) -> torch.Tensor:
        """Conditions (B, D) of a batch of inputs (raises ``ValueError`` on bad input)."""
        return torch.as_tensor(np.stack([encode_condition(i, self.condition) for i in inputs]))

    def _encode_one(self, inputs: ProposerInput) -> tuple[np.ndarray | None, str | None]:
        """``(condition, None)``, or ``(None, why)`` for inputs a sample must not be drawn from."""
        if not inputs.window:
            return None, "no target belief in the window"
        try:
            return encode_condition(inputs, self.condition), None
        except (ValueError, TypeError) as error:
            return None, str(error)

    def propose(self, inputs: ProposerInput) -> np.ndarray:
        """Waypoints (H, 3) in the robot frame."""
        return self.propose_batch([inputs])[0]

    def propose_batch(self, inputs: Sequence[ProposerInput]) -> np.ndarray:
        """Waypoints (B, H, 3); unusable inputs get the stand-still plan (and set ``last_error``), inputs
        whose target walls hide get pursuit's viewpoint plan (with ``seek_sight``)."""
        out = np.zeros((len(inputs), self.model.config.horizon, 3))
        encoded = [self._encode_one(i) for i in inputs]
        self.last_error = next((why for _, why in encoded if why is not None), None)
        self.last_deferred = np.zeros(len(inputs), dtype=bool)
        good = []
        for k, (vec, _) in enumerate(encoded):
            plan = self._plan_instead(inputs[k], vec)
            if plan is None:
                good.append(k)
            else:
                out[k], self.last_deferred[k] = plan, vec is not None
        if good:
            conditions = torch.as_tensor(np.stack([encoded[k][0] for k in good]))
            samples = self.model.sample(conditions, self.config.n_steps, self._generator,
                                        temperature=self.config.temperature)[:, 0]
            out[good] = samples.numpy().astype(float)
        return out

    def fallback_plan(self, inputs: ProposerInput) -> np.ndarray | None:
        """The plan :meth:`propose` returns *instead of* a flow sample for ``inputs``: the stand-still plan
        when they cannot be encoded, pursuit's viewpoint plan when walls hide the target (``seek_sight``);
        ``None`` when the flow samples (what GRPO rollouts explore and train)."""
        return self._plan_instead(inputs, self._encode_one(inputs)[0])

    def _plan_instead(self, inputs: ProposerInput, condition: np.ndarray | None) -> np.ndarray | None:
        """The stand-still plan without a ``condition``, else the viewpoint plan or ``None``."""
        if condition is None:
            return hold_waypoints(self.model.config.horizon)
        return None if self._sight is None else self._sight.sight_plan(inputs)

    def propose_stochastic(self, inputs: Sequence[ProposerInput], noise_std: float,
                           temperature: float = 1.0) -> StochasticProposal:
        """Noisy Euler chains with their log-probabilities (see :mod:`~comatrack.planning.flow_matching`);
        ``temperature`` scales the initial noise (0: from the noise mean, like :meth:`propose` at the
        default temperature). Raises ``ValueError`` on unusable inputs (training code must not sample from
        garbage)."""
        encoded = [self._encode_one(i) for i in inputs]
        for _, why in encoded:
            if why is not None:
                raise ValueError(why)
        conditions = torch.as_tensor(np.stack([vec for vec, _ in encoded]))
        waypoints, chain, log_prob = self.model.sample_stochastic(conditions, self.config.n_steps, noise_std,
                                                                  self._generator, temperature=temperature)
        return StochasticProposal(waypoints.numpy().astype(float), chain, log_prob, conditions, float(noise_std))

    def log_prob(self, proposal: StochasticProposal, model: FlowWaypointModel | None = None) -> torch.Tensor:
        """Log-probability (B,) of a proposal's chains under ``model`` (default: this proposer's current
        weights); differentiable for the GRPO ratio."""
        return (model or self.model).log_prob(proposal.chain, proposal.conditions, proposal.noise_std)
