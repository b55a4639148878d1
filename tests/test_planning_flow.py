"""Flow matching: matcher reference, Euler integrator, two-mode toy, GRPO log-probabilities, checkpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from comatrack.contract import OpponentBelief, ProposerInput, TargetBelief
from comatrack.planning.condition import (ConditionConfig, _belief_features, condition_dim, encode_condition,
                                         lidar_sectors)
from comatrack.planning.flow_matching import ConditionalFlowMatcher, euler_sample, stochastic_sample, time_grid
from comatrack.planning.flow_model import FlowModelConfig, FlowWaypointModel, load_checkpoint, save_checkpoint
from comatrack.planning.flow_proposer import FlowProposer, FlowProposerConfig
from comatrack.planning.flow_train import FlowTrainConfig, train_flow
from comatrack.registry import build

torch.set_num_threads(1)


def small_model(cond_dim: int = 4, seed: int = 0) -> FlowWaypointModel:
    torch.manual_seed(seed)
    return FlowWaypointModel(FlowModelConfig(cond_dim=cond_dim, hidden=32, depth=2, time_features=8, cond_features=8))


def belief(x: float = 3.0, y: float = 0.0) -> TargetBelief:
    return TargetBelief(np.array([x, y]), np.array([0.5, 0.0]), np.eye(4) * 0.04, True, 0, 0.9)


def inputs(**overrides) -> ProposerInput:
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    values = dict(window=(belief(3.2), belief(3.0)),
                  opponent=OpponentBelief(np.array([1.0, 1.0]), np.zeros(2), np.eye(4) * 0.01, True, 0),
                  lidar=np.full(360, 8.0), lidar_angles=angles, lidar_max_range=10.0)
    values.update(overrides)
    return ProposerInput(**values)


def test_matcher_path_target_and_loss_match_reference() -> None:
    matcher = ConditionalFlowMatcher(sigma=0.0)
    g = torch.Generator().manual_seed(0)
    x0, x1 = torch.randn(8, 15, generator=g), torch.randn(8, 15, generator=g)
    t = torch.rand(8, generator=g)
    assert torch.allclose(matcher.path(x0, x1, torch.zeros(8)), x0)
    assert torch.allclose(matcher.path(x0, x1, torch.ones(8)), x1)
    assert torch.allclose(matcher.path(x0, x1, t), x0 + t[:, None] * (x1 - x0), atol=1e-6)
    assert torch.allclose(matcher.target(x0, x1, t), x1 - x0)
    # the loss recomputed by hand with the same random stream
    velocity = lambda x, tt, c: 0.5 * x + tt[:, None] * c  # noqa: E731
    cond = torch.randn(8, 15, generator=g)
    loss = matcher.loss(velocity, x1, cond, torch.Generator().manual_seed(7))
    g2 = torch.Generator().manual_seed(7)
    n0 = torch.randn(x1.shape, generator=g2)
    tt = torch.rand(8, generator=g2)
    xt = (1 - tt[:, None]) * n0 + tt[:, None] * x1
    assert torch.allclose(loss, torch.mean((velocity(xt, tt, cond) - (x1 - n0)) ** 2))
    with pytest.raises(ValueError, match="sigma"):
        ConditionalFlowMatcher(sigma=-1.0)


@pytest.mark.parametrize("n_steps", [1, 5, 10])
def test_euler_is_exact_on_a_constant_field(n_steps: int) -> None:
    x0 = torch.randn(4, 15, generator=torch.Generator().manual_seed(1))
    c = torch.linspace(-2, 2, 15)
    x1 = euler_sample(lambda x, t, cond: c.expand_as(x), x0, torch.zeros(4, 1), n_steps)
    assert torch.allclose(x1, x0 + c, atol=1e-6)


def test_time_convention_runs_from_zero_to_one() -> None:
    assert torch.allclose(time_grid(4), torch.tensor([0.0, 0.25, 0.5, 0.75]))
    # dx/dt = t: Euler on t_k = k/K gives sum_k (k/K)/K = (K - 1) / (2K); the exact integral is 1/2
    x1 = euler_sample(lambda x, t, cond: t[:, None].expand_as(x), torch.zeros(2, 3), torch.zeros(2, 1), 10)
    assert torch.allclose(x1, torch.full((2, 3), 9 / 20))
    with pytest.raises(ValueError, match="n_steps"):
        time_grid(0)


def two_mode_data(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Pass the obstacle left or right (±0.8 m at mid-horizon) with equal odds; forward reach = condition."""
    reach = rng.uniform(1.0, 3.0, n)
    side = rng.choice([-1.0, 1.0], n)
    k = np.arange(1, 6) / 5
    waypoints = np.zeros((n, 5, 3))
    waypoints[:, :, 0] = reach[:, None] * k
    waypoints[:, :, 1] = side[:, None] * 0.8 * np.sin(np.pi * k)
    waypoints[:, :, 2] = side[:, None] * 0.3 * np.cos(np.pi * k)
    return np.column_stack([reach, rng.normal(size=n)]), waypoints


@pytest.mark.parametrize("batch,n_steps", [(1, 10), (5, 3)])
def test_integrate_matches_euler_sample_bit_for_bit(batch: int, n_steps: int) -> None:
    """The sampler's cached-feature integrator is the generic Euler loop over the same net, not an
    approximation of it (so a latency change cannot move a closed-loop result)."""
    model = small_model(cond_dim=6)
    for seed in range(3):
        g = torch.Generator().manual_seed(seed)
        x0, cond = torch.randn(batch, 15, generator=g), torch.randn(batch, 6, generator=g)
        assert torch.equal(model.net.integrate(x0, cond, n_steps), euler_sample(model, x0, cond, n_steps))
    shipped = FlowProposer().model  # the shipped architecture (hidden 256, depth 3)
    cond = torch.randn(batch, shipped.config.cond_dim, generator=torch.Generator().manual_seed(9))
    x0 = torch.zeros(batch, 3 * shipped.config.horizon)
    assert torch.equal(shipped.net.integrate(x0, cond, n_steps), euler_sample(shipped, x0, cond, n_steps))


def test_samples_cover_both_modes_where_a_regression_averages() -> None:
    rng = np.random.default_rng(0)
    cond, way = two_mode_data(rng, 2000)
    model, losses = train_flow(cond, way, FlowTrainConfig(steps=500, batch_size=256, lr=3e-3, seed=0),
                               FlowModelConfig(cond_dim=2, hidden=64, depth=3, time_features=16, cond_features=16))
    assert losses[-1] < 0.5 * losses[0]
    samples = model.sample(torch.tensor([[2.0, 0.0]]), n_steps=10, generator=torch.Generator().manual_seed(0),
                           n_samples=300)[0].numpy()
    lateral = samples[:, 2, 1]  # mid-horizon lateral offset: +0.8 or -0.8
    assert 0.25 < np.mean(lateral > 0) < 0.75
    assert np.mean(np.abs(np.abs(lateral) - 0.8) < 0.25) > 0.7  # samples sit on the modes ...
    assert np.mean(np.abs(lateral) < 0.3) < 0.1  # ... not between them
    assert abs(np.mean(samples[:, -1, 0]) - 2.0) < 0.2  # and follow the condition
    # a least-squares regression head on the same data predicts the mean: between the modes
    features = np.column_stack([cond, np.ones(len(cond))])
    coef, *_ = np.linalg.lstsq(features, way.reshape(len(way), -1), rcond=None)
    regression = (np.array([2.0, 0.0, 1.0]) @ coef).reshape(5, 3)
    assert abs(regression[2, 1]) < 0.15


def test_seeded_sampling_is_reproducible_and_batched() -> None:
    model = small_model()
    cond = torch.randn(16, 4, generator=torch.Generator().manual_seed(2))
    a = model.sample(cond, 5, torch.Generator().manual_seed(3))
    b = model.sample(cond, 5, torch.Generator().manual_seed(3))
    c = model.sample(cond, 5, torch.Generator().manual_seed(4))
    assert a.shape == (16, 1, 5, 3) and torch.equal(a, b) and not torch.equal(a, c)
    assert torch.all(a[..., 2] <= math.pi) and torch.all(a[..., 2] > -math.pi)


def direct_log_prob(model: FlowWaypointModel, chain: torch.Tensor, cond_n: torch.Tensor, std: float) -> torch.Tensor:
    """Reference: loop over steps with torch.distributions."""
    K = chain.shape[1] - 1
    total = torch.distributions.Normal(0.0, 1.0).log_prob(chain[:, 0]).sum(-1)
    for k in range(K):
        t = torch.full((chain.shape[0],), k / K)
        mean = chain[:, k] + model(chain[:, k], t, cond_n) / K
        total = total + torch.distributions.Normal(mean, std).log_prob(chain[:, k + 1]).sum(-1)
    return total


def test_stochastic_chain_log_prob_matches_direct_gaussian_and_moves_with_weights() -> None:
    model = small_model()
    cond = torch.randn(6, 4, generator=torch.Generator().manual_seed(5))
    waypoints, chain, log_prob = model.sample_stochastic(cond, n_steps=5, noise_std=0.2,
                                                         generator=torch.Generator().manual_seed(6))
    assert chain.shape == (6, 6, 15) and waypoints.shape == (6, 5, 3) and log_prob.shape == (6,)
    reference = direct_log_prob(model, chain, model.normalize_condition(cond), 0.2)
    assert torch.allclose(log_prob, reference, rtol=1e-5, atol=1e-3)
    assert torch.allclose(model.log_prob(chain, cond, 0.2), reference, rtol=1e-5, atol=1e-3)
    steps = model.step_log_probs(chain, cond, 0.2)  # per Euler step: the transitions, without the x_0 prior
    prior = torch.distributions.Normal(0.0, 1.0).log_prob(chain[:, 0]).sum(-1)
    assert steps.shape == (6, 5) and torch.allclose(prior + steps.sum(1), reference, rtol=1e-5, atol=1e-3)
    # at temperature 0 the chain starts from the noise mean (the deployed proposer's start)
    _, cold, _ = model.sample_stochastic(cond, 5, 0.2, torch.Generator().manual_seed(6), temperature=0.0)
    assert torch.all(cold[:, 0] == 0) and not torch.allclose(cold[:, 1:], chain[:, 1:])
    # new weights: a different log-probability of the same chain, with a gradient for GRPO
    other = small_model(seed=1)  # same (identity) normaliser, other weights
    new = other.log_prob(chain, cond, 0.2)
    assert not torch.allclose(new, log_prob, atol=1e-2)
    new.sum().backward()
    assert any(p.grad is not None and torch.any(p.grad != 0) for p in other.parameters())
    with pytest.raises(ValueError, match="noise_std"):
        stochastic_sample(model, torch.zeros(1, 15), torch.zeros(1, 4), 5, 0.0)


def test_checkpoint_round_trip_with_weights_only(tmp_path) -> None:
    rng = np.random.default_rng(1)
    cond, way = two_mode_data(rng, 200)
    model, _ = train_flow(cond, way, FlowTrainConfig(steps=5, batch_size=32),
                          FlowModelConfig(cond_dim=2, hidden=16, depth=1, time_features=4, cond_features=4))
    path = tmp_path / "flow.pt"
    save_checkpoint(model, path, extra={"note": "toy"})
    payload = torch.load(path, weights_only=True)
    assert "x_mean" in payload["state_dict"] and payload["model"]["cond_dim"] == 2
    loaded, condition = load_checkpoint(path)
    assert condition is None
    assert torch.allclose(loaded.x_std, model.x_std) and torch.allclose(loaded.c_mean, model.c_mean)
    c = torch.tensor([[2.0, 0.0]])
    assert torch.equal(loaded.sample(c, 5, torch.Generator().manual_seed(0)), model.sample(c, 5, torch.Generator().manual_seed(0)))


def test_condition_layout_and_bad_input() -> None:
    config = ConditionConfig(window=4, lidar_bins=8)
    vec = encode_condition(inputs(), config)
    assert vec.shape == (condition_dim(config),) == (4 * 10 + 8 + 8,) and vec.dtype == np.float32
    slots = vec[:40].reshape(4, 10)
    assert np.all(slots[:2] == 0) and slots[3, 0] == 1 and np.isclose(slots[3, 1], 3.0)  # newest last
    assert vec[40] == 1 and np.isclose(vec[41], 1.0)  # opponent present at x = 1 m
    sectors = lidar_sectors(np.array([2.0, 5.0, np.inf]), np.array([0.0, np.pi / 2, -np.pi]), 10.0, 4)
    assert np.allclose(sectors, [1.0, 1.0, 0.2, 0.5])  # sectors start at -pi: [-pi, -pi/2) ... [pi/2, pi)
    with pytest.raises(ValueError, match="lidar is empty"):
        encode_condition(inputs(lidar=np.zeros(0), lidar_angles=np.zeros(0)), config)
    nan_belief = TargetBelief(np.array([np.nan, 0.0]), np.zeros(2), np.eye(4), True, 0, 1.0)
    with pytest.raises(ValueError, match=r"window\[1\]\.position"):
        encode_condition(inputs(window=(belief(), nan_belief)), config)
    unsized = OpponentBelief(np.array([1.0, 1.0]), np.zeros(2), np.eye(4) * 0.01, True, 0, radius=float("nan"))
    with pytest.raises(ValueError, match="opponent.radius"):
        encode_condition(inputs(opponent=unsized), config)


def test_condition_window_equals_the_per_belief_features_bit_for_bit() -> None:
    # the window is encoded from one array per field; each slot must equal its belief's own row
    rng = np.random.default_rng(4)
    config = ConditionConfig(window=8, max_steps_since_seen=30)
    for _ in range(200):
        n = int(rng.integers(1, 12))
        window = tuple(TargetBelief(rng.normal(0, 3, 2), rng.normal(0, 1, 2),
                                    rng.normal(0, 0.3, (4, 4)) if rng.random() < 0.8 else rng.normal(0, 0.3, (2, 2)),
                                    bool(rng.random() < 0.5), int(rng.integers(-3, 60)), float(rng.random()))
                       for _ in range(n))  # random covariances: negative diagonals give a std of 0
        slots = encode_condition(inputs(window=window), config)[:80].reshape(8, 10)
        kept = window[-8:]
        want = np.array([_belief_features(b, n - len(kept) + i, config) for i, b in enumerate(kept)])
        assert np.array_equal(slots[8 - len(kept):], want.astype(np.float32))
        assert np.all(slots[:8 - len(kept)] == 0)
    odd = TargetBelief(np.array([[1.0], [2.0]]), np.zeros(2), np.eye(4), True, 0, 1.0)  # (2, 1) position
    slots = encode_condition(inputs(window=(belief(), odd)), config)[:80].reshape(8, 10)
    assert np.array_equal(slots[7], _belief_features(odd, 1, config).astype(np.float32))


def test_flow_proposer_registry_seed_and_safe_plan_on_bad_input(tmp_path) -> None:
    config = ConditionConfig(window=2, lidar_bins=8)
    model = small_model(cond_dim=condition_dim(config))
    proposer = build("proposer", "flow", config=FlowProposerConfig(n_steps=5, seed=3, condition=config), model=model)
    first = proposer.propose(inputs())
    assert first.shape == (5, 3) and np.all(np.isfinite(first))
    proposer.reset()
    assert np.array_equal(proposer.propose(inputs()), first)
    batch = proposer.propose_batch([inputs()] * 16)
    assert batch.shape == (16, 5, 3)
    for bad in (inputs(lidar=np.zeros(0), lidar_angles=np.zeros(0)),
                inputs(window=(TargetBelief(np.array([np.nan, 0.0]), np.zeros(2), np.eye(4), True, 0, 1.0),)),
                inputs(window=())):
        assert np.array_equal(proposer.propose(bad), np.zeros((5, 3))) and proposer.last_error
    with pytest.raises(ValueError, match="lidar"):
        proposer.propose_stochastic([inputs(lidar=np.zeros(0), lidar_angles=np.zeros(0))], 0.1)
    sample = proposer.propose_stochastic([inputs()] * 3, noise_std=0.1)
    assert torch.allclose(proposer.log_prob(sample), sample.log_prob, atol=1e-4)
    save_checkpoint(model, tmp_path / "p.pt", condition=config)
    loaded = FlowProposer(FlowProposerConfig(checkpoint=str(tmp_path / "p.pt"), n_steps=5, seed=3))
    assert loaded.condition == config and np.allclose(loaded.propose(inputs()), first, atol=1e-6)
    with pytest.raises(ValueError, match="checkpoint"):
        FlowProposer(FlowProposerConfig(checkpoint=None))
    with pytest.raises(ValueError, match="n_steps"):
        FlowProposerConfig(n_steps=0)


def test_zero_temperature_gives_the_same_plan_for_any_seed() -> None:
    config = ConditionConfig(window=2, lidar_bins=8)
    model = small_model(cond_dim=condition_dim(config))
    plans = [FlowProposer(FlowProposerConfig(n_steps=5, seed=seed, condition=config, temperature=t),
                          model=model).propose(inputs()) for t in (0.0, 1.0) for seed in (1, 2)]
    assert np.allclose(plans[0], plans[1]) and not np.allclose(plans[2], plans[3])
    with pytest.raises(ValueError, match="temperature"):
        FlowProposerConfig(temperature=-0.5)


def test_default_checkpoint_is_the_shipped_one() -> None:
    proposer = FlowProposer()
    assert proposer.config.checkpoint.endswith("flow_default.pt") and proposer.propose(inputs()).shape == (5, 3)
