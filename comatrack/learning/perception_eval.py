"""Perception evaluation over rendered simulator frames (``comatrack eval-perception``).

Figures, per family (oracle, classical, cnn):
* detection precision/recall: per view, IoU >= 0.5 against the segmentation boxes of people at least
  ``min_height`` px tall (smaller people and predictions on them are ignored); ``recall_crowded``: the
  recall of the boxes of people with someone else within 0.6 m (``CROWDED_M``); the same for robots
  (``robot_precision``/``robot_recall``, in frames with robots in view: the duel suites);
* floor-point error (m): fused detection vs. the person's true floor position, median and 90th percentile;
* re-ID rank-1: a person in a later frame vs. the people of an earlier frame of the episode (oracle boxes);
* grounding top-1: frames with the target and at least one other person visible, oracle boxes, split by the
  episode's phrasing ("seen"/"unseen"), and end to end with the family's own detector;
* latency (ms) of detect + embed + ground per four-view frame on one thread.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch

from comatrack import registry
from comatrack.contract import SPLITS, SUITES, Detection
from comatrack.perception.common import box_iou
from comatrack.perception.oracle import OracleDetector, mask_boxes, seg_label
from comatrack.policy import parse_value

FAMILIES: dict[str, tuple[str, str, str]] = {
    "oracle": ("oracle", "hsv", "keyword"),
    "classical": ("classical", "hsv", "keyword"),
    "cnn": ("cnn", "cnn", "text"),
}
"""Family -> (detector, embedder, grounder) registry names."""


def truth_boxes(frame, view_index: int, label: str = "person") -> list[tuple[int, np.ndarray]]:
    """``(seg_id, box)`` of every object of ``label`` ("person" or "robot") in one view's mask."""
    seg = frame.obs["segmentation"][view_index]
    return [(sid, box) for sid, box, _ in mask_boxes(seg, 1) if seg_label(sid) == label]


@dataclass
class DetectionStats:
    """Counts and floor errors accumulated over frames."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    floor_errors: list[float] = field(default_factory=list)
    crowded_tp: int = 0
    """of ``tp``, boxes of people with another person within ``CROWDED_M`` on the floor"""
    crowded_fn: int = 0
    """of ``fn``, the same"""

    def summary(self) -> dict[str, float]:
        errors = np.array(self.floor_errors) if self.floor_errors else np.array([np.nan])
        crowded = self.crowded_tp + self.crowded_fn
        return {"precision": self.tp / max(self.tp + self.fp, 1), "recall": self.tp / max(self.tp + self.fn, 1),
                "tp": self.tp, "fp": self.fp, "fn": self.fn,
                "recall_crowded": self.crowded_tp / crowded if crowded else float("nan"), "crowded_boxes": crowded,
                "floor_median_m": float(np.median(errors)), "floor_p90_m": float(np.percentile(errors, 90))}


CROWDED_M = 0.6
"""People whose floor positions are closer than this (m) count as crowded: side by side or one half behind
the other, where a centre-heatmap detector tends to put one box between the two."""


def crowded_people(frame) -> set[int]:
    """Seg ids of the frame's people with another person within ``CROWDED_M`` on the floor."""
    ids = list(frame.people)
    if len(ids) < 2:
        return set()
    xy = np.array([frame.people[sid]["xy"] for sid in ids], dtype=float)
    distance = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.diag(np.full(len(ids), np.inf))
    return {sid for sid, near in zip(ids, distance.min(axis=1) < CROWDED_M) if near}


def score_detections(frame, detections: Sequence[Detection], stats: DetectionStats, min_height: float = 8.0,
                     iou_threshold: float = 0.5, label: str = "person") -> dict[int, Detection]:
    """Update ``stats`` with one frame's ``label`` objects; returns seg id -> the fused detection matched to
    that object (floor errors are kept for people)."""
    from comatrack.contract import VIEWS

    matched: dict[int, Detection] = {}
    crowded = crowded_people(frame)
    for v, view in enumerate(VIEWS):
        truth = truth_boxes(frame, v, label)
        preds = [(det, part[1]) for det in detections if det.label == label
                 for part in det.extra.get("parts", ((det.view, det.box),)) if part[0] == view]
        if not truth and not preds:
            continue
        tb = np.array([b for _, b in truth]).reshape(-1, 4)
        pb = np.array([b for _, b in preds]).reshape(-1, 4)
        iou = box_iou(pb, tb)
        big = (tb[:, 3] - tb[:, 1]) >= min_height
        used = np.zeros(len(truth), bool)
        for p in np.argsort([-d.score for d, _ in preds]):
            cand = np.where(~used, iou[p], -1.0)
            t = int(np.argmax(cand)) if len(truth) else -1
            if t >= 0 and cand[t] >= iou_threshold:
                used[t] = True
                if big[t]:
                    stats.tp += 1
                    matched.setdefault(truth[t][0], preds[p][0])
            elif pb[p, 3] - pb[p, 1] >= min_height:
                small_match = len(truth) and np.any((iou[p] >= iou_threshold) & ~big)
                if not small_match:
                    stats.fp += 1
        stats.fn += int(np.sum(big & ~used))
        close = np.array([sid in crowded for sid, _ in truth], bool)
        stats.crowded_tp += int(np.sum(big & used & close))
        stats.crowded_fn += int(np.sum(big & ~used & close))
    for sid, det in matched.items():
        if label == "person" and det.floor_xy is not None and sid in frame.people:
            stats.floor_errors.append(float(np.linalg.norm(det.floor_xy - frame.people[sid]["xy"])))
    return matched


def oracle_people(frame, min_height: float = 8.0) -> list[Detection]:
    """Oracle person detections (fused by id) whose main box is at least ``min_height`` px tall."""
    dets = OracleDetector(robots=False).detect(frame.observation)
    return [d for d in dets if d.box[3] - d.box[1] >= min_height and int(d.extra["seg_id"]) in frame.people]


def reid_rank1(frames: list, embedder, gap: int = 2) -> tuple[float, int]:
    """Rank-1 of people in frame ``k + gap`` against the people of frame ``k`` (same episode)."""
    by_episode: dict[int, list] = {}
    for frame in frames:
        by_episode.setdefault(frame.episode, []).append(frame)
    hits = total = 0
    for episode_frames in by_episode.values():
        for a, b in zip(episode_frames, episode_frames[gap:]):
            gallery = embedder.embed(a.observation, oracle_people(a))
            query = embedder.embed(b.observation, oracle_people(b))
            if len(gallery) < 2:
                continue
            g_ids = [int(d.extra["seg_id"]) for d in gallery]
            g = np.stack([d.embedding for d in gallery])
            for det in query:
                sid = int(det.extra["seg_id"])
                if sid not in g_ids:
                    continue
                total += 1
                hits += g_ids[int(np.argmax(g @ det.embedding))] == sid
    return (hits / total if total else float("nan")), total


def grounding_top1(frames: list, embedder, grounder) -> dict[str, tuple[float, int]]:
    """Top-1 of the grounder on oracle boxes, per phrasing: ``{phrasing: (accuracy, frames)}``."""
    counts: dict[str, list[int]] = {}
    for frame in frames:
        people = oracle_people(frame)
        ids = [int(d.extra["seg_id"]) for d in people]
        if frame.target not in ids or len(people) < 2:
            continue
        obs = frame.observation
        scores = grounder.score(obs.instruction, obs, embedder.embed(obs, people))
        hit = ids[int(np.argmax(scores))] == frame.target
        c = counts.setdefault(frame.phrasing, [0, 0])
        c[0] += int(hit)
        c[1] += 1
    return {k: (v[0] / max(v[1], 1), v[1]) for k, v in counts.items()}


def stage_params(items: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``{"detector": {param: value}, ...}`` from ``slot.param=value`` items (value as JSON, else a string)
    for the detector, embedder and grounder."""
    params: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        slot, dot, param = key.strip().partition(".")
        if not (sep and dot and param) or slot not in ("detector", "embedder", "grounder"):
            raise ValueError(f"--set {item!r} must look like detector|embedder|grounder.param=value")
        params.setdefault(slot, {})[param] = parse_value(raw)
    return params


def build_family(family: str, checkpoint: str = "", params: dict[str, dict[str, Any]] | None = None) -> tuple:
    """The detector, embedder and grounder of ``family`` (see :func:`evaluate_family`); ``ValueError`` names
    an unknown family or a bad parameter."""
    if family not in FAMILIES:
        raise ValueError(f"unknown perception family {family!r}; valid: {', '.join(FAMILIES)}")
    weights = {"checkpoint": checkpoint} if checkpoint and family == "cnn" else {}
    params = params or {}
    return tuple(registry.build(kind, name, **weights, **params.get(kind, {}))
                 for kind, name in zip(("detector", "embedder", "grounder"), FAMILIES[family]))


def evaluate_family(frames: list, family: str, min_height: float = 8.0, checkpoint: str = "",
                    params: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """All figures of one family over ``frames``; ``checkpoint``: weights for the ``cnn`` family's three
    stages instead of the shipped ones; ``params``: more parameters per stage (:func:`stage_params`)."""
    detector, embedder, grounder = build_family(family, checkpoint, params)
    stats, robots = DetectionStats(), DetectionStats()
    latencies = []
    e2e = {}
    for frame in frames:
        obs = frame.observation
        t = time.perf_counter()
        dets = embedder.embed(obs, detector.detect(obs))
        scores = grounder.score(obs.instruction, obs, dets)
        latencies.append(time.perf_counter() - t)
        matched = score_detections(frame, dets, stats, min_height)
        score_detections(frame, dets, robots, min_height, label="robot")
        visible = {sid for sid, _ in (p for v in range(4) for p in truth_boxes(frame, v))}
        if frame.target in visible and len(visible) >= 2 and len(dets):
            best = dets[int(np.argmax(scores))]
            c = e2e.setdefault(frame.phrasing, [0, 0])
            c[0] += int(frame.target in matched and matched[frame.target] is best)
            c[1] += 1
    rank1, n_reid = reid_rank1(frames, embedder)
    out = {"family": family, **stats.summary(), "reid_rank1": rank1, "reid_queries": n_reid,
           "grounding_oracle_boxes": grounding_top1(frames, embedder, grounder),
           "grounding_end_to_end": {k: (v[0] / max(v[1], 1), v[1]) for k, v in e2e.items()},
           "latency_ms_mean": 1e3 * float(np.mean(latencies)), "latency_ms_median": 1e3 * float(np.median(latencies))}
    if robots.tp + robots.fn:
        r = robots.summary()
        out.update(robot_precision=r["precision"], robot_recall=r["recall"], robot_boxes=robots.tp + robots.fn)
    return out


def _json_numbers(row: dict[str, Any]) -> dict[str, Any]:
    """``row`` with NaN (a metric with nothing to measure) as ``None``, so the line is strict JSON."""
    return {k: None if isinstance(v, float) and v != v else v for k, v in row.items()}


def main(argv: list[str] | None = None) -> int:
    """``comatrack eval-perception`` entry point; prints one JSON line per family (``null`` where a metric
    has nothing to measure)."""
    parser = argparse.ArgumentParser(prog="comatrack eval-perception", description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="dt", choices=SUITES)
    parser.add_argument("--split", default="val", choices=SPLITS)
    parser.add_argument("--episodes", type=int, default=40, help="episodes rendered")
    parser.add_argument("--every", type=int, default=4, help="keep every n-th control step")
    parser.add_argument("--steps", type=int, default=60, help="control steps per episode")
    parser.add_argument("--families", default="oracle,classical,cnn")
    parser.add_argument("--min-height", type=float, default=8.0)
    parser.add_argument("--frames", default="", help="pickle of frames to use instead of rendering")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint", default="", help="perception checkpoint for the cnn family (default: the "
                        "shipped one)")
    parser.add_argument("--set", action="append", default=[], metavar="SLOT.PARAM=VALUE",
                        help="a parameter of every evaluated family's detector, embedder or grounder (value as "
                        "JSON), e.g. --families cnn --set detector.feet_behind_robots=true; repeatable")
    args = parser.parse_args(argv)
    families = [family.strip() for family in args.families.split(",") if family.strip()]
    for flag in ("episodes", "every", "steps"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag} must be at least 1, got {getattr(args, flag)}")
    try:  # every family's stages built once before any frame is rendered, so a bad argument stops it at once
        params = stage_params(args.set)
        for family in families:
            build_family(family, args.checkpoint, params)
    except (ValueError, KeyError, FileNotFoundError) as error:
        parser.error(str(error.args[0] if isinstance(error, KeyError) else error))
    torch.set_num_threads(1)
    if args.frames:
        from comatrack.learning.perception_data import read_frame_cache

        try:
            frames = read_frame_cache(args.frames)  # a train-perception cache, or a pickled list of frames
        except (ValueError, OSError) as error:
            parser.error(str(error))
    else:
        from comatrack.learning.perception_data import collect

        frames = collect(args.suite, args.split, range(args.episodes), every=args.every, steps=args.steps,
                         seed=args.seed)
    source = {"source": args.frames} if args.frames else {"suite": args.suite, "split": args.split}
    print(json.dumps({"frames": len(frames), **source}))
    for family in families:
        row = evaluate_family(frames, family, args.min_height, args.checkpoint, params)
        print(json.dumps(_json_numbers(row)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
