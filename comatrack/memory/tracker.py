"""Multi-object tracker over floor points in the odometry frame (one label), in the spirit of DeepSORT:
predict, matching in stages (confirmed and coasting tracks in a cascade by steps unseen on a
negative-log-likelihood plus appearance cost, with a rescue of recently seen tracks before the long-coasting
ones; then appearance re-identification of coasting tracks; then tentative tracks), update, births and
deletions."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from comatrack.contract import Detection
from comatrack.memory.association import (INFEASIBLE, appearance_distance, assign, assign_gains, combined_cost,
                                          mahalanobis_sq, pair_gains)
from comatrack.memory.config import KalmanMemoryConfig
from comatrack.memory.track import MotionModel, Track, TrackState


@dataclass
class Measurements:
    """One step's detections of one label, in the odometry frame.

    ``z`` (N, 2) m, ``R`` (N, 2, 2) m^2, ``embeddings`` (N, D) or None, ``has_embedding`` (N,) bool,
    ``grounding`` (N,) grounder scores, ``robot_xy`` (N, 2) robot-frame points, ``detections`` the sources.
    """

    z: np.ndarray
    R: np.ndarray
    embeddings: np.ndarray | None
    has_embedding: np.ndarray
    grounding: np.ndarray
    robot_xy: np.ndarray
    detections: list[Detection]
    origin: np.ndarray | None = None
    """(2,) the robot's position in the odometry frame (for bearing and range from the robot)."""

    def __len__(self) -> int:
        return len(self.detections)


class MultiObjectTracker:
    """Tracks of one label. ``step`` runs one predict/associate/update cycle and returns the live tracks."""

    def __init__(self, cfg: KalmanMemoryConfig, label: str) -> None:
        self.cfg = cfg
        self.label = label
        self.model = MotionModel.from_config(cfg)
        self.tracks: list[Track] = []
        self._next_id = 0
        self._id_offset = {"person": 0, "robot": 100000}.get(label, 200000)
        self._nll_max = float(-2.0 * np.log(2.0 * np.pi * cfg.birth_density)) if cfg.birth_density > 0 else math.inf
        self.rival_d2: dict[int, float] = {}
        """Per matched track id: smallest d^2 of another look-alike detection inside its gate, or of another
        confirmed track to its detection (inf if none): how ambiguous its match was."""

    def reset(self) -> None:
        self.tracks = []
        self._next_id = 0
        self.rival_d2 = {}

    def track(self, track_id: int) -> Track | None:
        for t in self.tracks:
            if t.id == track_id:
                return t
        return None

    def step(self, meas: Measurements, step: int, protected: int | None = None,
             appearance_reid: bool = False, use_appearance: bool = True) -> list[Track]:
        """Advance every track one step and associate ``meas``. ``protected`` is the locked target's track
        id (deleted only after ``target_max_age``); ``appearance_reid`` allows re-identifying coasting
        tracks by appearance outside the motion gate (only sensible when people look different);
        ``use_appearance=False`` associates on motion alone (galleries are still kept)."""
        cfg = self.cfg
        for t in self.tracks:
            t.predict()
        n = len(meas)
        d2, logdet = mahalanobis_sq(self.tracks, meas.z, meas.R)
        app = appearance_distance(self.tracks, meas.embeddings if use_appearance else None, meas.has_embedding)
        cost = combined_cost(d2, logdet, app, cfg.gate_chi2, cfg.appearance_gate, cfg.appearance_weight)
        if cfg.birth_density > 0:
            # a detection is only this track's if that is likelier than a person newly appearing there:
            # N(z; Hx, S) >= birth_density, i.e. d^2 + log det S <= -2 log(2 pi birth_density). Binds for
            # long-coasting tracks, whose broad prediction would otherwise take a look-alike 2 m away.
            nll_max = self._nll_max
            cost[d2 + logdet > nll_max] = INFEASIBLE
            # the cost at which a pair is worth no more than a miss plus a birth (see ``assign``)
            limit = np.where(np.isnan(app), nll_max / cfg.gate_chi2,
                             (1.0 - cfg.appearance_weight) * nll_max / cfg.gate_chi2 + cfg.appearance_weight)
        else:
            limit = None
        free = np.ones(n, dtype=bool)

        confirmed = [i for i, t in enumerate(self.tracks) if t.is_confirmed]
        coasting = [i for i in confirmed if self.tracks[i].time_since_update > 1]
        tentative = [i for i, t in enumerate(self.tracks) if t.state is TrackState.TENTATIVE]
        # evidence accumulated while held (a sequential test): a per-row constant, so it only decides
        # between tracks contesting the same detection
        hold = np.array([t.hold_cost for t in self.tracks])[:, None] if self.tracks else np.zeros((0, 1))
        evidence = cost + hold if self.tracks else cost
        evidence[cost >= INFEASIBLE] = INFEASIBLE
        # the gains of pairing (see ``assign``), once for the whole matrix: every cascade level takes a slice
        self._gain = None if limit is None else pair_gains(cost, limit)
        self._gain_evidence = None if limit is None else pair_gains(evidence, limit + hold)
        matches = self._cascade(confirmed, evidence, free, meas, d2,
                               app if use_appearance and cfg.rescue_appearance_gate > 0 else None)
        if appearance_reid and coasting:
            matches += self._match_by_appearance(coasting, matches, meas, app, free)
        matches += self._match(tentative, cost, free, self._gain)

        held = self._ambiguous(matches, confirmed, evidence, cost, has_app=use_appearance and meas.embeddings is not None)
        self.rival_d2 = {}
        committed = [(i, j) for i, j in matches if i not in held]
        rivals = self._rivals(committed, d2, app)
        for (i, j), rival in zip(committed, rivals):
            t = self.tracks[i]
            self.rival_d2[t.id] = rival
            a, d = float(app[i, j]), float(d2[i, j])
            R = meas.R[j]
            if d > cfg.robust_d2:  # heavy-tailed floor points: down-weight a surprising one (Huber-like)
                R = R * (d / cfg.robust_d2)
            t.update(meas.z[j], R, meas.detections[j], float(meas.grounding[j]), step, d,
                     None if math.isnan(a) else a, add_appearance=not math.isfinite(rival))
        matched_rows = {i for i, _ in matches}
        for i, t in enumerate(self.tracks):
            if i in held:
                t.ambiguous_steps += 1
                t.hold_cost += held[i]
            else:
                t.ambiguous_steps = 0
                t.hold_cost = 0.0
            if i not in matched_rows or i in held:
                t.mark_missed(protected=(t.id == protected))
        for j in free.nonzero()[0]:
            self.tracks.append(Track(self._id_offset + self._next_id, self.label, meas.z[j], meas.R[j], self.model,
                                     cfg, meas.detections[j], float(meas.grounding[j]), step))
            self._next_id += 1
        self.tracks = [t for t in self.tracks if t.state is not TrackState.DELETED]
        return self.tracks

    def _rivals(self, pairs: list[tuple[int, int]], d2: np.ndarray, app: np.ndarray) -> list[float]:
        """Per matched (track, detection) pair: the smallest d^2 of another look-alike detection inside the
        track's gate, or of another confirmed track to the detection (inf if none)."""
        if not pairs:
            return []
        if len(self.tracks) == 1 and d2.shape[1] == 1:  # one track, one detection (the opponent, mostly)
            return [math.inf]
        cfg = self.cfg
        in_gate = (d2 <= cfg.gate_chi2) & (np.isnan(app) | (app <= cfg.appearance_gate))
        gated = np.where(in_gate, d2, np.inf)
        rows, cols = np.array(pairs).T
        k = np.arange(len(pairs))
        other_detections = gated[rows]  # (M, N)
        other_detections[k, cols] = np.inf
        confirmed = np.array([t.is_confirmed for t in self.tracks], dtype=bool)
        other_tracks = np.where(confirmed[:, None], gated[:, cols], np.inf)  # (T, M)
        other_tracks[rows, k] = np.inf
        return np.minimum(other_detections.min(axis=1), other_tracks.min(axis=0)).tolist()

    def _ambiguous(self, matches: list[tuple[int, int]], confirmed: list[int], evidence: np.ndarray,
                   cost: np.ndarray, has_app: bool) -> dict[int, float]:
        """Confirmed tracks whose assignment this step is a near-tie with a swap (two look-alikes at one
        spot, or one hiding the other), mapped to this step's cost of the contested detection. They coast
        instead of committing and add that cost to their ``hold_cost`` until the accumulated evidence
        separates them by ``ambiguity_d2`` or ``ambiguity_hold`` steps pass, so a crossing does not hand
        one's detections to the other. ``hold_cost`` is a per-row constant, so it weighs where a track
        without a detection of its own contests another's; for two held tracks that each have one it
        cancels in the swap gap, and they stay held until this step's costs alone separate them."""
        cfg = self.cfg
        if cfg.ambiguity_hold == 0 or len(confirmed) < 2:
            return {}
        margin = cfg.ambiguity_d2 / cfg.gate_chi2 * ((1.0 - cfg.appearance_weight) if has_app else 1.0)
        col_of = {i: j for i, j in matches}
        ev, co = evidence.tolist(), cost.tolist()  # the scalar reads below are faster on Python lists
        # only recently seen (or already held) tracks can contest: an old coasting track whose broad
        # prediction drifts over a well-tracked person must not freeze that person's track
        live = {i for i in confirmed
                if self.tracks[i].time_since_update <= cfg.ambiguity_max_unseen or self.tracks[i].ambiguous_steps}
        held: dict[int, float] = {}
        for i, j in matches:
            if i not in live or ev[i][j] >= INFEASIBLE:  # not contested: a rescue outside the gate
                continue
            for k in live:
                if k == i or ev[k][j] >= INFEASIBLE:
                    continue
                # a held track contests beyond ``ambiguity_max_unseen`` only a track held with it, and the
                # evidence it gathered while held weighs only there: a held clone's broadening prediction
                # and past costs say nothing about a detection a well-tracked person just matched
                together = bool(self.tracks[i].ambiguous_steps and self.tracks[k].ambiguous_steps)
                if not together and self.tracks[k].time_since_update > cfg.ambiguity_max_unseen:
                    continue
                e = ev if together else co
                l = col_of.get(k)
                if l is None:
                    gap = e[k][j] - e[i][j]
                elif e[i][l] < INFEASIBLE:
                    gap = e[i][l] + e[k][j] - e[i][j] - e[k][l]
                else:
                    continue
                if gap < margin:
                    held[i] = co[i][j]
                    held[k] = co[k][l] if l is not None else co[k][j]
        return {i: c for i, c in held.items() if self.tracks[i].ambiguous_steps < cfg.ambiguity_hold}

    def _cascade(self, confirmed: list[int], evidence: np.ndarray, free: np.ndarray,
                 meas: Measurements, d2: np.ndarray, app: np.ndarray | None) -> list[tuple[int, int]]:
        """Match confirmed tracks in order of steps unseen (DeepSORT's matching cascade), so a long-coasting
        track's broad prediction cannot take a detection from a track seen a moment ago. A track held at a
        crossing (see :meth:`_ambiguous`) counts as seen a step ago, here and in the rescue: it was detected,
        only contested, and must not lose that detection to a neighbour because its steps unseen grew.
        Before any track unseen for longer than ``rescue_max_unseen`` steps is matched, such recently seen
        tracks left unmatched may take a free detection within ``rescue_distance`` of their prediction (a
        floor point thrown off by occlusion or the image edge belongs to the person just seen there, not to
        a track that has been coasting for seconds), unless another unmatched confirmed track, unseen for at most
        ``ambiguity_max_unseen`` steps, has that detection inside its gate and nearer its own prediction (then
        it is that track's: the person it follows, seen again after a step or two hidden, not the rescued
        track's, which that person now hides), or its appearance distance ``app`` (T, N; ``None`` when
        appearance is not used or the gate is off) to the track exceeds ``rescue_appearance_gate`` (someone
        who looks different is not a thrown floor point of the person just seen)."""
        cfg = self.cfg
        if not cfg.cascade:
            return self._match(confirmed, evidence, free, self._gain_evidence)
        matches: list[tuple[int, int]] = []
        unseen = {i: 1 if self.tracks[i].ambiguous_steps else self.tracks[i].time_since_update for i in confirmed}
        rescued = cfg.rescue_distance <= 0
        for level in sorted(set(unseen.values())):
            if not rescued and level > cfg.rescue_max_unseen:
                matches += self._rescue(confirmed, unseen, matches, meas, free, d2, app)
                rescued = True
            matches += self._match([i for i in confirmed if unseen[i] == level], evidence, free,
                                   self._gain_evidence)
        if not rescued:
            matches += self._rescue(confirmed, unseen, matches, meas, free, d2, app)
        return matches

    def _rescue(self, confirmed: list[int], unseen: dict[int, int], matches: list[tuple[int, int]],
                meas: Measurements, free: np.ndarray, d2: np.ndarray, app: np.ndarray | None
                ) -> list[tuple[int, int]]:
        taken = {i for i, _ in matches}
        rows = [i for i in confirmed if i not in taken and unseen[i] <= self.cfg.rescue_max_unseen]
        cols = free.nonzero()[0]
        if not rows or cols.size == 0:
            return []
        cfg = self.cfg
        xy = np.array([self.tracks[i].x[:2] for i in rows])
        z = meas.z[cols]
        dist = np.linalg.norm(z[None] - xy[:, None], axis=2)
        ok = dist <= cfg.rescue_distance
        if meas.origin is not None and cfg.rescue_bearing > 0:
            # floor points err mostly in range (occlusion, lidar hitting another body), rarely in bearing
            a, b = xy - meas.origin, z - meas.origin
            ra, rb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
            da = np.abs(np.angle(np.exp(1j * (np.arctan2(b[:, 1], b[:, 0])[None] - np.arctan2(a[:, 1], a[:, 0])[:, None]))))
            ok |= (da <= cfg.rescue_bearing) & (np.abs(rb[None] - ra[:, None]) <= cfg.rescue_range * ra[:, None])
        # a detection inside the gate of another unmatched track seen a moment ago (so its prediction is still
        # sharp), and nearer that track's prediction, is that track's
        others = [i for i in confirmed if i not in taken and unseen[i] <= cfg.ambiguity_max_unseen]
        if len(others) > 1:
            oxy = np.array([self.tracks[i].x[:2] for i in others])
            other_dist = np.linalg.norm(z[None] - oxy[:, None], axis=2)  # (O, C)
            claims = (d2[np.ix_(others, cols)] <= cfg.gate_chi2)[:, None, :] & (other_dist[:, None, :] < dist[None])
            claims &= (np.array(others)[:, None] != np.array(rows)[None, :])[:, :, None]  # (O, R, C)
            ok &= ~claims.any(axis=0)
        if app is not None:
            ok &= ~(app[np.ix_(rows, cols)] > cfg.rescue_appearance_gate)  # NaN (unknown appearance) never vetoes
        cost = np.where(ok, dist, INFEASIBLE)
        out = [(rows[r], int(cols[c])) for r, c in assign(cost)]
        for _, j in out:
            free[j] = False
        return out

    @staticmethod
    def _match(rows: list[int], cost: np.ndarray, free: np.ndarray,
               gain: np.ndarray | None = None) -> list[tuple[int, int]]:
        """Assign ``rows`` to the free detections by ``gain`` (the matrix's :func:`pair_gains`) if given,
        else by ``cost``; the matched detections are no longer free."""
        cols = free.nonzero()[0]
        if not rows or cols.size == 0:
            return []
        pairs = assign(cost[rows][:, cols]) if gain is None else assign_gains(gain[rows][:, cols])
        out = [(rows[r], int(cols[c])) for r, c in pairs]
        for _, j in out:
            free[j] = False
        return out

    def _match_by_appearance(self, coasting: list[int], matches: list[tuple[int, int]], meas: Measurements,
                             app: np.ndarray, free: np.ndarray) -> list[tuple[int, int]]:
        """Re-identify coasting tracks left unmatched by a close appearance match to their gallery, within the
        distance a walker could stray from the track's prediction since it was last seen (``reid_speed``)."""
        cfg = self.cfg
        taken = {i for i, _ in matches}
        rows = [i for i in coasting if i not in taken]
        cols = free.nonzero()[0]
        if not rows or cols.size == 0:
            return []
        cost = np.full((len(rows), cols.size), 1e6)
        for r, i in enumerate(rows):
            t = self.tracks[i]
            sigma = np.sqrt(0.5 * np.trace(meas.R[cols], axis1=1, axis2=2))
            reach = cfg.reid_speed * t.time_since_update * cfg.dt + 3.0 * sigma
            dist = np.linalg.norm(meas.z[cols] - t.x[:2], axis=1)
            a = app[i, cols]
            ok = (dist <= reach) & ~np.isnan(a) & (a <= cfg.reid_appearance_gate)
            cost[r, ok] = a[ok]
        pairs = assign(cost)
        out = [(rows[r], int(cols[c])) for r, c in pairs]
        for _, j in out:
            free[j] = False
        return out
