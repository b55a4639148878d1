"""Learned perception stages: checkpoint, CNN detector, crop embedder, text grounder, training smoke test."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from comatrack import registry
from comatrack.contract import Detector, Embedder, Grounder
from comatrack.perception import CNNDetector, CNNEmbedder, OracleDetector, PerceptionInputError, TextGrounder
from comatrack.perception.common import box_iou
from comatrack.perception.learned import DEFAULT_CHECKPOINT
from comatrack.perception.networks import TextEncoder, Vocabulary, decode
from comatrack.perception.synthetic import SyntheticScene, render

pytestmark = pytest.mark.skipif(not DEFAULT_CHECKPOINT.exists(), reason="no trained perception checkpoint")


@pytest.fixture(scope="module")
def frames():
    """A few labelled DT val frames from the simulator (skipped when the simulator is unavailable)."""
    data = pytest.importorskip("comatrack.learning.perception_data")
    try:
        return data.collect("dt", "val", [0, 1, 3], every=10, steps=20)
    except ImportError as error:  # pragma: no cover - sim missing
        pytest.skip(f"simulator unavailable: {error}")


def test_checkpoint_is_small_and_loads_weights_only() -> None:
    assert DEFAULT_CHECKPOINT.stat().st_size < 3e6
    state = torch.load(DEFAULT_CHECKPOINT, map_location="cpu", weights_only=True)
    assert {"detector", "crop", "text", "vocab", "config"} <= set(state)


def test_registry_builds_learned_stages() -> None:
    assert isinstance(registry.build("detector", "cnn"), Detector)
    assert isinstance(registry.build("embedder", "cnn"), Embedder)
    assert isinstance(registry.build("grounder", "text"), Grounder)
    with pytest.raises(ValueError, match="threshold"):
        registry.build("detector", "cnn", threshold=1.5)


def test_missing_checkpoint_raises_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="perception_training"):
        CNNDetector(checkpoint=str(tmp_path / "none.pt"))


def test_cnn_detector_finds_the_target_in_front_and_nothing_in_an_empty_room(frames) -> None:
    first = frames[0]
    obs = first.observation
    dets = CNNDetector().detect(obs)
    truth = [d for d in OracleDetector().detect(obs) if d.extra["seg_id"] == first.target][0]
    best = max(box_iou(p[1], truth.box)[0, 0] for d in dets for p in d.extra["parts"] if p[0] == truth.view)
    assert best >= 0.5
    person = next(d for d in dets if any(box_iou(p[1], truth.box)[0, 0] >= 0.5 for p in d.extra["parts"]))
    assert np.linalg.norm(person.floor_xy - first.people[first.target]["xy"]) < 0.5
    empty = render(SyntheticScene())
    assert CNNDetector().detect(empty) == []


def test_decode_places_peaks_and_keeps_images_apart() -> None:
    heat = torch.full((3, 2, 6, 8), -9.0)
    size, offset = torch.zeros(3, 2, 6, 8), torch.zeros(3, 2, 6, 8)
    heat[0, 0, 2, 3], offset[0, :, 2, 3], size[0, :, 2, 3] = 2.0, torch.tensor([0.25, -0.25]), torch.tensor([np.log(2.0), 0.0])
    heat[2, 1, 4, 6] = 1.0  # a robot in the last image, nothing in the middle one
    heat[2, 0, 4, 1] = 0.5
    out = decode(heat, size, offset, threshold=0.3, stride=4)
    assert [len(d) for d in out] == [1, 0, 2]
    box, score, cls = out[0][0]
    np.testing.assert_allclose(box, [(3.75 - 1.0) * 4, (2.25 - 0.5) * 4, (3.75 + 1.0) * 4, (2.25 + 0.5) * 4])
    assert cls == 0 and score == pytest.approx(float(torch.sigmoid(torch.tensor(2.0))))
    assert [d[2] for d in out[2]] == [1, 0]  # best first
    rng = torch.Generator().manual_seed(0)
    heat, size = torch.randn(4, 2, 24, 32, generator=rng), torch.randn(4, 2, 24, 32, generator=rng)
    offset = torch.rand(4, 2, 24, 32, generator=rng) - 0.5
    batched = decode(heat, size, offset, threshold=0.2)
    alone = [decode(heat[b:b + 1], size[b:b + 1], offset[b:b + 1], threshold=0.2)[0] for b in range(4)]
    assert [[(list(b), s, c) for b, s, c in d] for d in batched] == [[(list(b), s, c) for b, s, c in d] for d in alone]


def _decode_reference(heat, size, offset, threshold, max_per_image=16, nms_iou=0.5, stride=4):
    """``decode`` written peak by peak, image by image (the vectorised one must agree exactly)."""
    best, cls = torch.sigmoid(heat).max(dim=1)
    peaks = (best == torch.nn.functional.max_pool2d(best[:, None], 3, 1, 1)[:, 0]) & (best >= threshold)
    out = []
    for b in range(heat.shape[0]):
        ys, xs = torch.nonzero(peaks[b], as_tuple=True)
        dets = []
        for k in torch.argsort(best[b, ys, xs], descending=True)[:max_per_image].tolist():
            y, x = int(ys[k]), int(xs[k])
            cx, cy = (x + 0.5 + float(offset[b, 0, y, x])) * stride, (y + 0.5 + float(offset[b, 1, y, x])) * stride
            w = float(torch.exp(size[b, 0, y, x].clamp(-3, 4))) * stride
            h = float(torch.exp(size[b, 1, y, x].clamp(-3, 4))) * stride
            box = np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
            if all(box_iou(box, kept)[0, 0] <= nms_iou for kept, _, _ in dets):
                dets.append((box, float(best[b, y, x]), int(cls[b, y, x])))
        out.append(dets)
    return out


@pytest.mark.parametrize("threshold", [0.05, 0.99])  # every image at the cap of 16; some under it
@pytest.mark.parametrize("ties", [False, True])  # True: plateaus of equal scores, each cell of one a peak
def test_decode_matches_a_peak_by_peak_reference(threshold: float, ties: bool) -> None:
    rng = torch.Generator().manual_seed(1)
    heat, size = 2 * torch.randn(5, 2, 24, 32, generator=rng), torch.randn(5, 2, 24, 32, generator=rng)
    if ties:
        heat = torch.round(heat)
    heat[3] = -9.0  # an image without peaks between others
    offset = torch.rand(5, 2, 24, 32, generator=rng) - 0.5
    got, want = decode(heat, size, offset, threshold), _decode_reference(heat, size, offset, threshold)
    assert [len(d) for d in got] == [len(d) for d in want] and len(got[3]) == 0
    for g, w in zip(got, want):
        for (gb, gs, gc), (wb, ws, wc) in zip(g, w):
            np.testing.assert_allclose(gb, wb, rtol=0, atol=1e-9)
            assert gs == ws and gc == wc


def test_robot_detections_use_the_robot_body_radius() -> None:
    data = pytest.importorskip("comatrack.learning.perception_data")
    frames = data.collect("duel-static", "val", [0], every=10, steps=20)  # the opponent is ahead
    default, wide = CNNDetector(), CNNDetector(robot_body_radius=0.35)
    moved = 0
    for frame in frames:
        a, b = default.detect(frame.observation), wide.detect(frame.observation)
        assert [d.floor_xy.tolist() for d in a if d.label == "person"] == [d.floor_xy.tolist() for d in b if d.label == "person"]
        for da, db in zip([d for d in a if d.label == "robot"], [d for d in b if d.label == "robot"]):
            if da.extra["lidar"]:
                # centre = struck surface + radius: 0.2 m farther, and the returns averaged span 2 radii
                assert np.hypot(*db.floor_xy) - np.hypot(*da.floor_xy) >= 0.15
                moved += 1
    assert moved >= 1
    with pytest.raises(ValueError, match="robot_body_radius"):
        CNNDetector(robot_body_radius=-0.1)


def test_cnn_detector_recall_and_precision_on_sim_frames(frames) -> None:
    tp = fp = fn = 0
    for frame in frames:
        obs = frame.observation
        preds = CNNDetector().detect(obs)
        for view in obs.images:
            truth = [d.box for d in OracleDetector(fuse=False, robots=False).detect(obs)
                     if d.view == view and d.box[3] - d.box[1] >= 12]
            boxes = [p[1] for d in preds if d.label == "person" for p in d.extra["parts"] if p[0] == view]
            iou = box_iou(np.array(boxes).reshape(-1, 4), np.array(truth).reshape(-1, 4))
            hit = iou.max(axis=0) >= 0.5 if len(boxes) else np.zeros(len(truth), bool)
            tp += int(hit.sum())
            fn += int((~hit).sum())
            fp += int(np.sum(iou.max(axis=1, initial=0) < 0.1)) if len(truth) else len(boxes)
    assert tp / (tp + fn) >= 0.8
    assert tp / max(tp + fp, 1) >= 0.7


def test_cnn_embedding_same_person_later_is_closer_than_others(frames) -> None:
    embedder = CNNEmbedder()
    by_episode: dict[int, list] = {}
    for frame in frames:
        by_episode.setdefault(frame.episode, []).append(frame)
    hits = total = 0
    for episode in by_episode.values():
        a, b = episode[0], episode[-1]
        ga = embedder.embed(a.observation, [d for d in OracleDetector(robots=False).detect(a.observation)
                                            if d.box[3] - d.box[1] >= 10])
        qb = embedder.embed(b.observation, [d for d in OracleDetector(robots=False).detect(b.observation)
                                            if d.box[3] - d.box[1] >= 10])
        ids = [d.extra["seg_id"] for d in ga]
        for q in qb:
            if q.extra["seg_id"] in ids and len(ga) >= 2:
                sims = np.stack([g.embedding for g in ga]) @ q.embedding
                hits += ids[int(np.argmax(sims))] == q.extra["seg_id"]
                total += 1
    assert total >= 3 and hits / total >= 0.75
    assert all(abs(np.linalg.norm(d.embedding) - 1.0) < 1e-4 for d in qb)


def test_text_grounder_picks_the_described_person(frames) -> None:
    grounder = TextGrounder()
    hits = total = 0
    for frame in frames:
        obs = frame.observation
        people = [d for d in OracleDetector(robots=False).detect(obs) if d.box[3] - d.box[1] >= 10]
        ids = [d.extra["seg_id"] for d in people]
        if frame.target not in ids or len(people) < 2:
            continue
        scores = grounder.score(obs.instruction, obs, people)
        assert np.all((scores >= 0) & (scores <= 1))
        hits += ids[int(np.argmax(scores))] == frame.target
        total += 1
    assert total >= 2 and hits / total >= 0.75
    neutral = grounder.score("Follow the first person in your line of sight", obs, people)
    assert np.allclose(neutral, 0.5)


def test_text_grounder_swapping_colours_changes_the_choice(frames) -> None:
    grounder = TextGrounder()
    a = grounder.text_embedding("Follow the person in the red shirt and blue jeans.")
    b = grounder.text_embedding("Follow the person in the blue shirt and red jeans.")
    c = grounder.text_embedding("Your target is the man with a red top and blue pants; chase them.")
    assert float(a @ c) > float(b @ c)


def test_eval_perception_takes_another_checkpoint(frames, tmp_path: Path) -> None:
    from comatrack.learning.perception_eval import evaluate_family

    def figures(**kwargs) -> str:
        out = evaluate_family(frames[:2], "cnn", **kwargs)
        return json.dumps({k: v for k, v in out.items() if not k.startswith("latency")}, sort_keys=True)  # NaN too

    assert figures(checkpoint=str(DEFAULT_CHECKPOINT)) == figures()
    with pytest.raises(FileNotFoundError, match="nothing.pt"):
        evaluate_family(frames[:1], "cnn", checkpoint=str(tmp_path / "nothing.pt"))


def test_eval_perception_sets_stage_parameters(frames) -> None:
    from comatrack.learning.perception_eval import evaluate_family, stage_params

    assert stage_params(["detector.threshold=0.9", "grounder.x=abc"]) == {"detector": {"threshold": 0.9},
                                                                        "grounder": {"x": "abc"}}
    for bad in ("threshold=0.9", "memory.gate=1", "detector.=1", "detector.threshold"):
        with pytest.raises(ValueError, match="--set"):
            stage_params([bad])
    strict = evaluate_family(frames[:2], "cnn", params=stage_params(["detector.threshold=0.95"]))
    assert strict["tp"] + strict["fp"] < evaluate_family(frames[:2], "cnn")["tp"]
    with pytest.raises(ValueError, match="no_such"):
        evaluate_family(frames[:1], "cnn", params={"detector": {"no_such": 1}})


def test_learned_stages_reject_bad_input(frames) -> None:
    obs = frames[0].observation
    images = dict(obs.images)
    images["front"] = images["front"][:50]
    with pytest.raises(PerceptionInputError, match="front"):
        CNNDetector().detect(dataclasses.replace(obs, images=images))
    with pytest.raises(PerceptionInputError, match="right"):
        CNNDetector().detect(dataclasses.replace(obs, images={k: v for k, v in obs.images.items() if k != "right"}))
    lidar = np.full_like(obs.lidar, np.nan)
    assert isinstance(CNNDetector().detect(dataclasses.replace(obs, lidar=lidar)), list)
    assert CNNEmbedder().embed(obs, []) == []


def test_text_encoder_handles_unknown_words_and_padding() -> None:
    vocab = Vocabulary(["follow", "red", "shirt"])
    tokens = vocab.encode(["follow red shirt", "zzz"])
    assert tokens.shape == (2, 3) and tokens[1, 0] == 1 and tokens[1, 1] == 0
    net = TextEncoder(len(vocab)).eval()
    with torch.no_grad():
        alone = net(vocab.encode(["zzz"]))
        padded = net(tokens)[1:]
    torch.testing.assert_close(alone, padded, atol=1e-5, rtol=1e-5)


@pytest.mark.slow
def test_frames_rendered_by_two_processes_are_those_of_one() -> None:
    from comatrack.learning.perception_training import TrainArgs, load_frames

    args = dict(episodes=2, duel_episodes=1, at_episodes=1, every=10, steps=10)
    one, two = load_frames(TrainArgs(workers=1, **args)), load_frames(TrainArgs(workers=2, **args))
    assert [(f.episode, f.step) for f in one] == [(f.episode, f.step) for f in two]
    assert {f.episode for f in one} == {0, 1, 10_000, 20_000}  # duel and AT identities kept apart from DT's
    assert {f.suite for f in one} == {"dt", "duel-random", "at"}
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a.obs["rgb"], b.obs["rgb"])
    assert {f.episode for f in load_frames(TrainArgs(workers=1, **{**args, "duel_episodes": 0}))} == {0, 1, 20_000}


@pytest.mark.slow
def test_at_frames_train_the_detector_but_not_the_encoders() -> None:
    from comatrack.learning.perception_training import TrainArgs, build_crop_set, build_detection_set, load_frames

    frames = load_frames(TrainArgs(workers=1, episodes=1, duel_episodes=0, at_episodes=1, every=10, steps=10))
    at = [f for f in frames if f.suite == "at"]
    assert at and len(at) < len(frames)
    images, _ = build_detection_set(frames)
    assert len(images) == 4 * len(frames)
    crops = build_crop_set(frames, min_height=6.0)
    assert len(crops.boxes) and 20_000 not in set(crops.episode.tolist())
    assert len(build_crop_set(at, min_height=6.0).boxes) == 0


def test_a_frame_cache_rendered_with_other_arguments_is_refused(tmp_path: Path) -> None:
    import pickle

    from comatrack.learning.perception_data import write_frame_cache as write_cache
    from comatrack.learning.perception_training import (CALIBRATION_FIELDS, TRAINING_FIELDS, TrainArgs, cache_key,
                                                         load_calibration_frames, load_frames)

    path = tmp_path / "frames.pkl"
    args = TrainArgs(cache=str(path), workers=1)
    write_cache(path, cache_key(args, TRAINING_FIELDS), ["frame"])
    write_cache(str(path) + ".calib", cache_key(args, CALIBRATION_FIELDS), ["calibration frame"])
    assert load_frames(args) == ["frame"]  # read back, nothing rendered
    assert load_calibration_frames(args) == ["calibration frame"]
    with pytest.raises(ValueError, match=r"at_episodes 0 \(now 3\)"):
        load_frames(dataclasses.replace(args, at_episodes=3))
    with pytest.raises(ValueError, match=r"calib_episodes 12 \(now 4\)"):
        load_calibration_frames(dataclasses.replace(args, calib_episodes=4))
    with open(path, "wb") as handle:  # a cache written before the arguments were recorded
        pickle.dump(["frame"], handle)
    with pytest.raises(ValueError, match="older version"):
        load_frames(args)


@pytest.mark.slow
def test_opponent_views_label_the_trackers_own_body_as_a_robot() -> None:
    from comatrack.learning.perception_data import collect
    from comatrack.perception.oracle import mask_boxes, seg_label

    plain = collect("duel-random", "train", range(1), every=10, steps=30, seed=0)
    both = collect("duel-random", "train", range(1), every=10, steps=30, seed=0, opponent_views=True)
    assert len(both) == 2 * len(plain)
    for a, b in zip(plain, both[::2]):  # the tracker's frames are unchanged
        np.testing.assert_array_equal(a.obs["rgb"], b.obs["rgb"])

    def robots(frame):
        return {sid for view in frame.obs["segmentation"] for sid, _, _ in mask_boxes(view, 4) if seg_label(sid) == "robot"}

    tracker_sees = set().union(*(robots(f) for f in both[::2]))
    opponent_sees = set().union(*(robots(f) for f in both[1::2]))
    assert tracker_sees and opponent_sees and tracker_sees.isdisjoint(opponent_sees)  # each sees the other
    first_person = next(iter(both[0].people))
    assert not np.allclose(both[0].people[first_person]["xy"], both[1].people[first_person]["xy"])


@pytest.mark.slow
def test_training_runs_deterministically_with_tiny_budget(tmp_path: Path) -> None:
    from comatrack.learning.perception_training import TrainArgs, train

    args = dict(episodes=1, duel_episodes=0, calib_episodes=1, every=10, steps=20, detector_epochs=1,
                embed_steps=3, batch=8, threads=1, cache=str(tmp_path / "frames.pkl"))
    first = train(TrainArgs(out=str(tmp_path / "a.pt"), **args), log=lambda *_: None)
    second = train(TrainArgs(out=str(tmp_path / "b.pt"), **args), log=lambda *_: None)
    for key in ("detector", "crop", "text"):
        for name, tensor in first[key].items():
            torch.testing.assert_close(tensor, second[key][name], rtol=0, atol=0, msg=f"{key}.{name}")
    assert first["config"]["threshold"] == second["config"]["threshold"]
    assert 0.0 < first["config"]["threshold"] < 1.0
    loaded = CNNDetector(checkpoint=str(tmp_path / "a.pt"))
    assert loaded.threshold == first["config"]["threshold"]
    assert isinstance(loaded.detect(render(SyntheticScene())), list)


@pytest.mark.slow
def test_two_process_training_rewrites_the_same_bytes(tmp_path: Path) -> None:
    """workers=2 without a cache renders into a temporary one; the checkpoint must not record its random
    path, or the same command could never rewrite a shipped checkpoint byte for byte."""
    from comatrack.learning.perception_training import TrainArgs, train

    args = TrainArgs(out=str(tmp_path / "p.pt"), episodes=1, duel_episodes=0, calib_episodes=1, every=10,
                     steps=20, detector_epochs=1, embed_steps=3, batch=8, threads=1, workers=2)
    written = []
    for _ in range(2):
        checkpoint = train(args, log=lambda *_: None)
        written.append((tmp_path / "p.pt").read_bytes())
    assert checkpoint["args"]["cache"] == ""
    assert written[0] == written[1]


def test_split_bodies_finds_a_look_alike_half_behind_the_target() -> None:
    """AT val episode 3, steps 40-48: a clone (seg id 1001) steps out from behind the target; the CNN
    boxes the two as one, between them, and the lidar gives each its own detection and box."""
    data = pytest.importorskip("comatrack.learning.perception_data")
    frames = [f for f in data.collect("at", "val", [3], every=4, steps=48, seed=0) if f.step >= 40]
    plain, split = CNNDetector(split_bodies=False), CNNDetector()
    for frame in frames:
        clone = frame.people[1001]["xy"]

        def nearest(detections):
            return min(float(np.linalg.norm(d.floor_xy - clone)) for d in detections
                       if d.label == "person" and d.floor_xy is not None)

        found = split.detect(frame.observation)
        assert nearest(plain.detect(frame.observation)) > 0.2 and nearest(found) < 0.1
        parts = [d for d in found if d.extra.get("split")]
        assert len(parts) >= 2 and len({tuple(d.box) for d in parts}) == len(parts)


def test_a_target_whose_feet_the_opponent_hides_is_put_on_the_floor_from_its_head() -> None:
    """Duel-competitive val episode 11, steps 12-24: the opponent robot stands between the camera and the
    target, and the target's box ends on the robot's outline, not on the floor: from the box's bottom the
    target lands 1.1-1.5 m short of where it stands; from its top at the nominal height, within 0.2 m."""
    data = pytest.importorskip("comatrack.learning.perception_data")
    frames = [f for f in data.collect("duel-competitive", "val", [11], every=6, steps=24) if f.step >= 12]
    bottom, top = CNNDetector(), CNNDetector(feet_behind_robots=True)

    def target_error(detector, frame):
        target = frame.people[frame.target]["xy"]
        return min(float(np.linalg.norm(d.floor_xy - target)) for d in detector.detect(frame.observation)
                   if d.label == "person" and d.floor_xy is not None)

    assert len(frames) == 3
    for frame in frames:
        assert target_error(bottom, frame) > 1.0 and target_error(top, frame) < 0.2
