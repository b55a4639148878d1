"""Conditional flow matching, kept apart from any network (torchcfm style).

Time convention: ``t = 0`` is noise ``x0 ~ N(0, I)``, ``t = 1`` is data ``x1``. With independent coupling
(no OT: pairs are conditioned data, so minibatch OT would mix conditions) the probability path and its
conditional velocity are::

    x_t = (1 - t) x0 + t x1 + sigma * eps,   u_t = x1 - x0.

A *velocity function* is any callable ``v(x (B, d), t (B,), cond (B, D)) -> (B, d)``.

Samplers integrate ``dx/dt = v`` from ``t = 0`` to ``1`` on the grid ``t_k = k / K``:

* :func:`euler_sample`: deterministic Euler, ``x_{k+1} = x_k + v(x_k, t_k) / K``;
* :func:`stochastic_sample`: the same Euler chain with Gaussian noise injected at every step
  (ReinFlow-style fixed-variance exploration noise for policy-gradient fine-tuning)::

      x_0 ~ N(0, I),   x_{k+1} | x_k ~ N(x_k + v(x_k, t_k) / K, sigma_k^2 I),

  whose log-density :func:`chain_log_prob` is exact and differentiable in the network's weights, so a
  GRPO ratio ``exp(log p_new(chain) - log p_old(chain))`` is available. ``log p`` includes the ``x_0``
  prior term (which does not depend on the weights and cancels in ratios).
"""

from __future__ import annotations

import math
from typing import Callable

import torch

VelocityFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class ConditionalFlowMatcher:
    """Path, target and loss of independent-coupling conditional flow matching (``sigma`` >= 0)."""

    def __init__(self, sigma: float = 0.0) -> None:
        if not (math.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"sigma must be finite and >= 0, got {sigma!r}")
        self.sigma = float(sigma)

    def sample_time(self, n: int, generator: torch.Generator | None = None, device: str | torch.device = "cpu") -> torch.Tensor:
        """``t ~ U[0, 1]`` (n,)."""
        return torch.rand(n, generator=generator, device=device)

    def path(self, x0: torch.Tensor, x1: torch.Tensor, t: torch.Tensor, eps: torch.Tensor | None = None) -> torch.Tensor:
        """``x_t = (1 - t) x0 + t x1 (+ sigma eps)`` for ``t`` (B,)."""
        tt = t.reshape(-1, *([1] * (x0.dim() - 1)))
        xt = (1.0 - tt) * x0 + tt * x1
        if self.sigma > 0 and eps is not None:
            xt = xt + self.sigma * eps
        return xt

    def target(self, x0: torch.Tensor, x1: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Conditional velocity ``u_t = x1 - x0`` (independent of ``t`` for this path)."""
        return x1 - x0

    def sample_location_and_conditional_flow(self, x0: torch.Tensor, x1: torch.Tensor,
                                             generator: torch.Generator | None = None
                                             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(t, x_t, u_t)`` for a batch of noise/data pairs."""
        t = self.sample_time(x0.shape[0], generator, x0.device)
        eps = torch.randn(x0.shape, generator=generator, device=x0.device) if self.sigma > 0 else None
        return t, self.path(x0, x1, t, eps), self.target(x0, x1, t)

    def loss(self, velocity: VelocityFn, x1: torch.Tensor, cond: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """Mean squared error between ``velocity(x_t, t, cond)`` and ``u_t``, noise drawn from ``generator``."""
        x0 = torch.randn(x1.shape, generator=generator, device=x1.device)
        t, xt, ut = self.sample_location_and_conditional_flow(x0, x1, generator)
        return torch.mean((velocity(xt, t, cond) - ut) ** 2)


def time_grid(n_steps: int, device: str | torch.device = "cpu") -> torch.Tensor:
    """Euler step start times ``t_k = k / n_steps``, k = 0..n_steps-1."""
    if not (isinstance(n_steps, int) and n_steps >= 1):
        raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    return torch.arange(n_steps, device=device, dtype=torch.float32) / n_steps


def euler_sample(velocity: VelocityFn, x0: torch.Tensor, cond: torch.Tensor, n_steps: int,
                 return_chain: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Integrate from ``x0`` (B, d) at t=0 to t=1; returns ``x1`` (B, d) (and the chain (B, K+1, d))."""
    grid = time_grid(n_steps, x0.device)
    h = 1.0 / n_steps
    x = x0
    chain = [x0]
    for t in grid:
        x = x + h * velocity(x, t.expand(x.shape[0]), cond)
        if return_chain:
            chain.append(x)
    return (x, torch.stack(chain, dim=1)) if return_chain else x


def _noise_schedule(noise_std: float | torch.Tensor, n_steps: int, device: torch.device) -> torch.Tensor:
    std = torch.as_tensor(noise_std, dtype=torch.float32, device=device).reshape(-1)
    if std.numel() == 1:
        std = std.expand(n_steps)
    if std.numel() != n_steps or not torch.all(std > 0):
        raise ValueError(f"noise_std must be > 0, one value or one per step ({n_steps}), got {noise_std!r}")
    return std


def _gaussian_log_density(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Sum over the last dim of log N(x; mean, std^2) for isotropic ``std`` (broadcast to x[..., :1])."""
    d = x.shape[-1]
    return -0.5 * torch.sum(((x - mean) / std) ** 2, dim=-1) - d * torch.log(std.squeeze(-1)) - 0.5 * d * math.log(2 * math.pi)


def stochastic_sample(velocity: VelocityFn, x0: torch.Tensor, cond: torch.Tensor, n_steps: int,
                      noise_std: float | torch.Tensor, generator: torch.Generator | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Noisy Euler chain (B, K+1, d) from ``x0`` and its log-probability (B,); no gradients are kept."""
    std = _noise_schedule(noise_std, n_steps, x0.device)
    grid = time_grid(n_steps, x0.device)
    h = 1.0 / n_steps
    with torch.no_grad():
        x = x0
        chain = [x0]
        for k, t in enumerate(grid):
            mean = x + h * velocity(x, t.expand(x.shape[0]), cond)
            x = mean + std[k] * torch.randn(mean.shape, generator=generator, device=mean.device)
            chain.append(x)
        chain_t = torch.stack(chain, dim=1)
        log_prob = chain_log_prob(velocity, chain_t, cond, std)
    return chain_t, log_prob


def chain_log_prob(velocity: VelocityFn, chain: torch.Tensor, cond: torch.Tensor,
                   noise_std: float | torch.Tensor) -> torch.Tensor:
    """``log p(chain)`` (B,) under :func:`stochastic_sample`'s process with the given velocity (differentiable).

    ``chain`` (B, K+1, d): ``x_0`` then each step's state. ``= log N(x_0; 0, I) + sum_k log N(x_{k+1};
    x_k + v(x_k, t_k, cond) / K, sigma_k^2 I)``.
    """
    B = chain.shape[0]
    prior = _gaussian_log_density(chain[:, 0], torch.zeros_like(chain[:, 0]), torch.ones(B, 1, device=chain.device))
    return prior + chain_step_log_probs(velocity, chain, cond, noise_std).sum(dim=1)


def chain_step_log_probs(velocity: VelocityFn, chain: torch.Tensor, cond: torch.Tensor,
                         noise_std: float | torch.Tensor) -> torch.Tensor:
    """Per-step transition log-densities (B, K) ``log N(x_{k+1}; x_k + v(x_k, t_k, cond) / K, sigma_k^2 I)``
    of chains (B, K+1, d) (differentiable): each Euler step is one Gaussian action, so a policy-gradient
    ratio can be taken per step (DDPO / Flow-GRPO style) instead of over the whole chain."""
    n_steps = chain.shape[1] - 1
    std = _noise_schedule(noise_std, n_steps, chain.device)
    grid = time_grid(n_steps, chain.device)
    B, _, d = chain.shape
    x_prev = chain[:, :-1].reshape(B * n_steps, d)
    t = grid.repeat(B)
    cond_rep = cond.repeat_interleave(n_steps, dim=0)
    mean = x_prev + velocity(x_prev, t, cond_rep) / n_steps
    steps = _gaussian_log_density(chain[:, 1:].reshape(B * n_steps, d), mean, std.repeat(B)[:, None])
    return steps.reshape(B, n_steps)
