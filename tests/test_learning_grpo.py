"""GRPO of the flow proposer: group-relative segment advantages, the clipped loss, exploring rollouts,
deterministic and resumable training runs, clear errors."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from comatrack.contract import ProposerInput, TargetBelief
from comatrack.learning.grpo import (ExploringFlowProposer, GRPOArgs, grpo_loss, load_state, segment_advantages,
                                     state_path, train)
from comatrack.planning.flow_model import load_checkpoint
from comatrack.planning.flow_proposer import DEFAULT_CHECKPOINT, FlowProposer
from comatrack.planning.kinematics import hold_waypoints


def test_segment_advantages_standardise_each_segment_over_the_group() -> None:
    # segment 2, no discount: segment sums [2, 2] and [0, 6]; a third rollout reaches only segment 0
    rewards = [np.array([1.0, 1.0, 1.0, 1.0]), np.array([0.0, 0.0, 3.0, 3.0]), np.array([3.0])]
    adv = segment_advantages(rewards, segment=2, discount=0.0)
    seg0 = np.array([2.0, 0.0, 3.0])
    expected0 = (seg0 - seg0.mean()) / seg0.std()
    assert [a.shape for a in adv] == [(4,), (4,), (1,)]
    assert np.allclose([adv[0][0], adv[1][0], adv[2][0]], expected0)
    assert np.allclose(adv[0][:2], adv[0][0]) and np.allclose(adv[0][2:], -1.0) and np.allclose(adv[1][2:], 1.0)
    # discounting carries a later segment's outcome back: rollout 1 now wins segment 0 too
    carried = segment_advantages(rewards[:2], segment=2, discount=1.0)
    assert carried[1][0] > carried[0][0]
    # equal returns (or a lone rollout) carry no signal
    assert all(np.all(a == 0) for a in segment_advantages([np.ones(5), np.ones(5)], 2, 0.5))
    assert np.all(segment_advantages([np.arange(4.0)], 2, 0.5)[0] == 0)


def chains(model, n: int = 6, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    cond = model.c_mean + model.c_std * torch.randn(n, model.config.cond_dim, generator=generator)
    _, chain, _ = model.sample_stochastic(cond, 10, 0.1, generator, temperature=0.0)
    return chain, cond


def test_loss_at_the_start_is_minus_the_mean_advantage_and_moves_the_weights() -> None:
    model, _ = load_checkpoint(DEFAULT_CHECKPOINT)
    reference = copy.deepcopy(model)
    chain, cond = chains(model)
    with torch.no_grad():
        old = model.step_log_probs(chain, cond, 0.1)
    advantages = torch.tensor([1.0, -1.0, 2.0, 0.0, -0.5, 0.5])
    loss, stats = grpo_loss(model, chain, cond, old, old.clone(), advantages, 0.1, 0.2, 0.05)
    assert loss.item() == pytest.approx(-advantages.mean().item(), abs=1e-5)
    assert stats["kl"] == pytest.approx(0.0, abs=1e-6) and stats["clip_fraction"] == 0.0
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.net.parameters())
    # after a step away from the reference, the KL estimate is positive
    with torch.no_grad():
        for p in model.net.parameters():
            p.add_(1e-3 * torch.randn_like(p))
        ref = reference.step_log_probs(chain, cond, 0.1)
    _, moved = grpo_loss(model, chain, cond, old, ref, advantages, 0.1, 0.2, 0.05)
    assert moved["kl"] > 0


def inputs(lidar=None) -> ProposerInput:
    belief = TargetBelief(np.array([3.0, 0.2]), np.array([0.5, 0.0]), np.eye(4) * 0.01, True, 0, 1.0)
    ranges = np.full(16, 8.0) if lidar is None else lidar
    return ProposerInput((belief,), None, ranges, np.linspace(-np.pi, np.pi, len(ranges), endpoint=False), 10.0, {})


def test_exploring_proposer_samples_where_the_flow_would_and_falls_back_elsewhere() -> None:
    explorer = ExploringFlowProposer(FlowProposer(), noise_std=1e-4)
    explorer.seed = 3
    explorer.reset()
    plan = explorer.propose(inputs())
    assert explorer.last is not None and explorer.last.chain.shape == (1, 11, 15)
    # from the noise mean with tiny per-step noise: the deployed (deterministic) plan
    assert np.allclose(plan, FlowProposer().propose(inputs()), atol=1e-2)
    explorer.reset()
    assert np.array_equal(explorer.propose(inputs()), plan)  # same seed, same sample
    no_target = ProposerInput((), None, np.full(16, 8.0), np.linspace(-np.pi, np.pi, 16, endpoint=False), 10.0, {})
    assert np.array_equal(explorer.propose(no_target), hold_waypoints(5)) and explorer.last is None


def tiny(tmp_path, name: str, **kwargs) -> GRPOArgs:
    base = dict(out=str(tmp_path / f"{name}.pt"), iterations=2, episodes=1, group=2, max_steps=12, lr=1e-4,
                batch=8, quiet=True)
    return GRPOArgs(**{**base, **kwargs})


def flat(model) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in model.net.parameters()])


def test_training_moves_the_weights_and_a_resumed_run_ends_where_an_uninterrupted_one_does(tmp_path) -> None:
    full = train(tiny(tmp_path, "full"))
    initial, _ = load_checkpoint(DEFAULT_CHECKPOINT)
    assert full["iteration"] == 2 and len(full["rows"]) == 2 and int(full["rows"][0]["samples"]) > 0
    assert not torch.allclose(flat(full["model"]), flat(initial))
    saved, _ = load_checkpoint(full["out"])
    assert torch.equal(flat(saved), flat(full["model"]))
    FlowProposer(checkpoint=full["out"]).propose(inputs())  # usable as the proposer's checkpoint
    assert (tmp_path / "full.csv").read_text().count("\n") == 3

    first = train(tiny(tmp_path, "parts", stop_after=1))
    assert first["iteration"] == 1
    resumed = train(tiny(tmp_path, "parts", resume=True))
    untimed = [{k: v for k, v in row.items() if k != "seconds"} for row in resumed["rows"]]
    assert resumed["iteration"] == 2 and untimed == [{k: v for k, v in row.items() if k != "seconds"}
                                                     for row in full["rows"]]
    assert torch.equal(flat(resumed["model"]), flat(full["model"]))


def test_held_out_scores_make_a_curve_from_the_initial_weights_and_never_change_the_weights(tmp_path) -> None:
    import csv

    from comatrack.learning.grpo import HeldOutEvaluation

    plain = train(tiny(tmp_path, "plain"))
    scored = dict(eval_every=2, eval_episodes=1)  # before iteration 1 and after iteration 2
    first = train(tiny(tmp_path, "scored", stop_after=1, **scored))
    assert [row["iteration"] for row in first["rows"]] == [0, 1]
    resumed = train(tiny(tmp_path, "scored", resume=True, **scored))
    assert torch.equal(flat(resumed["model"]), flat(plain["model"]))  # scoring draws from no training stream
    rows = resumed["rows"]
    assert [row["iteration"] for row in rows] == [0, 1, 2] and rows[0]["rollouts"] == 0
    assert ["eval_SR" in row for row in rows] == [True, False, True]
    assert all(row["eval_episodes"] == 1 and 0.0 <= float(row["eval_TR"]) <= 100.0 for row in rows[::2])
    with open(tmp_path / "scored.csv", newline="") as handle:
        logged = list(csv.DictReader(handle))
    assert [r["eval_SR"] for r in logged] == [row.get("eval_SR", "") for row in rows] and logged[0]["loss"] == ""

    # the same weights score the same on the held-out episodes (fixed episodes, no exploration noise)
    evaluation = HeldOutEvaluation(tiny(tmp_path, "again", **scored), ["stt"], resumed["model"])
    try:
        again = [{k: v for k, v in evaluation().items() if k != "eval_seconds"} for _ in range(2)]
    finally:
        evaluation.close()
    assert again[0] == again[1] == {k: v for k, v in rows[-1].items()
                                    if k in ("eval_episodes", "eval_SR", "eval_TR", "eval_CR")}


def test_bad_arguments_and_foreign_states_give_clear_errors(tmp_path) -> None:
    for bad, match in ((dict(suite="nope"), "suite"), (dict(group=1), "group"), (dict(noise_std=0.0), "noise_std"),
                       (dict(clip=1.5), "clip"), (dict(policy="classical"), "no flow proposer"),
                       (dict(eval_split="dev"), "eval_split must be one of"), (dict(eval_episodes=0), "eval_episodes"),
                       (dict(eval_every=-1), "eval_every")):
        with pytest.raises(ValueError, match=match):
            train(tiny(tmp_path, "bad", **bad))
    from comatrack.learning import grpo
    from comatrack.sim.episodes import SPLITS, SUITES

    assert (grpo.SUITES, grpo.SPLITS) == (SUITES, SPLITS)  # checked here without importing sim
    for name in ("lr", "kl", "noise_std"):
        with pytest.raises(ValueError, match=f"{name}=inf must be a finite number"):
            train(tiny(tmp_path, "bad", **{name: float("inf")}))
    init = tmp_path / "init.pt"
    init.write_bytes(Path(DEFAULT_CHECKPOINT).read_bytes())
    train(tiny(tmp_path, "run", iterations=2, stop_after=1, init=str(init)))
    with pytest.raises(ValueError, match="other arguments"):
        train(tiny(tmp_path, "run", iterations=2, noise_std=0.2, resume=True, init=str(init)))
    init.write_bytes((tmp_path / "run.pt").read_bytes())  # the KL reference file rewritten since
    with pytest.raises(ValueError, match="other arguments: init_sha256"):
        train(tiny(tmp_path, "run", iterations=2, resume=True, init=str(init)))
    state = torch.load(state_path(tmp_path / "run.pt"), weights_only=True)  # as a state from before the hash
    del state["args"]["init_sha256"]
    torch.save(state, state_path(tmp_path / "run.pt"))
    assert train(tiny(tmp_path, "run", iterations=2, resume=True, init=str(init)))["iteration"] == 2
    state_path(tmp_path / "run.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt or truncated"):
        load_state(state_path(tmp_path / "run.pt"))


def test_cli_trains_and_reports_bad_arguments(tmp_path, capsys) -> None:
    from comatrack.cli import main

    assert main(["train", "grpo", "--out", str(tmp_path / "g.pt"), "--suite", "nope"]) == 2
    assert "suite must name suites" in capsys.readouterr().err
    assert main(["train", "grpo", "--out", str(tmp_path / "g.pt"), "--iterations", "1", "--episodes", "1",
                 "--group", "2", "--max-steps", "5", "--quiet"]) == 0
    assert "trained 1 iteration(s)" in capsys.readouterr().out and (tmp_path / "g.pt").exists()


def test_start_states_take_the_suites_in_turn_and_the_competitive_one_runs_two_pipelines(tmp_path, monkeypatch) -> None:
    from comatrack.learning import grpo

    built, opponents = [], []
    original = grpo._Envs.__call__

    def spy(self, suite, episode):
        built.append((suite, episode.opponent is not None))
        env = original(self, suite, episode)
        if suite == "duel-competitive":
            assert env.opponent_policy_arg is self.opponent and self.opponent is not None
            opponents.append(self.opponent)
        return env

    monkeypatch.setattr(grpo._Envs, "__call__", spy)
    result = train(tiny(tmp_path, "mixed", suite="stt,duel-competitive", iterations=1, episodes=2, max_steps=6))
    assert built == [("stt", False), ("duel-competitive", True)]
    assert opponents and opponents[0].proposer.model is result["model"]  # self-play on the trained weights
    assert result["rows"][0]["rollouts"] == 4 and result["rows"][0]["samples"] > 0
