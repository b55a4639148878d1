"""A small, readable flow-matching training loop on arrays of (condition, waypoints)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from comatrack.planning import _checks
from comatrack.planning.flow_matching import ConditionalFlowMatcher
from comatrack.planning.flow_model import FlowModelConfig, FlowWaypointModel


@dataclass(frozen=True)
class FlowTrainConfig:
    """Arguments of :func:`train_flow`."""

    steps: int = 2000
    """Optimiser steps."""
    batch_size: int = 256
    """Pairs per step (drawn with replacement)."""
    lr: float = 1e-3
    """Adam learning rate (cosine-decayed to 10 % over ``steps``)."""
    weight_decay: float = 0.0
    """AdamW weight decay."""
    sigma: float = 0.0
    """Path noise of the flow matcher."""
    grad_clip: float = 1.0
    """Gradient-norm clip."""
    seed: int = 0
    """Seed for initial weights, batches and noise."""

    def __post_init__(self) -> None:
        _checks.positive_int("steps", self.steps)
        _checks.positive_int("batch_size", self.batch_size)
        _checks.positive("lr", self.lr)
        _checks.non_negative("weight_decay", self.weight_decay)
        _checks.non_negative("sigma", self.sigma)
        _checks.positive("grad_clip", self.grad_clip)


def train_flow(conditions: np.ndarray, waypoints: np.ndarray, config: FlowTrainConfig = FlowTrainConfig(),
               model_config: FlowModelConfig | None = None, model: FlowWaypointModel | None = None
               ) -> tuple[FlowWaypointModel, list[float]]:
    """Fit a :class:`FlowWaypointModel` to conditions (N, D) and waypoints (N, H, 3).

    A new model (``model_config`` or a default sized to the data) gets its normaliser from the data;
    a given ``model`` keeps its normaliser (fine-tuning). Returns the model in eval mode and the loss
    of every step.
    """
    cond = torch.as_tensor(np.asarray(conditions, dtype=np.float32))
    way = torch.as_tensor(np.asarray(waypoints, dtype=np.float32))
    if cond.ndim != 2 or way.ndim != 3 or way.shape[2] != 3 or len(cond) != len(way) or len(cond) == 0:
        raise ValueError(f"need conditions (N, D) and waypoints (N, H, 3), got {tuple(cond.shape)} and {tuple(way.shape)}")
    if not (torch.all(torch.isfinite(cond)) and torch.all(torch.isfinite(way))):
        raise ValueError("training data contains non-finite values")
    generator = torch.Generator().manual_seed(config.seed)
    if model is None:
        with torch.random.fork_rng():
            torch.manual_seed(config.seed)
            model = FlowWaypointModel(model_config or FlowModelConfig(cond_dim=cond.shape[1], horizon=way.shape[1]))
        model.fit_normalizer(cond, way)
    if model.config.cond_dim != cond.shape[1] or model.config.horizon != way.shape[1]:
        raise ValueError(f"model expects conditions of {model.config.cond_dim} and {model.config.horizon} waypoints")
    x1_all, c_all = model.normalize_waypoints(way), model.normalize_condition(cond)
    matcher = ConditionalFlowMatcher(config.sigma)
    optimiser = torch.optim.AdamW(model.net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, config.steps, eta_min=0.1 * config.lr)
    model.train()
    losses: list[float] = []
    for _ in range(config.steps):
        index = torch.randint(0, len(x1_all), (config.batch_size,), generator=generator)
        loss = matcher.loss(model, x1_all[index], c_all[index], generator)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.net.parameters(), config.grad_clip)
        optimiser.step()
        schedule.step()
        losses.append(float(loss.detach()))
    model.eval()
    return model, losses
