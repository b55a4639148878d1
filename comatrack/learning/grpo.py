"""``comatrack train grpo``: group-relative policy optimisation (GRPO) of the flow proposer in closed loop.

The CoMaTrack recipe after SFT (DESIGN §5), on the ``flow`` proposer inside a full pipeline (by default
the ``learned`` preset: its perception, memory and safety filter run unchanged). Each iteration:

1. **Rollouts.** For each of ``episodes`` start states (train-split episodes, drawn in order, the suites
   taken in turn) the policy runs ``group`` rollouts that differ only in the proposer's sampling noise:
   wherever the flow samples a plan (not where it falls back to the stand-still plan or, with
   ``seek_sight``, to pursuit's viewpoint plan), it draws a noisy Euler chain from the noise mean
   (:meth:`~comatrack.planning.flow_proposer.FlowProposer.propose_stochastic` at temperature 0, so the
   rollout is the deployed proposer plus per-step Gaussian noise ``noise_std`` in normalised units).
   Rewards are the environment's (the paper's tracker reward, :mod:`comatrack.sim.rewards`).
2. **Group-relative advantages** over trajectory segments of ``segment`` steps (T_group = 10): segment
   ``k`` of a rollout has the return ``R_k = S_k + segment_discount * R_{k+1}`` (``S_k`` its rewards'
   sum; ``segment_discount = 0`` scores each segment alone), and its advantage is ``R_k`` standardised
   over the group's rollouts that reached segment ``k`` (0 where fewer than two did, or all are equal).
   Every sampled step of the segment carries it.
3. **Update**, ``epochs`` passes in minibatches of ``batch`` sampled steps: each Euler step of a chain is one
   Gaussian action, with the clipped ratio ``r = exp(log p_theta - log p_old)`` (``clip`` = epsilon) and
   ``kl`` (lambda_KL) times the k3 estimate of KL(pi_theta || pi_SFT) against the initial weights::

       L = -mean(min(r A, clip(r, 1 - eps, 1 + eps) A)) + lambda_KL mean(exp(q) - q - 1),  q = log p_SFT - log p_theta.

   The exploration noise is fixed, so the policy's entropy is a constant and the paper's
   ``-lambda_ent H`` term has no gradient; ``noise_std`` sets the exploration instead.

**Multi-agent** (CoMaTrack's competitive GRPO): in ``duel-competitive`` episodes the opponent robot runs the
same pipeline with the weights being trained (without exploration noise), so the tracker is optimised
against the current version of itself, as ``comatrack bench`` pits the same policy against itself;
only the tracker's steps are trained (the opponent's objective, 1.25 m from the target, differs and the
proposer's condition carries no role). Any other suite trains the single-agent tracker.

Every iteration writes, atomically: ``OUT`` (a proposer checkpoint: ``--set proposer.checkpoint=OUT``),
``OUT.state.pt`` (weights, optimiser, iteration, arguments, log) and ``OUT.csv`` (one row per
iteration). ``--resume`` continues from the state and ends with the weights of an uninterrupted run: every
random draw is seeded from ``seed`` and the iteration. Runs on the CPU.

**Learning curve.** The rollouts' returns are no curve: every iteration starts from other episodes (and
their ``success_rate`` counts only rollouts that reached their episode's end, not those ``max_steps``
cut). With ``eval_every`` N, the deployed pipeline (no exploration noise; in duel-competitive against the
same weights) is scored on the same held-out episodes (the first ``eval_episodes`` of ``eval_split`` for each
trained suite, capped at ``max_steps`` like the rollouts) before the first iteration and after every Nth:
``eval_SR``, ``eval_TR``, ``eval_CR`` (percent, pooled over the suites, as ``comatrack bench`` computes
them) in the log, the initial weights' in a row of iteration 0. Scoring draws nothing from the training
run's random streams, so it never changes the weights.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from comatrack.contract import SPLITS, SUITES, ProposerInput
from comatrack.learning import runs
from comatrack.learning.runs import log_path, state_path
from comatrack.planning.flow_proposer import DEFAULT_CHECKPOINT, FlowProposer, StochasticProposal
from comatrack.policy import TrackingPolicy
from comatrack.registry import is_finite_number

STATE_FORMAT = "comatrack.flow_grpo_state/1"
RESUME_KEYS = ("init", "suite", "split", "policy", "episodes", "group", "segment", "segment_discount",
               "max_steps", "noise_std", "clip", "kl", "lr", "epochs", "batch", "grad_clip", "seed")
"""Arguments a resumed run must share with the run it continues."""
LOG_FIELDS = ("iteration", "rollouts", "samples", "mean_return", "success_rate", "mean_steps", "loss", "kl",
              "clip_fraction", "seconds", "eval_episodes", "eval_SR", "eval_TR", "eval_CR", "eval_seconds")


@dataclass
class GRPOArgs:
    """Arguments of one GRPO run."""

    out: str = "runs/flow_grpo.pt"
    """proposer checkpoint to write (resume state and CSV log go next to it)"""
    init: str = DEFAULT_CHECKPOINT
    """flow checkpoint to start from; also the KL reference (pi_SFT)"""
    suite: str = "stt"
    """suite(s) of the start states, comma-separated (duel-competitive: multi-agent)"""
    split: str = "train"
    """split the start states are drawn from"""
    policy: str = "learned"
    """preset or config file of the pipeline around the flow proposer"""
    iterations: int = 10
    """rollout-and-update rounds"""
    episodes: int = 2
    """start states per iteration"""
    group: int = 4
    """rollouts per start state (the group of GRPO)"""
    segment: int = 10
    """steps per trajectory segment (T_group)"""
    segment_discount: float = 0.5
    """weight of the next segment's return in a segment's return (0: each segment alone)"""
    max_steps: int = 0
    """cap on steps per rollout (0: the episode's own cap)"""
    noise_std: float = 0.1
    """exploration noise per Euler step (normalised waypoint units)"""
    clip: float = 0.2
    """ratio clip epsilon"""
    kl: float = 0.05
    """weight of KL(pi_theta || pi_SFT)"""
    lr: float = 1e-5
    """Adam learning rate"""
    epochs: int = 2
    """passes over each iteration's samples"""
    batch: int = 256
    """sampled steps per optimiser step"""
    grad_clip: float = 1.0
    """gradient-norm clip"""
    seed: int = 0
    """seed of the start states, the exploration noise and the minibatch order"""
    resume: bool = False
    """continue from OUT.state.pt"""
    stop_after: int = 0
    """end this run after this many iterations (continue later with --resume); 0: to the end"""
    eval_every: int = 0
    """score the deployed proposer on held-out episodes before the first and after every this many
    iterations (0: never)"""
    eval_episodes: int = 10
    """held-out episodes per trained suite in each evaluation (the first ones of ``eval_split``)"""
    eval_split: str = "val"
    """split of the held-out episodes"""
    threads: int = 1
    """torch CPU threads"""
    quiet: bool = False
    """no progress bar"""

    def validate(self) -> list[str]:
        """The suites named by ``suite``; raises ``ValueError`` naming the first bad argument."""
        suites = [s.strip() for s in self.suite.split(",") if s.strip()]
        if not suites or any(s not in SUITES for s in suites):
            raise ValueError(f"suite must name suites among {', '.join(SUITES)}, got {self.suite!r}")
        for name in ("iterations", "episodes", "segment", "epochs", "batch"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be at least 1")
        if self.group < 2:
            raise ValueError(f"group={self.group} must be at least 2 (advantages are relative to the group)")
        for name in ("segment_discount", "noise_std", "clip", "kl", "lr", "grad_clip"):
            if not is_finite_number(getattr(self, name)):
                raise ValueError(f"{name}={getattr(self, name)!r} must be a finite number")
        checks = {"segment_discount": 0.0 <= self.segment_discount <= 1.0, "max_steps": self.max_steps >= 0,
                  "noise_std": self.noise_std > 0, "clip": 0.0 < self.clip < 1.0, "kl": self.kl >= 0,
                  "lr": self.lr > 0, "grad_clip": self.grad_clip > 0, "stop_after": self.stop_after >= 0,
                  "eval_every": self.eval_every >= 0, "eval_episodes": self.eval_episodes >= 1}
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"{name}={getattr(self, name)!r} is out of range")
        for name in ("split", "eval_split"):
            if getattr(self, name) not in SPLITS:
                raise ValueError(f"{name} must be one of {', '.join(SPLITS)}, got {getattr(self, name)!r}")
        return suites


class ExploringFlowProposer:
    """Proposer slot for GRPO rollouts around a :class:`FlowProposer`: a noisy chain (kept in ``last``)
    wherever the flow would sample, the flow's own fallback plan elsewhere (then ``last`` is ``None``)."""

    def __init__(self, flow: FlowProposer, noise_std: float) -> None:
        self.flow = flow
        self.noise_std = float(noise_std)
        self.seed = 0
        """Seed of the next episode's noise (set before each rollout)."""
        self.last: StochasticProposal | None = None

    def reset(self) -> None:
        self.flow.reset(self.seed)
        self.last = None

    def propose(self, inputs: ProposerInput) -> np.ndarray:
        self.last = None
        plan = self.flow.fallback_plan(inputs)
        if plan is not None:
            return plan
        self.last = self.flow.propose_stochastic([inputs], self.noise_std, temperature=0.0)
        return self.last.waypoints[0]


@dataclass
class Rollout:
    """One closed-loop episode: ``rewards`` (T,), the sampled steps' ``steps`` (M,) with their
    ``conditions`` (M, D) and ``chains`` (M, K+1, d), and the outcome."""

    rewards: np.ndarray
    steps: np.ndarray
    conditions: torch.Tensor
    chains: torch.Tensor
    success: bool


def segment_advantages(rewards: Sequence[np.ndarray], segment: int, discount: float) -> list[np.ndarray]:
    """Per rollout of one group, the advantage (T_g,) of every step: its segment's return
    ``R_k = S_k + discount * R_{k+1}`` standardised over the rollouts that reached segment ``k``."""
    returns = []
    for r in rewards:
        sums = np.add.reduceat(np.asarray(r, dtype=float), np.arange(0, len(r), segment)) if len(r) else np.zeros(0)
        ret = np.zeros_like(sums)
        running = 0.0
        for k in range(len(sums) - 1, -1, -1):
            running = sums[k] + discount * running
            ret[k] = running
        returns.append(ret)
    longest = max((len(r) for r in returns), default=0)
    advantages = [np.zeros(len(r)) for r in returns]
    for k in range(longest):
        members = [g for g, r in enumerate(returns) if len(r) > k]
        values = np.array([returns[g][k] for g in members])
        spread = values.std()
        if len(members) < 2 or spread < 1e-8:
            continue
        for g, v in zip(members, values):
            advantages[g][k] = (v - values.mean()) / spread
    return [np.repeat(a, segment)[: len(r)] for a, r in zip(advantages, rewards)]


def grpo_loss(model: torch.nn.Module, chains: torch.Tensor, conditions: torch.Tensor, old: torch.Tensor,
              reference: torch.Tensor, advantages: torch.Tensor, noise_std: float, clip: float,
              kl_weight: float) -> tuple[torch.Tensor, dict[str, float]]:
    """The clipped surrogate plus KL penalty over a minibatch (B sampled steps, K Euler steps each);
    ``old`` and ``reference`` (B, K) are the per-step log-densities under the rollout's and the SFT
    weights, ``advantages`` (B,)."""
    new = model.step_log_probs(chains, conditions, noise_std)
    ratio = torch.exp(new - old)
    a = advantages[:, None]
    surrogate = torch.minimum(ratio * a, torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * a).mean()
    q = reference - new
    kl = (torch.exp(q) - q - 1.0).mean()
    loss = -surrogate + kl_weight * kl
    return loss, {"kl": float(kl.detach()), "clip_fraction": float(((ratio - 1.0).abs() > clip).float().mean())}


def load_state(path: str | Path) -> dict[str, Any]:
    """The resume state at ``path`` (``weights_only=True``); ``ValueError`` if it is corrupt or foreign."""
    return runs.load_state(path, STATE_FORMAT, "GRPO")


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def _policy(args: GRPOArgs) -> TrackingPolicy:
    """The pipeline of ``args.policy`` with its proposer loaded from ``args.init``."""
    from comatrack.policy import load_policy_config

    config = load_policy_config(args.policy)
    if config.proposer is None or config.proposer.name != "flow":
        raise ValueError(f"policy {args.policy!r} has no flow proposer to train")
    return TrackingPolicy(config.with_overrides([f"proposer.checkpoint={json.dumps(str(args.init))}"]))


def rollout(env: Any, episode: Any, policy: TrackingPolicy, explorer: ExploringFlowProposer, seed: int,
            max_steps: int) -> Rollout:
    """Run ``policy`` (whose proposer slot holds ``explorer``) through ``episode`` with noise ``seed``."""
    obs, _ = env.reset(options={"episode": episode})
    explorer.seed = seed
    policy.reset(episode.instruction)
    rewards, steps, conditions, chains = [], [], [], []
    info: dict[str, Any] = {}
    for step in range(max_steps or episode.max_steps):
        explorer.last = None  # a step that stops before the proposer runs leaves it empty
        action = policy.act(obs)
        sample = explorer.last
        if sample is not None and policy.last_debug is not None and policy.last_debug.safe_stop is None:
            steps.append(step)
            conditions.append(sample.conditions[0])
            chains.append(sample.chain[0])
        obs, reward, terminated, truncated, info = env.step(action)
        rewards.append(float(reward))
        if terminated or truncated:
            break
    model = explorer.flow.model.config
    return Rollout(np.asarray(rewards), np.asarray(steps, dtype=int),
                   torch.stack(conditions) if conditions else torch.zeros(0, model.cond_dim),
                   torch.stack(chains) if chains else torch.zeros(0, explorer.flow.config.n_steps + 1,
                                                                   3 * model.horizon),
                   bool(info.get("outcome", {}).get("success", False)))


class _Envs:
    """One environment per suite, built on first use (the competitive one with the opponent pipeline)."""

    def __init__(self, split: str, policy: TrackingPolicy, opponent: TrackingPolicy | None) -> None:
        self.split, self.opponent, self.envs = split, opponent, {}
        self.segmentation = policy.config.needs_segmentation

    def __call__(self, suite: str, episode: Any) -> Any:
        from comatrack.sim import TrackEnv

        if suite not in self.envs:
            self.envs[suite] = TrackEnv(suite=suite, split=self.split, episodes=[episode], sensors="all",
                                        observe_segmentation=self.segmentation,
                                        opponent_policy=self.opponent if suite == "duel-competitive" else None)
        return self.envs[suite]

    def close(self) -> None:
        for env in self.envs.values():
            env.close()


class HeldOutEvaluation:
    """The deployed pipeline, sharing ``model``'s weights (the opponent's too, in duel-competitive), on the
    first ``args.eval_episodes`` episodes of ``args.eval_split`` of each suite in ``suites``."""

    def __init__(self, args: GRPOArgs, suites: Sequence[str], model: torch.nn.Module) -> None:
        from comatrack.sim import TrackEnv

        self.episodes = int(args.eval_episodes)
        self.policy = _policy(args)
        self.policy.proposer.model = model
        opponent = None
        if "duel-competitive" in suites:
            opponent = _policy(args)
            opponent.proposer.model = model
        segmentation = self.policy.config.needs_segmentation
        self.envs = [TrackEnv(suite=suite, split=args.eval_split, sensors="all", observe_segmentation=segmentation,
                              max_steps=args.max_steps or None,
                              opponent_policy=opponent if suite == "duel-competitive" else None)
                     for suite in suites]

    def __call__(self) -> dict[str, str]:
        """The log fields of one evaluation: episodes, SR / TR / CR (percent) and seconds."""
        from comatrack.sim.bench import evaluate

        began = time.perf_counter()
        summary = evaluate(self.envs, self.policy, self.episodes)  # on one torch thread, as bench workers run
        return {"eval_episodes": summary["episodes"], "eval_SR": f"{summary['SR']:.2f}",
                "eval_TR": f"{summary['TR']:.2f}", "eval_CR": f"{summary['CR']:.2f}",
                "eval_seconds": f"{time.perf_counter() - began:.1f}"}

    def close(self) -> None:
        for env in self.envs:
            env.close()


def train(args: GRPOArgs) -> dict[str, Any]:
    """Run (or resume) GRPO; returns ``{"iteration", "rows" (the log), "out", "model"}``."""
    suites = args.validate()
    torch.set_num_threads(max(1, int(args.threads)))
    policy = _policy(args)
    flow = policy.proposer
    model = flow.model
    reference = copy.deepcopy(model).eval()
    for p in reference.parameters():
        p.requires_grad_(False)
    explorer = ExploringFlowProposer(flow, args.noise_std)
    policy.proposer = explorer
    opponent = None
    if "duel-competitive" in suites:  # the same pipeline, sharing the trained weights, noise-free
        opponent = _policy(args)
        opponent.proposer.model = model
    optimiser = torch.optim.Adam(model.net.parameters(), lr=args.lr)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # the KL reference is the init file's weights: a resumed run must start from the same file contents
    run_args = {**{key: getattr(args, key) for key in RESUME_KEYS}, "init_sha256": runs.file_digest(args.init)}
    start, rows = 0, []
    if args.resume and state_path(out).exists():
        state = load_state(state_path(out))
        compared = run_args if "init_sha256" in state["args"] else {k: v for k, v in run_args.items()
                                                                     if k != "init_sha256"}  # an older state
        runs.require_same_arguments(state_path(out), state["args"], compared)
        try:
            model.load_state_dict(state["model"])
            optimiser.load_state_dict(state["optimizer"])
        except (RuntimeError, KeyError, ValueError) as error:
            raise ValueError(f"{state_path(out)} does not match this model: {error}") from error
        start, rows = int(state["iteration"]), list(state["log"])
    end = args.iterations if args.stop_after == 0 else min(args.iterations, start + args.stop_after)
    progress = None
    if not args.quiet:
        from tqdm import tqdm

        progress = tqdm(total=(end - start) * args.episodes * args.group, desc="grpo rollouts", unit="ep")
    envs = _Envs(args.split, policy, opponent)
    evaluation = HeldOutEvaluation(args, suites, model) if args.eval_every else None
    try:
        if evaluation is not None and start == 0:  # the initial weights: the curve's first point
            model.eval()
            rows.append({"iteration": 0, "rollouts": 0, "samples": 0, **evaluation()})
        for iteration in range(start, end):
            began = time.perf_counter()
            model.eval()
            group_runs = [_group(args, suites, iteration, k, envs, policy, explorer, progress)
                          for k in range(args.episodes)]
            batches = [(r.chains, r.conditions, torch.as_tensor(a[r.steps], dtype=torch.float32))
                       for group in group_runs for r, a in group if len(r.steps)]
            stats = _update(model, reference, batches, args, _seed(args.seed, iteration, 0xC0DE), optimiser)
            done = [r for group in group_runs for r, _ in group]
            rows.append({"iteration": iteration + 1, "rollouts": len(done),
                         "samples": sum(len(c) for c, _, _ in batches),
                         "mean_return": f"{np.mean([r.rewards.sum() for r in done]):.4f}",
                         "success_rate": f"{np.mean([r.success for r in done]):.4f}",
                         "mean_steps": f"{np.mean([len(r.rewards) for r in done]):.1f}", "loss": f"{stats['loss']:.6f}",
                         "kl": f"{stats['kl']:.6f}", "clip_fraction": f"{stats['clip_fraction']:.4f}",
                         "seconds": f"{time.perf_counter() - began:.1f}"})
            if evaluation is not None and (iteration + 1) % args.eval_every == 0:
                rows[-1].update(evaluation())
            if progress is not None:
                progress.set_postfix(iteration=iteration + 1, mean_return=rows[-1]["mean_return"],
                                     **({"eval_SR": rows[-1]["eval_SR"]} if "eval_SR" in rows[-1] else {}))
            runs.save_proposer(model, out, flow.condition, {"grpo_iteration": iteration + 1, "args": run_args})
            runs.save_state({"format": STATE_FORMAT, "iteration": iteration + 1, "args": run_args,
                             "model": model.state_dict(), "optimizer": optimiser.state_dict(), "log": rows},
                            state_path(out))
            runs.write_log(log_path(out), rows, LOG_FIELDS)
    finally:
        envs.close()
        if evaluation is not None:
            evaluation.close()
        if progress is not None:
            progress.close()
    model.eval()
    return {"iteration": end, "rows": rows, "out": str(out), "model": model}


def _group(args: GRPOArgs, suites: list[str], iteration: int, k: int, envs: _Envs, policy: TrackingPolicy,
           explorer: ExploringFlowProposer, progress: Any) -> list[tuple[Rollout, np.ndarray]]:
    """The ``args.group`` rollouts of start state ``k`` of ``iteration``, each with its steps' advantages."""
    from comatrack.sim.generate import sample_episode

    index = iteration * args.episodes + k
    suite = suites[index % len(suites)]
    episode = sample_episode(suite, args.split, index // len(suites), args.seed)
    env = envs(suite, episode)
    group = []
    for g in range(args.group):
        group.append(rollout(env, episode, policy, explorer, _seed(args.seed, iteration, k, g), args.max_steps))
        if progress is not None:
            progress.update(1)
    return list(zip(group, segment_advantages([r.rewards for r in group], args.segment, args.segment_discount)))


def _update(model: torch.nn.Module, reference: torch.nn.Module, batches: list, args: GRPOArgs, seed: int,
            optimiser: torch.optim.Optimizer) -> dict[str, float]:
    """``args.epochs`` passes of clipped-ratio updates over one iteration's sampled steps."""
    if not batches:
        return {"loss": 0.0, "kl": 0.0, "clip_fraction": 0.0}
    chains = torch.cat([c for c, _, _ in batches])
    conditions = torch.cat([c for _, c, _ in batches])
    advantages = torch.cat([a for _, _, a in batches])
    with torch.no_grad():
        old = model.step_log_probs(chains, conditions, args.noise_std)
        ref = reference.step_log_probs(chains, conditions, args.noise_std)
    generator = torch.Generator().manual_seed(seed)
    model.train()
    losses, kls, clips = [], [], []
    for _ in range(args.epochs):
        order = torch.randperm(len(chains), generator=generator)
        for first in range(0, len(chains), args.batch):
            index = order[first:first + args.batch]
            loss, stats = grpo_loss(model, chains[index], conditions[index], old[index], ref[index], advantages[index],
                                    args.noise_std, args.clip, args.kl)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.net.parameters(), args.grad_clip)
            optimiser.step()
            losses.append(float(loss.detach()))
            kls.append(stats["kl"])
            clips.append(stats["clip_fraction"])
    model.eval()
    return {"loss": float(np.mean(losses)), "kl": float(np.mean(kls)), "clip_fraction": float(np.mean(clips))}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``comatrack train grpo`` flags, one per :class:`GRPOArgs` field."""
    defaults = GRPOArgs()
    parser.add_argument("--out", required=True, help="proposer checkpoint to write (state and CSV log next to it)")
    for f in fields(GRPOArgs):
        if f.name == "out":
            continue
        flag = "--" + f.name.replace("_", "-")
        if f.name in ("resume", "quiet"):
            parser.add_argument(flag, action="store_true", help=_FLAG_HELP[f.name])
        else:
            value = getattr(defaults, f.name)
            parser.add_argument(flag, type=type(value), default=value,
                                help=f"{_FLAG_HELP[f.name]} (default {value})".replace("%", "%%"))


_FLAG_HELP = {
    "init": "flow checkpoint to start from, also the KL reference", "suite": "suite(s), comma-separated "
    "(duel-competitive: multi-agent)", "split": "split of the start states", "policy": "preset or config "
    "file around the flow proposer", "iterations": "rollout-and-update rounds", "episodes": "start states per "
    "iteration", "group": "rollouts per start state", "segment": "steps per trajectory segment (T_group)",
    "segment_discount": "weight of the next segment's return", "max_steps": "cap on steps per rollout (0: the "
    "episode's)", "noise_std": "exploration noise per Euler step (normalised)", "clip": "ratio clip epsilon",
    "kl": "weight of KL to the initial weights", "lr": "Adam learning rate", "epochs": "passes over each "
    "iteration's samples", "batch": "sampled steps per optimiser step", "grad_clip": "gradient-norm clip",
    "seed": "seed of start states, noise and batch order", "resume": "continue from OUT.state.pt",
    "stop_after": "end this run after N iterations (continue with --resume); 0: to the end",
    "eval_every": "score the deployed proposer on held-out episodes first and every N iterations (0: never)",
    "eval_episodes": "held-out episodes per suite in each evaluation", "eval_split": "split of the held-out episodes",
    "threads": "torch CPU threads", "quiet": "no progress bar"}


def run(namespace: argparse.Namespace) -> int:
    """``comatrack train grpo`` on parsed arguments."""
    values = {f.name: getattr(namespace, f.name) for f in fields(GRPOArgs)}
    try:
        result = train(GRPOArgs(**values))
    except (ValueError, KeyError, OSError) as error:
        message = error.args[0] if isinstance(error, KeyError) else error
        print(f"comatrack train grpo: error: {message}", file=sys.stderr)
        return 2
    last = result["rows"][-1] if result["rows"] else {}
    print(f"trained {result['iteration']} iteration(s); last: mean return {last.get('mean_return', 'n/a')}, "
          f"rollout success {last.get('success_rate', 'n/a')}, KL {last.get('kl', 'n/a')}; wrote {result['out']}")
    scored = [row for row in result["rows"] if "eval_SR" in row]
    if scored:
        print("held-out SR / TR / CR by iteration: " + ", ".join(
            f"{row['iteration']}: {row['eval_SR']} / {row['eval_TR']} / {row['eval_CR']}" for row in scored))
    return 0


__all__ = ["GRPOArgs", "ExploringFlowProposer", "HeldOutEvaluation", "Rollout", "segment_advantages", "grpo_loss",
           "rollout", "train", "load_state", "state_path", "log_path", "add_arguments", "run"]
