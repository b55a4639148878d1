"""``comatrack collect``: expert-labelled (condition, waypoints) pairs through the real perception and memory.

Each control step of an episode:

1. the collection policy (a :class:`~comatrack.policy.TrackingPolicy`, by default the ``learned`` preset)
   runs its detector, embedder, grounder and memory on the observation; its proposer slot holds a
   :class:`RecordingProposer` that captures the exact :class:`~comatrack.contract.ProposerInput` the
   policy builds, so the condition is the one the flow proposer sees at test time;
2. the condition is :func:`~comatrack.planning.condition.encode_condition` of that input, the label is the
   privileged expert's waypoint plan (5, 3) in the robot frame at this step;
3. the robot is driven by the expert, or with ``--dagger-policy`` by that policy with probability
   ``--beta`` per step (that policy's own perception and memory then build every condition, so the data
   follow the states it visits; the expert still labels every step).

Steps without a target belief (empty memory window), with a safe stop (bad sensor data) or whose input
cannot be encoded are **skipped** (not recorded): the flow proposer returns the stand-still plan there and
never samples, so they carry no training signal. Their count is in the manifest (``skipped``). With
``--max-belief-error M`` a step whose target belief lies more than M m from the true target is left out
too (``off_target`` in the manifest): the memory is locked on someone else there, and the expert's label,
which goes after the true target, cannot be told from the condition.

Output: ``DIR/shard_00000.npz`` ... (``np.savez``: ``conditions`` (N, D) float32, ``waypoints`` (N, 5, 3)
float32, ``episode`` (N,) int32, ``step`` (N,) int32, ``policy_drove`` (N,) bool; all plain arrays, load
with ``allow_pickle=False``) and ``DIR/manifest.json``. The same arguments give the same shards.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import zipfile
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from comatrack.contract import N_WAYPOINTS, SPLITS, SUITES, ProposerInput
from comatrack.geometry import world_to_body
from comatrack.planning.condition import ConditionConfig, condition_dim, encode_condition
from comatrack.planning.kinematics import hold_waypoints
from comatrack.policy import TrackingPolicy, load_policy, load_policy_config
from comatrack.registry import is_integer

MANIFEST = "manifest.json"
FORMAT = "comatrack.flow_dataset/1"


class RecordingProposer:
    """Proposer slot that keeps the last :class:`ProposerInput` it was given and delegates to ``inner``
    (or returns the stand-still plan when ``inner`` is ``None``)."""

    def __init__(self, inner: Any = None) -> None:
        self.inner = inner
        self.last_input: ProposerInput | None = None

    def reset(self) -> None:
        self.last_input = None
        reset = getattr(self.inner, "reset", None)
        if callable(reset):
            reset()

    def propose(self, inputs: ProposerInput) -> np.ndarray:
        self.last_input = inputs
        return hold_waypoints(N_WAYPOINTS) if self.inner is None else self.inner.propose(inputs)


@dataclass
class CollectArgs:
    """Arguments of one collection run."""

    out: str = "runs/flow-data"
    """folder for the shards and the manifest"""
    suite: str = "stt"
    """suite(s) to draw episodes from, comma-separated (e.g. stt,dt,duel-random)"""
    split: str = "train"
    """train, val or test"""
    episodes: int = 10
    """episodes per suite"""
    seed: int = 0
    """episode generator seed and DAgger coin seed"""
    perception: str = "learned"
    """preset or config file whose detector/embedder/grounder/memory build the conditions"""
    dagger_policy: str = ""
    """policy (preset or config file) that drives with probability beta; empty: the expert always drives"""
    beta: float = 0.5
    """probability per step that the DAgger policy drives"""
    expert_view_goals: bool = False
    """label with the expert's ``view_goals`` (see :class:`~comatrack.sim.expert.ExpertConfig`)"""
    expert_follow_distance: float = 2.25
    """metres behind the target the labelling expert stands (the benchmark's expert: 2.25)"""
    max_belief_error: float = 0.0
    """leave out steps whose target belief is farther than this (m) from the true target (0: keep all)"""
    max_steps: int = 0
    """cap on steps per episode (0: the episode's own cap)"""
    shard_size: int = 4096
    """samples per shard"""
    threads: int = 1
    """torch CPU threads"""
    quiet: bool = False
    """no progress bar"""


def _episodes(suite: str, split: str, count: int, seed: int):
    from comatrack.sim.generate import sample_episode

    return [sample_episode(suite, split, index, seed) for index in range(count)]


def _collection_policy(args: CollectArgs) -> tuple[TrackingPolicy, RecordingProposer]:
    """The policy whose perception and memory build the conditions, with a recorder in its proposer slot.

    With a DAgger policy that policy itself (its proposer and safety filter run: it may drive); otherwise
    ``args.perception`` with no proposer and no safety filter (the expert drives, their output is unused).
    """
    from comatrack import registry

    if args.dagger_policy:
        policy = load_policy(args.dagger_policy)
        recorder = RecordingProposer(policy.proposer)
        policy.proposer = recorder
        return policy, recorder
    config = load_policy_config(args.perception)
    recorder = RecordingProposer()
    return TrackingPolicy(config, stages={"proposer": recorder, "safety": registry.build("safety", "none")}), recorder


class _ShardWriter:
    def __init__(self, out: Path, size: int) -> None:
        self.out, self.size = out, size
        self.rows: dict[str, list] = {k: [] for k in ("conditions", "waypoints", "episode", "step", "policy_drove")}
        self.shards: list[dict[str, Any]] = []

    def add(self, **row: Any) -> None:
        for key, value in row.items():
            self.rows[key].append(value)
        if len(self.rows["conditions"]) >= self.size:
            self.flush()

    def flush(self) -> None:
        n = len(self.rows["conditions"])
        if n == 0:
            return
        name = f"shard_{len(self.shards):05d}.npz"
        arrays = {"conditions": np.stack(self.rows["conditions"]).astype(np.float32),
                  "waypoints": np.stack(self.rows["waypoints"]).astype(np.float32),
                  "episode": np.asarray(self.rows["episode"], dtype=np.int32),
                  "step": np.asarray(self.rows["step"], dtype=np.int32),
                  "policy_drove": np.asarray(self.rows["policy_drove"], dtype=bool)}
        tmp = self.out / (name + ".tmp.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, self.out / name)
        self.shards.append({"name": name, "samples": n})
        self.rows = {k: [] for k in self.rows}


def collect(args: CollectArgs) -> dict[str, Any]:
    """Run the collection; returns the manifest (also written to ``args.out/manifest.json``)."""
    from comatrack.sim import TrackEnv
    from comatrack.sim.expert import ExpertConfig

    suites = [s.strip() for s in args.suite.split(",") if s.strip()]
    if not suites:
        raise ValueError(f"suite={args.suite!r} names no suite; valid suites: {', '.join(SUITES)}")
    for suite in suites:
        if suite not in SUITES:
            raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(SUITES)}")
    if args.split not in SPLITS:
        raise ValueError(f"unknown split {args.split!r}; valid splits: {', '.join(SPLITS)}")
    if args.episodes < 1:
        raise ValueError(f"episodes={args.episodes} must be at least 1")
    if args.max_steps < 0:
        raise ValueError(f"max_steps={args.max_steps} must be >= 0 (0: the episode's own cap)")
    if args.shard_size < 1:
        raise ValueError(f"shard_size={args.shard_size} must be at least 1")
    if args.threads < 1:
        raise ValueError(f"threads={args.threads} must be at least 1")
    if not 0.0 <= args.beta <= 1.0:
        raise ValueError(f"beta={args.beta} must lie in [0, 1]")
    if not args.max_belief_error >= 0.0:
        raise ValueError(f"max_belief_error={args.max_belief_error} must be >= 0 (0: keep every step)")
    labels = ExpertConfig(follow_distance=args.expert_follow_distance, view_goals=args.expert_view_goals)
    import torch

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out={str(out)!r} is a file, not a folder")
    condition = ConditionConfig()
    policy, recorder = _collection_policy(args)
    jobs = [(suite, k, episode) for suite in suites
            for k, episode in enumerate(_episodes(suite, args.split, args.episodes, args.seed))]
    out.mkdir(parents=True, exist_ok=True)
    # once the run is set up (a bad argument has stopped it by now), an earlier collection's manifest and
    # shards go before any new shard is written: a run cut short must leave a folder that does not load,
    # never new shards under the old manifest
    (out / MANIFEST).unlink(missing_ok=True)
    for old in out.glob("shard_*.npz"):
        old.unlink()
    writer = _ShardWriter(out, args.shard_size)
    counts = {"steps": 0, "skipped": 0, "off_target": 0, "policy_steps": 0}
    progress = None
    if not args.quiet:
        from tqdm import tqdm

        progress = tqdm(total=len(jobs), desc="collecting", unit="ep")
    envs: dict[str, Any] = {}
    for job, (suite, k, episode) in enumerate(jobs):
        if suite not in envs:
            envs[suite] = TrackEnv(suite=suite, split=args.split, episodes=[episode], sensors="all",
                                   observe_segmentation=policy.config.needs_segmentation)
        env = envs[suite]
        obs, info = env.reset(options={"episode": episode})
        expert = env.expert(config=labels)
        coin = np.random.default_rng([int(args.seed), 0xDA66, job])
        policy.reset(episode.instruction)
        cap = args.max_steps or episode.max_steps
        for step in range(cap):
            label = expert.act()
            recorder.last_input = None
            policy_action = policy.act(obs)
            inputs = recorder.last_input
            action, drove = label.action, False
            if args.dagger_policy and coin.random() < args.beta:
                action, drove = policy_action, True
                counts["policy_steps"] += 1
            counts["steps"] += 1
            vector = None
            if inputs is not None and inputs.window:
                try:
                    vector = encode_condition(inputs, condition)
                except (ValueError, TypeError):
                    vector = None
            if vector is None:
                counts["skipped"] += 1
            elif args.max_belief_error and _belief_error(inputs, info) > args.max_belief_error:
                counts["off_target"] += 1
            else:
                writer.add(conditions=vector, waypoints=np.asarray(label.waypoints, dtype=np.float32),
                           episode=job, step=step, policy_drove=drove)
            obs, _, terminated, truncated, info = env.step(np.clip(np.asarray(action, dtype=float), -1.0, 1.0))
            if terminated or truncated:
                break
        if progress is not None:
            progress.update(1)
            progress.set_postfix(samples=sum(s["samples"] for s in writer.shards) + len(writer.rows["conditions"]))
    if progress is not None:
        progress.close()
    for env in envs.values():
        env.close()
    writer.flush()
    manifest = {"format": FORMAT, "shards": writer.shards, "samples": sum(s["samples"] for s in writer.shards),
                "suites": suites, "split": args.split, "episodes_per_suite": args.episodes, "seed": args.seed,
                "perception": _perception_source(args), "dagger_policy": args.dagger_policy or None,
                "beta": args.beta if args.dagger_policy else 0.0, "max_steps": args.max_steps,
                "expert": asdict(labels),
                "condition": asdict(condition), "condition_dim": condition_dim(condition),
                "horizon": N_WAYPOINTS, **counts}
    tmp = out / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, out / MANIFEST)
    return manifest


def _perception_source(args: CollectArgs) -> str:
    """The policy whose perception and memory built the conditions: the DAgger policy's own where one drives."""
    return args.dagger_policy or args.perception


def _belief_error(inputs: ProposerInput, info: dict[str, Any]) -> float:
    """Distance (m) between the latest target belief and the true target (the env's privileged info)."""
    truth = world_to_body(np.asarray(info["target_pose"], dtype=float)[:2], info["robot_pose"])
    return float(np.linalg.norm(np.asarray(inputs.window[-1].position, dtype=float) - truth))


def load_dataset(folder: str | Path) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """``(conditions (N, D) float32, waypoints (N, H, 3) float32, manifest)`` of a collection folder;
    shards load without pickle; a missing manifest or shard raises ``FileNotFoundError``, a damaged or
    inconsistent one ``ValueError``."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: run comatrack collect --out {folder} first")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is not valid JSON ({error})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ValueError(f"{path} is not a {FORMAT} manifest")
    missing = [key for key in ("shards", "condition_dim", "horizon") if key not in manifest]
    if missing:
        raise ValueError(f"{path} lacks {', '.join(missing)}")
    shards = manifest["shards"]
    if not isinstance(shards, list) or not all(isinstance(e, dict) and isinstance(e.get("name"), str)
                                               and is_integer(e.get("samples")) for e in shards):
        raise ValueError(f"{path}: shards must be a list of {{name, samples}} entries, got {shards!r}"[:300])
    conditions, waypoints = [], []
    for shard in shards:
        shard_path = folder / shard["name"]
        if not shard_path.exists():
            raise FileNotFoundError(f"{shard_path} is missing (the manifest lists it)")
        try:
            with np.load(shard_path, allow_pickle=False) as data:
                c, w = data["conditions"], data["waypoints"]
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as error:
            raise ValueError(f"{shard_path} cannot be read as a shard: {error}") from None
        if len(c) != shard["samples"] or len(w) != shard["samples"]:
            raise ValueError(f"{shard['name']} holds {len(c)} samples, the manifest says {shard['samples']}")
        if c.shape[1] != manifest["condition_dim"] or w.shape[1:] != (manifest["horizon"], 3):
            raise ValueError(f"{shard['name']} has shapes {c.shape}, {w.shape}; manifest expects "
                             f"(N, {manifest['condition_dim']}) and (N, {manifest['horizon']}, 3)")
        conditions.append(c)
        waypoints.append(w)
    if not conditions:
        raise ValueError(f"{folder} holds no samples")
    return np.concatenate(conditions), np.concatenate(waypoints), manifest


def label_experts(manifests: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Who labelled the collections of ``manifests``: one ``{"expert": config, "suites": [...]}`` per
    distinct expert config, in order of first appearance; ``config`` is ``None`` for a folder collected
    before manifests recorded it (labelled by the default expert, 2.25 m behind the target)."""
    out: list[dict[str, Any]] = []
    for manifest in manifests:
        expert = manifest.get("expert")
        entry = next((e for e in out if e["expert"] == expert), None)
        if entry is None:
            entry = {"expert": expert, "suites": []}
            out.append(entry)
        entry["suites"] += [s for s in manifest.get("suites", []) if s not in entry["suites"]]
    return out


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="comatrack collect", description=__doc__.split("\n\n")[0])
    for f in fields(CollectArgs):
        flag = "--" + f.name.replace("_", "-")
        doc = _DOCS.get(f.name, "")
        if f.type in (bool, "bool"):
            parser.add_argument(flag, action="store_true", help=doc)
        else:
            kind = {"int": int, "float": float, "str": str}[f.type if isinstance(f.type, str) else f.type.__name__]
            parser.add_argument(flag, type=kind, default=f.default, help=f"{doc} (default {f.default!r})")
    return parser


_DOCS = {"out": "folder for the shards and the manifest (an earlier collection there is replaced)", "suite": "suite(s), comma-separated",
         "split": "train, val or test", "episodes": "episodes per suite",
         "seed": "episode generator seed and DAgger coin seed",
         "perception": "preset/config whose perception and memory build the conditions",
         "dagger_policy": "policy that drives with probability --beta (expert labels)",
         "beta": "DAgger probability per step", "max_steps": "cap on steps per episode (0: the episode's own cap)",
         "max_belief_error": "leave out steps whose target belief is farther than this (m) from the true "
                             "target (0: keep all)",
         "expert_view_goals": "label with the expert that keeps people out of its line of sight",
         "expert_follow_distance": "metres behind the target the labelling expert stands",
         "shard_size": "samples per shard", "threads": "torch CPU threads", "quiet": "no progress bar"}


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        manifest = collect(CollectArgs(**vars(args)))
    except (ValueError, KeyError, OSError) as error:
        print(f"comatrack collect: error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {manifest['samples']} samples in {len(manifest['shards'])} shard(s) to {args.out} "
          f"({manifest['skipped']} of {manifest['steps']} steps skipped: no target belief"
          + (f"; {manifest['off_target']} left out: belief off the target)" if args.max_belief_error else ")"))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
