"""The flow proposer's velocity network, its normaliser and checkpoints.

:class:`FlowWaypointModel` works in a normalised space: waypoints (H, 3) ``(x, y, theta)`` flattened to
``d = 3H`` and standardised with the training data's mean/std; conditions likewise. The normaliser is a
set of registered buffers, so it lives in the ``state_dict`` and travels with the weights. Checkpoints
hold only tensors and plain Python values: they load with ``torch.load(..., weights_only=True)``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from comatrack.contract import N_WAYPOINTS
from comatrack.planning import _checks
from comatrack.planning.condition import ConditionConfig
from comatrack.planning.flow_matching import chain_log_prob, chain_step_log_probs, stochastic_sample, time_grid

CHECKPOINT_FORMAT = "comatrack.flow_waypoints/1"


@dataclass(frozen=True)
class FlowModelConfig:
    """Architecture of the velocity network."""

    cond_dim: int
    """Condition length ``D`` (see :func:`~comatrack.planning.condition.condition_dim`)."""
    horizon: int = N_WAYPOINTS
    """Waypoints ``H`` per sample (``d = 3H``)."""
    hidden: int = 256
    """Width of the hidden layers."""
    depth: int = 3
    """Hidden layers."""
    time_features: int = 32
    """Sinusoidal time-embedding size (even)."""
    cond_features: int = 128
    """Condition-embedding size."""

    def __post_init__(self) -> None:
        for name in ("cond_dim", "horizon", "hidden", "depth", "time_features", "cond_features"):
            _checks.positive_int(name, getattr(self, name))
        if self.time_features % 2:
            raise ValueError(f"time_features must be even, got {self.time_features}")


def time_embedding(t: torch.Tensor, features: int) -> torch.Tensor:
    """Sinusoidal embedding (B, features) of times ``t`` (B,) in [0, 1]."""
    half = features // 2
    freqs = torch.exp(torch.linspace(0.0, math.log(1000.0), half, device=t.device))
    angles = t.reshape(-1, 1) * freqs[None, :]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=1)


class VelocityNet(nn.Module):
    """MLP ``v(x_t (B, d), t (B,), c (B, D)) -> (B, d)`` on normalised inputs."""

    def __init__(self, config: FlowModelConfig) -> None:
        super().__init__()
        self.config = config
        d = 3 * config.horizon
        self.cond_net = nn.Sequential(nn.Linear(config.cond_dim, config.cond_features), nn.SiLU())
        layers: list[nn.Module] = [nn.Linear(d + config.time_features + config.cond_features, config.hidden), nn.SiLU()]
        for _ in range(config.depth - 1):
            layers += [nn.Linear(config.hidden, config.hidden), nn.SiLU()]
        layers.append(nn.Linear(config.hidden, d))
        self.body = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        features = torch.cat([x, time_embedding(t, self.config.time_features), self.cond_net(cond)], dim=1)
        return self.body(features)

    @torch.no_grad()
    def integrate(self, x0: torch.Tensor, cond: torch.Tensor, n_steps: int) -> torch.Tensor:
        """``euler_sample(self, x0, cond, n_steps)`` (B, d), the same values, with the time and condition
        features of every step computed once instead of once per step, and the body's layers called as
        functions (at batch 1 the module calls cost more than the arithmetic: 1.0-1.2 -> 0.47 ms per sample
        of the shipped net, 10 steps, one core)."""
        grid = time_grid(n_steps, x0.device)
        times = time_embedding(grid, self.config.time_features)  # (K, time_features)
        conditions = self.cond_net(cond)
        linears = [(layer.weight, layer.bias) for layer in self.body if isinstance(layer, nn.Linear)]  # SiLU between
        h = 1.0 / n_steps
        x = x0
        for k in range(n_steps):
            y = torch.cat([x, times[k].expand(x.shape[0], -1), conditions], dim=1)
            for i, (weight, bias) in enumerate(linears):
                y = F.linear(y if i == 0 else F.silu(y), weight, bias)
            x = x + h * y
        return x


class FlowWaypointModel(nn.Module):
    """Velocity network plus the normaliser (buffers ``x_mean``, ``x_std`` (d,), ``c_mean``, ``c_std`` (D,))."""

    def __init__(self, config: FlowModelConfig) -> None:
        super().__init__()
        self.config = config
        d = 3 * config.horizon
        self.net = VelocityNet(config)
        self.register_buffer("x_mean", torch.zeros(d))
        self.register_buffer("x_std", torch.ones(d))
        self.register_buffer("c_mean", torch.zeros(config.cond_dim))
        self.register_buffer("c_std", torch.ones(config.cond_dim))

    # -- normaliser --------------------------------------------------------------------------------
    def fit_normalizer(self, conditions: torch.Tensor, waypoints: torch.Tensor, min_std: float = 1e-3) -> None:
        """Set mean/std from training conditions (N, D) and waypoints (N, H, 3); tiny stds become 1."""
        x = waypoints.reshape(len(waypoints), -1).float()
        c = conditions.float()
        for name, data in (("x", x), ("c", c)):
            mean, std = data.mean(dim=0), data.std(dim=0, unbiased=False)
            std = torch.where(std < min_std, torch.ones_like(std), std)
            getattr(self, f"{name}_mean").copy_(mean)
            getattr(self, f"{name}_std").copy_(std)

    def normalize_condition(self, conditions: torch.Tensor) -> torch.Tensor:
        return (conditions.float() - self.c_mean) / self.c_std

    def normalize_waypoints(self, waypoints: torch.Tensor) -> torch.Tensor:
        """(B, H, 3) -> normalised (B, d)."""
        return (waypoints.reshape(waypoints.shape[0], -1).float() - self.x_mean) / self.x_std

    def to_waypoints(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised (..., d) -> waypoints (..., H, 3) in metres/radians, theta wrapped to (-pi, pi]."""
        w = (x * self.x_std + self.x_mean).reshape(*x.shape[:-1], self.config.horizon, 3)
        theta = torch.remainder(np.pi - w[..., 2], 2 * np.pi)
        return torch.cat([w[..., :2], (np.pi - theta)[..., None]], dim=-1)

    # -- the velocity field and sampling -----------------------------------------------------------
    def forward(self, x: torch.Tensor, t: torch.Tensor, cond_normalized: torch.Tensor) -> torch.Tensor:
        """Velocity (B, d) at normalised ``x`` (B, d), time ``t`` (B,), normalised condition (B, D)."""
        return self.net(x, t, cond_normalized)

    def noise(self, batch: int, generator: torch.Generator | None) -> torch.Tensor:
        """``x_0 ~ N(0, I)`` (batch, d)."""
        return torch.randn(batch, 3 * self.config.horizon, generator=generator, device=self.x_mean.device)

    @torch.no_grad()
    def sample(self, conditions: torch.Tensor, n_steps: int = 10, generator: torch.Generator | None = None,
               n_samples: int = 1, temperature: float = 1.0) -> torch.Tensor:
        """Euler samples (B, n_samples, H, 3) for raw conditions (B, D); ``temperature`` scales the initial
        noise (1: the trained distribution, 0: the deterministic flow of the noise mean)."""
        cond = self.normalize_condition(conditions).repeat_interleave(n_samples, dim=0)
        x1 = self.net.integrate(temperature * self.noise(cond.shape[0], generator), cond, n_steps)
        return self.to_waypoints(x1).reshape(conditions.shape[0], n_samples, self.config.horizon, 3)

    def sample_stochastic(self, conditions: torch.Tensor, n_steps: int, noise_std: float | torch.Tensor,
                          generator: torch.Generator | None = None, temperature: float = 1.0
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Noisy chain for GRPO: ``(waypoints (B, H, 3), chain (B, K+1, d) normalised, log_prob (B,))``;
        ``temperature`` scales the initial noise as in :meth:`sample` (0: start from the noise mean, as the
        deployed proposer does, so only the per-step noise explores)."""
        cond = self.normalize_condition(conditions)
        x0 = temperature * self.noise(cond.shape[0], generator)
        chain, log_prob = stochastic_sample(self, x0, cond, n_steps, noise_std, generator)
        return self.to_waypoints(chain[:, -1]), chain, log_prob

    def log_prob(self, chain: torch.Tensor, conditions: torch.Tensor, noise_std: float | torch.Tensor) -> torch.Tensor:
        """Log-probability (B,) of normalised chains (B, K+1, d) under the current weights (differentiable)."""
        return chain_log_prob(self, chain, self.normalize_condition(conditions), noise_std)

    def step_log_probs(self, chain: torch.Tensor, conditions: torch.Tensor,
                       noise_std: float | torch.Tensor) -> torch.Tensor:
        """Per-step transition log-densities (B, K) of normalised chains (see
        :func:`~comatrack.planning.flow_matching.chain_step_log_probs`; differentiable)."""
        return chain_step_log_probs(self, chain, self.normalize_condition(conditions), noise_std)


def save_checkpoint(model: FlowWaypointModel, path: str | Path, condition: ConditionConfig | None = None,
                    extra: dict | None = None) -> None:
    """Write weights, normaliser, architecture and condition layout (plain types only)."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model": asdict(model.config),
        "condition": asdict(condition) if condition is not None else None,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "extra": dict(extra or {}),
    }
    torch.save(payload, Path(path))


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> tuple[FlowWaypointModel, ConditionConfig | None]:
    """Load with ``weights_only=True``; returns the model (eval mode) and its condition layout."""
    try:
        payload = torch.load(Path(path), map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as error:  # a truncated or foreign file: torch's own message suggests unsafe loading
        raise ValueError(f"{path} is not a {CHECKPOINT_FORMAT} checkpoint (cannot be read: "
                         f"{type(error).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a {CHECKPOINT_FORMAT} checkpoint")
    model = FlowWaypointModel(FlowModelConfig(**payload["model"]))
    model.load_state_dict(payload["state_dict"])
    model.eval()
    condition = ConditionConfig(**payload["condition"]) if payload.get("condition") else None
    return model, condition
