"""Identity metrics of a memory on episodes whose detections carry their ground-truth identity.

An :class:`Episode` holds per-step detections with ``Detection.extra["gt_id"]``, grounder scores, odometry,
the true target's id and (optionally) its true floor position in the robot frame. :func:`run_memory` plays
an episode through a memory; :func:`evaluate` scores the outputs:

* ``correct_fraction``: steps whose selected track is the true target / all steps (no belief counts wrong);
  the selected identity is the ``gt_id`` of the detection the belief was matched to (found by ``view`` and
  ``box``), carried over by track id while the track coasts, and kept CLEAR-MOT style while the previous
  identity is still detected within ``keep_radius`` of the belief;
* ``id_switches``: changes of the selected ground-truth identity between steps where it is known;
* ``position_error``: mean |belief position - true position| (m) over steps with both.

:func:`slips` lists where the selected identity left the true target, and how (:class:`Slip`).

On simulator episodes, record each step with :class:`EpisodeRecorder` (identities from the oracle
detector's ``extra["seg_id"]``, or by position from the privileged people poses for other detectors) and
either replay the episode through memories (:func:`evaluate_memory`) or score recorded outputs
(:func:`evaluate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Hashable, Iterable, Mapping, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from comatrack.contract import Detection, MemoryOutput, TargetBelief, TargetMemory


@dataclass(frozen=True)
class Episode:
    """Inputs of one episode. ``detections[t]`` the step's detections (each with ``extra["gt_id"]``),
    ``grounding[t]`` (N_t,) scores, ``odometry`` (T, 3), ``target_xy`` (T, 2) true target floor point in the
    robot frame (NaN where unknown; ``None``: taken from the target's detection where detected)."""

    detections: Sequence[Sequence[Detection]]
    grounding: Sequence[np.ndarray]
    odometry: np.ndarray
    target_id: Hashable
    target_xy: np.ndarray | None = None
    people_xy: Sequence[Mapping[Hashable, np.ndarray]] | None = None
    """Per step, the true robot-frame floor point (2,) of every person by identity (optional; lets a
    recording be relabelled with another matching radius, see :func:`relabel`)."""

    def __len__(self) -> int:
        return len(self.detections)


@dataclass(frozen=True)
class EpisodeMetrics:
    """Scores of one episode; ``selected`` (T,) is the selected ground-truth id per step (None unknown)."""

    steps: int
    correct_fraction: float
    correct_fraction_visible: float
    """Same, over the steps where the target is among the detections."""
    id_switches: int
    position_error: float
    """Mean error (m); NaN when no step had both a belief and a truth."""
    lock_fraction: float
    """Steps with a target belief / all steps."""
    selected: tuple[Any, ...]
    strict_fraction: float = float("nan")
    """Like ``correct_fraction``, but a coasting belief only counts while the target is not detected: once
    the target is detected again, a lock that does not pick it up is wrong even if it coasts on its track."""


@dataclass(frozen=True)
class Summary:
    """Means over episodes (``id_switches`` per episode; position error over episodes that have one)."""

    episodes: int
    correct_fraction: float
    correct_fraction_visible: float
    id_switches: float
    position_error: float
    lock_fraction: float
    strict_fraction: float = float("nan")

    def row(self, name: str) -> str:
        return (f"{name:<10} episodes={self.episodes:4d}  correct={self.correct_fraction:6.1%}  "
                f"strict={self.strict_fraction:6.1%}  "
                f"correct(visible)={self.correct_fraction_visible:6.1%}  switches/ep={self.id_switches:5.2f}  "
                f"pos_err={self.position_error:5.2f} m  locked={self.lock_fraction:6.1%}")


def label_detections(detections: Sequence[Detection], people_xy: Mapping[Hashable, np.ndarray] | None = None,
                     key: str | None = None, radius: float = 0.6) -> list[Detection]:
    """Copies of ``detections`` with ``extra["gt_id"]`` set: from ``extra[key]`` when ``key`` is given (e.g.
    the oracle detector's ``"seg_id"``), else by a minimum-distance assignment of floor points to the true
    robot-frame positions ``people_xy`` (id -> (2,) m) within ``radius`` (unassigned: ``None``)."""
    dets = list(detections)
    if key is not None:
        return [replace(d, extra={**d.extra, "gt_id": d.extra.get(key)}) for d in dets]
    ids = list(people_xy or {})
    gt: list[Any] = [None] * len(dets)
    placed = [k for k, d in enumerate(dets) if d.floor_xy is not None and d.label == "person"]
    if ids and placed:
        truth = np.array([np.asarray(people_xy[i], dtype=float) for i in ids])
        xy = np.array([np.asarray(dets[k].floor_xy, dtype=float) for k in placed])
        dist = np.linalg.norm(xy[:, None] - truth[None], axis=2)
        rows, cols = linear_sum_assignment(np.where(dist < radius, dist, 1e6))
        for r, c in zip(rows, cols):
            if dist[r, c] < radius:
                gt[placed[r]] = ids[c]
    return [replace(d, extra={**d.extra, "gt_id": g}) for d, g in zip(dets, gt)]


class EpisodeRecorder:
    """Collects the steps of a live (e.g. simulator) episode into an :class:`Episode`.

    Per step call ``add(detections, grounding, odometry, target_xy, people_xy=..., key=...)`` with the
    detections and scores the memory was given, the odometry pose (3,), the true target floor point (2,)
    in the robot frame, and either ``key`` (detections already carry their identity in ``extra[key]``) or
    ``people_xy`` (true robot-frame points per identity, to label by position); ``episode()`` returns it.
    """

    def __init__(self, target_id: Hashable) -> None:
        self.target_id = target_id
        self.detections: list[list[Detection]] = []
        self.grounding: list[np.ndarray] = []
        self.odometry: list[np.ndarray] = []
        self.target_xy: list[np.ndarray] = []
        self.people_xy: list[dict[Hashable, np.ndarray]] = []

    def add(self, detections: Sequence[Detection], grounding: np.ndarray, odometry: np.ndarray,
            target_xy: np.ndarray | None = None, people_xy: Mapping[Hashable, np.ndarray] | None = None,
            key: str | None = None) -> None:
        self.detections.append(label_detections(detections, people_xy, key))
        self.grounding.append(np.asarray(grounding, dtype=float))
        self.odometry.append(np.asarray(odometry, dtype=float))
        self.target_xy.append(np.full(2, np.nan) if target_xy is None else np.asarray(target_xy, dtype=float))
        self.people_xy.append({k: np.asarray(v, dtype=float) for k, v in (people_xy or {}).items()})

    def episode(self) -> Episode:
        return Episode(self.detections, self.grounding, np.array(self.odometry).reshape(-1, 3), self.target_id,
                       np.array(self.target_xy).reshape(-1, 2),
                       self.people_xy if any(self.people_xy) else None)


def relabel(episode: Episode, radius: float) -> Episode:
    """The episode with every detection's ``gt_id`` re-assigned from ``episode.people_xy`` by position
    within ``radius`` (m) (see :func:`label_detections`); unchanged when it has no people positions."""
    if episode.people_xy is None:
        return episode
    dets = [label_detections(d, p, radius=radius) for d, p in zip(episode.detections, episode.people_xy)]
    return replace(episode, detections=dets)


_SCALARS = (int, float, str, bool, np.integer, np.floating, np.bool_)


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return {"__array__": value.tolist()}
    return value


def _from_json(value: Any) -> Any:
    if isinstance(value, dict) and "__array__" in value:
        return np.asarray(value["__array__"], dtype=float)
    return value


def save_episodes(path: str, episodes: Sequence[Episode]) -> None:
    """Write episodes to one ``.npz`` (numeric arrays, plus JSON strings for the labels and each detection's
    scalar ``extra`` entries; no pickle). :func:`load_episodes` reads it back."""
    import json

    arrays: dict[str, np.ndarray] = {"count": np.array(len(episodes))}
    for e, ep in enumerate(episodes):
        rows = [(t, d) for t, dets in enumerate(ep.detections) for d in dets]
        dim = max((np.asarray(d.embedding).size for _, d in rows if d.embedding is not None), default=0)
        emb = np.full((len(rows), dim), np.nan)
        box = np.full((len(rows), 4), np.nan)
        xy = np.full((len(rows), 2), np.nan)
        cov = np.full((len(rows), 2, 2), np.nan)
        meta = []
        for k, (t, d) in enumerate(rows):
            if d.embedding is not None:
                emb[k] = np.asarray(d.embedding, dtype=float).ravel()
            if d.box is not None:
                box[k] = np.asarray(d.box, dtype=float)
            if d.floor_xy is not None:
                xy[k] = np.asarray(d.floor_xy, dtype=float)
            if d.floor_cov is not None:
                cov[k] = np.asarray(d.floor_cov, dtype=float)
            extra = {key: _jsonable(v) for key, v in d.extra.items()
                     if isinstance(v, _SCALARS) or v is None or isinstance(v, np.ndarray)}
            meta.append([t, d.view, float(d.score), d.label, d.embedding is not None, d.box is not None,
                         d.floor_xy is not None, d.floor_cov is not None, extra])
        people = [[[_jsonable(k), np.asarray(v, dtype=float).tolist()] for k, v in p.items()]
                  for p in (ep.people_xy or [])]
        header = {"steps": len(ep), "target_id": _jsonable(ep.target_id), "detections": meta,
                  "people_xy": people if ep.people_xy is not None else None,
                  "has_target_xy": ep.target_xy is not None}
        arrays.update({f"{e}_header": np.array(json.dumps(header)), f"{e}_embedding": emb, f"{e}_box": box,
                       f"{e}_floor_xy": xy, f"{e}_floor_cov": cov, f"{e}_odometry": np.asarray(ep.odometry),
                       f"{e}_target_xy": (np.full((len(ep), 2), np.nan) if ep.target_xy is None
                                          else np.asarray(ep.target_xy, dtype=float)),
                       f"{e}_grounding": (np.concatenate([np.asarray(g, dtype=float).ravel() for g in ep.grounding])
                                          if len(ep) else np.zeros(0))})
    np.savez_compressed(path, **arrays)


def load_episodes(path: str) -> list[Episode]:
    """Episodes written by :func:`save_episodes`."""
    import json

    out = []
    with np.load(path, allow_pickle=False) as data:
        for e in range(int(data["count"])):
            header = json.loads(str(data[f"{e}_header"]))
            emb, box, xy, cov = (data[f"{e}_{k}"] for k in ("embedding", "box", "floor_xy", "floor_cov"))
            steps = header["steps"]
            dets: list[list[Detection]] = [[] for _ in range(steps)]
            for k, (t, view, score, label, has_e, has_b, has_xy, has_cov, extra) in enumerate(header["detections"]):
                dets[t].append(Detection(view=view, box=box[k].copy() if has_b else None, score=score, label=label,
                                         embedding=emb[k].copy() if has_e else None,
                                         floor_xy=xy[k].copy() if has_xy else None,
                                         floor_cov=cov[k].copy() if has_cov else None,
                                         extra={key: _from_json(v) for key, v in extra.items()}))
            flat = data[f"{e}_grounding"]
            bounds = np.cumsum([0, *(len(d) for d in dets)])
            grounding = [flat[a:b].copy() for a, b in zip(bounds[:-1], bounds[1:])]
            people = header["people_xy"]
            people_xy = None if people is None else [{k: np.asarray(v, dtype=float) for k, v in p} for p in people]
            target_xy = data[f"{e}_target_xy"].copy() if header.get("has_target_xy", True) else None
            out.append(Episode(dets, grounding, data[f"{e}_odometry"].copy(), header["target_id"], target_xy,
                               people_xy))
    return out


def run_memory(memory: TargetMemory, episode: Episode, **reset_kwargs: Any) -> list[MemoryOutput]:
    """Reset ``memory`` (with ``reset_kwargs``, e.g. ``selection="first_in_view"``) and play ``episode``."""
    if reset_kwargs:
        memory.reset(**reset_kwargs)  # type: ignore[call-arg]
    else:
        memory.reset()
    return [memory.update(list(d), np.asarray(g, dtype=float), np.asarray(o, dtype=float))
            for d, g, o in zip(episode.detections, episode.grounding, episode.odometry)]


def matched_detection(belief: TargetBelief, detections: Sequence[Detection]) -> Detection | None:
    """The detection a visible belief was built from: same view and box, else the nearest floor point
    within 0.5 m."""
    if not belief.visible:
        return None
    if belief.box is not None:
        for d in detections:
            if d.view == belief.view and np.array_equal(d.box, belief.box):
                return d
    best, best_dist = None, 0.5
    for d in detections:
        if d.floor_xy is not None:
            dist = float(np.linalg.norm(np.asarray(d.floor_xy) - belief.position))
            if dist < best_dist:
                best, best_dist = d, dist
    return best


def _near(detections: Sequence[Detection], gt_id: Any, xy: np.ndarray, radius: float) -> bool:
    return any(d.extra.get("gt_id") == gt_id and d.floor_xy is not None
               and float(np.linalg.norm(np.asarray(d.floor_xy) - xy)) < radius for d in detections)


def evaluate(episode: Episode, outputs: Sequence[MemoryOutput], keep_radius: float = 0.3) -> EpisodeMetrics:
    """Score a memory's ``outputs`` (one per step) on ``episode``. As in CLEAR MOT, the previous step's
    identity is kept while that person is detected within ``keep_radius`` (m) of the belief, so two people
    passing through the same spot do not count as a switch unless the belief leaves with the wrong one."""
    if len(outputs) != len(episode):
        raise ValueError(f"outputs has {len(outputs)} steps, episode {len(episode)}")
    track_gt: dict[int, Any] = {}
    selected: list[Any] = []
    errors: list[float] = []
    visible_steps = visible_correct = locked = strict = 0
    for t, (out, dets) in enumerate(zip(outputs, episode.detections)):
        gt_here = [d for d in dets if d.extra.get("gt_id") == episode.target_id]
        belief = out.target
        ident = None
        if belief is not None:
            locked += 1
            det = matched_detection(belief, dets)
            if det is not None:
                ident = det.extra.get("gt_id")
                previous = selected[-1] if selected else None
                if previous is not None and ident != previous and _near(dets, previous, belief.position, keep_radius):
                    ident = previous  # CLEAR-MOT continuity: the old correspondence still holds
                if belief.track_id >= 0:
                    track_gt[belief.track_id] = ident
            elif belief.track_id >= 0:
                ident = track_gt.get(belief.track_id)
            truth = None
            if episode.target_xy is not None:
                truth = np.asarray(episode.target_xy[t], dtype=float)
            elif gt_here and gt_here[0].floor_xy is not None:
                truth = np.asarray(gt_here[0].floor_xy, dtype=float)
            if truth is not None and np.all(np.isfinite(truth)):
                errors.append(float(np.linalg.norm(belief.position - truth)))
        selected.append(ident)
        strict += int(ident == episode.target_id and (not gt_here or (belief is not None and belief.visible)))
        if gt_here:
            visible_steps += 1
            visible_correct += int(ident == episode.target_id)
    known = [s for s in selected if s is not None]
    switches = sum(1 for a, b in zip(known, known[1:]) if a != b)
    steps = len(episode)
    correct = sum(1 for s in selected if s == episode.target_id)
    return EpisodeMetrics(
        steps=steps,
        correct_fraction=correct / steps if steps else float("nan"),
        correct_fraction_visible=visible_correct / visible_steps if visible_steps else float("nan"),
        id_switches=switches,
        position_error=float(np.mean(errors)) if errors else float("nan"),
        lock_fraction=locked / steps if steps else float("nan"),
        selected=tuple(selected),
        strict_fraction=strict / steps if steps else float("nan"),
    )


SLIP_KINDS: tuple[str, ...] = ("moved to another track", "took another's detection, target unseen",
                               "took another's detection, target detected")
"""How a lock leaves the target (see :func:`slips`)."""


@dataclass(frozen=True)
class Slip:
    """A step at which the selected identity left the true target (it was the target the step before)."""

    step: int
    kind: str
    """One of :data:`SLIP_KINDS`: the belief's track changed; or the same track took someone else's
    detection while the target went undetected that step, or while it was detected elsewhere."""
    taken: Any
    """Ground-truth id selected at ``step``."""
    steps_unseen: int
    """The locked track's steps since last seen, the step before."""
    belief_error: float
    """|belief - true target| (m) the step before (NaN where unknown)."""


def slips(episode: Episode, outputs: Sequence[MemoryOutput], metrics: EpisodeMetrics) -> list[Slip]:
    """Every step at which ``metrics.selected`` (from :func:`evaluate` on these outputs) leaves the true
    target for another person, classified by how the memory got there."""
    out: list[Slip] = []
    sel = metrics.selected
    for t in range(1, len(sel)):
        if sel[t - 1] != episode.target_id or sel[t] in (episode.target_id, None):
            continue
        before, now = outputs[t - 1].target, outputs[t].target
        if before is None or now is None:
            continue
        if now.track_id != before.track_id:
            kind = SLIP_KINDS[0]
        elif any(d.extra.get("gt_id") == episode.target_id for d in episode.detections[t]):
            kind = SLIP_KINDS[2]
        else:
            kind = SLIP_KINDS[1]
        error = math.nan
        if episode.target_xy is not None:
            error = float(np.linalg.norm(before.position - np.asarray(episode.target_xy[t - 1], dtype=float)))
        out.append(Slip(t, kind, sel[t], int(before.steps_since_seen), error))
    return out


def summarize(metrics: Iterable[EpisodeMetrics]) -> Summary:
    """Average episode metrics (NaNs ignored)."""
    ms = list(metrics)

    def mean(values: list[float]) -> float:
        arr = np.asarray(values, dtype=float)
        return float(np.nanmean(arr)) if np.isfinite(arr).any() else float("nan")

    return Summary(
        episodes=len(ms),
        correct_fraction=mean([m.correct_fraction for m in ms]),
        correct_fraction_visible=mean([m.correct_fraction_visible for m in ms]),
        id_switches=mean([float(m.id_switches) for m in ms]),
        position_error=mean([m.position_error for m in ms]),
        lock_fraction=mean([m.lock_fraction for m in ms]),
        strict_fraction=mean([m.strict_fraction for m in ms]),
    )


def replay_memory(memory: TargetMemory, episodes: Iterable[Episode], **reset_kwargs: Any
                  ) -> tuple[list[list[MemoryOutput]], list[EpisodeMetrics]]:
    """Run and score ``memory`` on every episode; returns its outputs (one list per episode) and the
    per-episode metrics, for callers that look at the outputs too (e.g. :func:`slips`)."""
    episodes = list(episodes)
    outputs = [run_memory(memory, ep, **reset_kwargs) for ep in episodes]
    return outputs, [evaluate(ep, out) for ep, out in zip(episodes, outputs)]


def evaluate_memory(memory: TargetMemory, episodes: Iterable[Episode], **reset_kwargs: Any
                    ) -> tuple[Summary, list[EpisodeMetrics]]:
    """Run and score ``memory`` on every episode; returns the summary and the per-episode metrics."""
    _, per = replay_memory(memory, episodes, **reset_kwargs)
    return summarize(per), per
