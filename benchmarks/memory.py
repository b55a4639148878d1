"""Memory benchmarks: per-step update cost, and identity metrics on simulator episodes.

Timing (default): plays one synthetic stream (ten look-alike walkers around a robot that turns in place, one
opponent robot) through each memory and prints the median and 90th-percentile wall time of ``update``
(goal: <= 1 ms on one core). Run ``taskset -c 0 python benchmarks/memory.py [--steps 600] [--repeats 5]``.

Identity (``--sim SUITE``): drives ``--episodes`` episodes of a split with the privileged expert (or, with
``--drive POLICY``, with that policy: its own stages' detections are recorded, and ``kalman``'s replay with
its memory settings is the policy's closed-loop identity, ``--against`` a counterfactual on the same
inputs), records
what the detector (``--detector oracle|classical|cnn``), embedder (``--embedder``, default hsv) and grounder
(``--grounder``, default keyword; the learned pipeline's are ``cnn`` and ``text``) report each step
with :class:`comatrack.memory.evaluation.EpisodeRecorder` (ground truth from the oracle's ``seg_id`` or,
for other detectors, from the segmentation pixels under each detection's box, so a noisy floor point does
not change who was detected; ``--radius R`` relabels by floor position within R m instead), replays the
episodes through ``kalman`` and ``none`` and prints the fraction of steps on the true target (and the
strict fraction, where a coasting lock counts only while the target is undetected), identity switches per
episode and belief position error (the first with a 95 % bootstrap interval over episodes);
``--against key=value,...`` replays ``kalman`` with those parameters too and compares the two episode by
episode (on 40 AT val episodes the interval is about 14 points wide, so compare runs this way); ``--slips``
counts the steps where ``kalman``'s lock leaves the target, by how (moved to another track, or its track
took someone else's detection while the target was unseen or detected elsewhere). E.g. ``python
benchmarks/memory.py --sim at --detector oracle --episodes 20 --cache /tmp/at_oracle.npz`` (10-25 s an
episode with the oracle on one core; with ``--cache`` the recording is saved, and replayed in seconds on the
next run). This script joins sim and stages; the memory package itself never imports sim.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from dataclasses import replace

import numpy as np

from comatrack.memory.synthetic import Walker, appearance, crowd, line, render
from comatrack.registry import build


def stream(steps: int, people: int = 10, seed: int = 0):
    """Ten walkers (and one robot) kept within 1.5-6 m of a robot yawing at 0.5 rad/s."""
    rng = np.random.default_rng(seed)
    walkers = crowd(rng, people, steps, radius=4.0, speed=0.8, clones=True)
    for w in walkers:  # fold each path into an annulus around the robot so all ten stay in view
        r = np.hypot(w.path[:, 0], w.path[:, 1])
        scale = np.clip(r, 1.5, 6.0) / np.maximum(r, 1e-6)
        w.path = w.path * scale[:, None]
    walkers.append(Walker(99, line((1.2, 0.6), (0.0, 0.0), steps), appearance(rng), label="robot"))
    t = np.arange(steps) * 0.1
    poses = np.column_stack([np.zeros(steps), np.zeros(steps), 0.5 * t])
    return render(walkers, poses, rng, target_id=0)


def time_memory(name: str, episode, repeats: int) -> list[float]:
    memory = build("memory", name)
    per_step: list[float] = []
    for _ in range(repeats):
        memory.reset()
        for dets, g, odo in zip(episode.detections, episode.grounding, episode.odometry):
            t0 = time.perf_counter()
            memory.update(dets, g, odo)
            per_step.append(time.perf_counter() - t0)
    return per_step


def box_identity(segmentation, det, min_share: float = 0.2):
    """The person/robot segmentation id covering most of a detection's box (at least ``min_share`` of it),
    else None: the identity of a non-oracle detection, independent of its floor-point error."""
    from comatrack.contract import SEG_PERSON_BASE

    if segmentation is None or det.box is None or det.view not in segmentation:
        return None
    seg = np.asarray(segmentation[det.view])
    h, w = seg.shape
    x0, y0, x1, y1 = det.box
    c0, c1 = int(np.clip(np.floor(x0), 0, w)), int(np.clip(np.ceil(x1), 0, w))
    r0, r1 = int(np.clip(np.floor(y0), 0, h)), int(np.clip(np.ceil(y1), 0, h))
    patch = seg[r0:r1, c0:c1].ravel()
    if patch.size == 0:
        return None
    ids, counts = np.unique(patch[patch >= SEG_PERSON_BASE], return_counts=True)
    if ids.size == 0 or counts.max() < min_share * patch.size:
        return None
    return int(ids[np.argmax(counts)])


def record_sim(suite: str, split: str, detector_name: str, episodes: int, max_steps: int | None = None,
               embedder_name: str = "hsv", grounder_name: str = "keyword", drive: str | None = None,
               detector_params: dict | None = None):
    """Simulator episodes recorded as memory-evaluation episodes (imports sim lazily): driven by the
    privileged expert, or with ``drive`` (a policy name or config path) by that policy, recording the
    detections and scores its own stages gave its memory (then ``detector_name`` and the others are unused);
    ``detector_params``: parameters of the expert-driven recording's detector."""
    import comatrack.perception  # noqa: F401  (registers the perception stages)
    from comatrack.contract import Observation
    from comatrack.geometry import world_to_body
    from comatrack.memory.evaluation import EpisodeRecorder
    from comatrack.sim.env import TrackEnv

    env = TrackEnv(suite=suite, split=split, observe_segmentation=True, episode_count=episodes, max_steps=max_steps)
    if drive is None:
        driver = env.expert()
        detector = build("detector", detector_name, **(detector_params or {}))
        embedder = build("embedder", embedder_name)
        grounder = build("grounder", grounder_name)
    else:
        from comatrack.policy import load_policy

        driver = load_policy(drive)
        detector_name = driver.config.detector.name
    out = []
    for index in range(episodes):
        obs, info = env.reset(options={"episode_index": index})
        driver.reset()
        recorder = EpisodeRecorder(info["target_seg_id"])
        while True:
            o = Observation.from_dict(obs)
            action = driver(obs, info)
            if drive is None:
                raw = detector.detect(o)
                dets = embedder.embed(o, [d for d in raw if d.box is not None]) + [d for d in raw if d.box is None]
                scores = grounder.score(o.instruction, o, dets)
            else:  # what the policy's memory was given this step (nothing on a safe stop)
                dets, scores = list(driver.last_debug.detections), np.asarray(driver.last_debug.grounding, float)
            target_xy = world_to_body(np.asarray(info["target_pose"])[:2], info["robot_pose"])
            people = {p["seg_id"]: world_to_body(np.asarray(p["position"])[:2], info["robot_pose"])
                      for p in info["people"]}
            if detector_name != "oracle":  # identity by the pixels under the box, not by the floor point
                dets = [replace(d, extra={**d.extra, "seg_id": box_identity(o.segmentation, d)}) for d in dets]
            recorder.add(dets, scores, o.odometry, target_xy, people_xy=people, key="seg_id")
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        out.append(recorder.episode())
        print(f"  recorded episode {index}: {len(out[-1])} steps", flush=True)
    env.close()
    return out


def print_slips(episodes, outputs, metrics, per_episode: bool) -> None:
    """Where ``kalman``'s lock leaves the true target on each episode, counted by kind (:func:`slips`), from
    its replay's ``outputs`` (one list per episode) and their ``metrics``."""
    from collections import Counter

    from comatrack.memory.evaluation import SLIP_KINDS, slips

    counts: Counter[str] = Counter()
    for k, (ep, out, m) in enumerate(zip(episodes, outputs, metrics)):
        found = slips(ep, out, m)
        counts.update(s.kind for s in found)
        if per_episode:
            for s in found:
                print(f"    episode {k:3d} step {s.step:3d}: {s.kind} (took {s.taken}; the step before: "
                      f"{s.steps_unseen} steps unseen, belief {s.belief_error:.2f} m off)")
    print("  kalman slips: " + ", ".join(f"{kind} {counts[kind]}" for kind in SLIP_KINDS)
          + f" ({sum(counts.values())} in {len(episodes)} episodes)")


def sim_identity(args: argparse.Namespace) -> None:
    from comatrack.memory.evaluation import (evaluate_memory, load_episodes, relabel, replay_memory, save_episodes,
                                             summarize)

    source = (f"{args.sim}/{args.split}, driven by {args.drive} (its own stages)" if args.drive else
              f"{args.sim}/{args.split}, detector {args.detector}, embedder {args.embedder}, grounder {args.grounder}")
    if args.cache and os.path.exists(args.cache):
        episodes = load_episodes(args.cache)[: args.episodes]
        source = f"the recording {args.cache}"  # the flags need not match what it was recorded with
        print(f"loaded {len(episodes)} recorded episodes from {args.cache}")
    else:
        episodes = record_sim(args.sim, args.split, args.detector, args.episodes, args.max_steps,
                              args.embedder, args.grounder, args.drive,
                              parse_overrides(args.detector_set, "--detector-set"))
        if args.cache:
            save_episodes(args.cache, episodes)
            print(f"saved the recorded episodes to {args.cache}")
    if args.radius is not None and args.detector != "oracle":
        episodes = [relabel(ep, args.radius) for ep in episodes]
    seen = np.mean([np.mean([any(d.extra.get("gt_id") == ep.target_id for d in dets) for dets in ep.detections])
                    for ep in episodes])
    print(f"{source}, {len(episodes)} episodes "
          f"(target detected on {seen:.1%} of steps, episode mean):")
    # driven by a policy, its own memory settings, so that the kalman replay is what it did in closed loop
    kalman = {}
    if args.drive:
        from comatrack.policy import load_policy_config

        spec = load_policy_config(args.drive).memory
        kalman = dict(spec.params) if spec is not None and spec.name == "kalman" else {}
    for name in ("kalman", "none"):
        outputs, per = replay_memory(build("memory", name, **(kalman if name == "kalman" else {})), episodes)
        print("  " + summarize(per).row(name))
        if args.per_episode:
            for k, m in enumerate(per):
                print(f"    episode {k:3d}: steps={m.steps:4d}  correct={m.correct_fraction:6.1%}  "
                      f"switches={m.id_switches:3d}  pos_err={m.position_error:5.2f} m")
        if name == "kalman":
            kalman_outputs, kalman_metrics = outputs, per
            base = [m.correct_fraction for m in per]
            low, high = bootstrap_interval(np.array(base))
            print(f"    steps on the target, 95 % interval over episodes: [{low:.1%}, {high:.1%}]")
    if args.against:
        overrides = parse_overrides(args.against)
        _, per = evaluate_memory(build("memory", "kalman", **{**kalman, **overrides}), episodes)
        print("  " + paired_comparison(base, [m.correct_fraction for m in per], args.against))
    if args.slips:
        print_slips(episodes, kalman_outputs, kalman_metrics, args.per_episode)


def bootstrap_interval(values: np.ndarray, resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of the mean of ``values`` (one per episode)."""
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), (resamples, len(values)))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def parse_overrides(text: str, flag: str = "--against") -> dict:
    """``"a=1,b=true,c=[1,2]"`` as ``{"a": 1, "b": True, "c": [1, 2]}`` (values read as ``--set`` values are:
    JSON, else text; commas inside brackets or braces belong to the value)."""
    from comatrack.policy import parse_value

    out = {}
    for item in filter(str.strip, top_level_items(text, flag)):
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise SystemExit(f"{flag} wants key=value items, got {item!r}")
        out[key.strip()] = parse_value(value)
    return out


def top_level_items(text: str, flag: str = "--against") -> list[str]:
    """``text`` split at the commas outside ``[...]`` and ``{...}``; raises ``SystemExit`` if they do not pair."""
    items, depth, start = [], 0, 0
    for i, char in enumerate(text):
        depth += (char in "[{") - (char in "]}")
        if depth < 0:
            raise SystemExit(f"{flag} has an unmatched {char!r} in {text!r}")
        if char == "," and depth == 0:
            items.append(text[start:i])
            start = i + 1
    if depth:
        raise SystemExit(f"{flag} has an unclosed bracket in {text!r}")
    return items + [text[start:]]


def paired_comparison(base: list[float], new: list[float], label: str) -> str:
    """One line: how the per-episode fractions of steps on the target moved from ``base`` to ``new`` (the same
    episodes): episodes up or down by more than a point, the mean change with its 95 % paired bootstrap
    interval, and the exact sign test on the episodes that moved. Most of a recording's episodes replay the
    same either way and one decision turns a whole episode, so a mean change of a few points is often noise."""
    from scipy.stats import binomtest

    diff = np.array(new) - np.array(base)
    up, down = int(np.sum(diff > 0.01)), int(np.sum(diff < -0.01))
    low, high = bootstrap_interval(diff)
    p = binomtest(up, up + down, 0.5).pvalue if up + down else 1.0
    return (f"kalman with {label}: {100 * diff.mean():+.1f} points [{100 * low:+.1f}, {100 * high:+.1f}], "
            f"{up} episodes up, {down} down, {len(diff) - up - down} within a point (sign test p = {p:.2f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600, help="steps per timing pass")
    parser.add_argument("--repeats", type=int, default=5, help="timing passes per memory")
    parser.add_argument("--sim", default=None, help="suite to measure identity metrics on (at, dt, ...)")
    parser.add_argument("--split", default="val", help="split of --sim episodes")
    parser.add_argument("--detector", default="oracle", help="registered detector for --sim")
    parser.add_argument("--detector-set", default="", help="parameters of the --sim recording's detector "
                        "(key=value,..., e.g. lidar_bodies=true)")
    parser.add_argument("--embedder", default="hsv", help="registered embedder for --sim (the learned pipeline's: cnn)")
    parser.add_argument("--grounder", default="keyword", help="registered grounder for --sim (the learned pipeline's: "
                        "text)")
    parser.add_argument("--episodes", type=int, default=20, help="episodes for --sim")
    parser.add_argument("--max-steps", type=int, default=None, help="episode cap for --sim (default: the episode's)")
    parser.add_argument("--cache", default=None, help="npz of recorded --sim episodes: loaded if it exists, "
                        "else recorded and saved there")
    parser.add_argument("--radius", type=float, default=None, help="relabel non-oracle detections to true people "
                        "within this radius (m) (default: the recording's 0.6 m)")
    parser.add_argument("--drive", default=None, help="drive the --sim episodes with this policy (preset or config "
                        "file) instead of the expert, recording what its own stages gave its memory: kalman's "
                        "replay (with the policy's memory settings) is then its closed-loop identity")
    parser.add_argument("--per-episode", action="store_true", help="print each episode's --sim metrics")
    parser.add_argument("--against", default="", help="also replay kalman with these parameters (key=value,..., "
                        "e.g. a=1,b=[1,2]) and compare it episode by episode with the default (with --sim)")
    parser.add_argument("--slips", action="store_true", help="count where kalman's lock leaves the target in --sim "
                        "episodes, by kind (with --per-episode, each one)")
    args = parser.parse_args()
    if args.sim:
        import torch

        torch.set_num_threads(1)  # the learned detector; more threads only contend on a shared machine
        sim_identity(args)
        return
    episode = stream(args.steps)
    in_view = np.mean([sum(d.label == "person" for d in dets) for dets in episode.detections])
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"memory update, {in_view:.1f} people + 1 robot in view on average, {args.steps} steps x "
          f"{args.repeats} passes, {cores} core(s) allowed")
    try:
        print(f"  load average {os.getloadavg()[0]:.1f} (this machine is shared: compare the ratio)")
    except OSError:
        pass
    results = {}
    for name in ("kalman", "none"):
        times = np.array(time_memory(name, episode, args.repeats)).reshape(args.repeats, args.steps)
        times = times[:, args.steps // 10:] * 1e3  # skip the warm-up
        med, p90 = float(np.median(times)), float(np.percentile(times, 90))
        best = min(statistics.median(row) for row in times)
        results[name] = med
        verdict = "OK" if med <= 1.0 else "over the 1 ms goal"
        print(f"  {name:<7} median {med:6.3f} ms   best-pass median {best:6.3f} ms   p90 {p90:6.3f} ms   ({verdict})")
    print(f"  ratio kalman/none: {results['kalman'] / results['none']:.1f}x (same run)")


if __name__ == "__main__":
    main()
