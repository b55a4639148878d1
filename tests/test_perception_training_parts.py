"""Pieces of the perception training: threshold calibration, the pasted look-alikes, token noise, the clean
augmentation grammar,
stride-2 targets, the context levels, the GIoU box loss, warm start, BatchNorm folding and the checkpoint's
threshold and architecture (no simulator)."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from comatrack.contract import SEG_PERSON_BASE
from comatrack.learning.perception_training import (SHIPPED_CHECKPOINT, TrainArgs, build_detection_set,
                                                    calibrate_threshold, centre_giou_loss, detector_targets,
                                                    field_docs, main, paste_clone, token_noise, warm_start)
from comatrack.perception import CNNDetector
from comatrack.perception.language import tokenize
from comatrack.perception.networks import STRIDE, UNK, DetectorNet, Vocabulary, fuse_batchnorm
from comatrack.perception.phrases import compose


class _FixedDetector(torch.nn.Module):
    """Stands in for the detector: one person peak per view at given cells and scores."""

    def __init__(self, peaks: list[tuple[int, int, float, float, float]]) -> None:
        super().__init__()
        self.peaks = peaks  # (cell y, cell x, score, log w, log h)

    def forward(self, images: torch.Tensor):
        b, _, h, w = images.shape
        heat = torch.full((b, 2, h // STRIDE, w // STRIDE), -20.0)
        size = torch.zeros((b, 2, h // STRIDE, w // STRIDE))
        offset = torch.zeros_like(size)
        for y, x, score, lw, lh in self.peaks:
            heat[:, 0, y, x] = float(np.log(score / (1 - score)))
            size[:, 0, y, x], size[:, 1, y, x] = lw, lh
        return heat, size, offset


def _frame(boxes: list[tuple[int, int, int, int]], height: int = 96, width: int = 128):
    seg = np.zeros((4, height, width), np.int32)
    for i, (x0, y0, x1, y1) in enumerate(boxes):
        seg[:, y0:y1, x0:x1] = SEG_PERSON_BASE + i
    return SimpleNamespace(obs={"rgb": np.zeros((4, height, width, 3), np.uint8), "segmentation": seg})


def test_calibration_picks_the_lowest_threshold_reaching_the_precision() -> None:
    # one person box 8x20 px centred on (40, 50); a true peak there (score 0.8) and a false one (0.3)
    frame = _frame([(36, 40, 44, 60)])
    cy, cx = int(50 / STRIDE), int(40 / STRIDE)
    true_peak = (cy, cx, 0.8, float(np.log(8 / STRIDE)), float(np.log(20 / STRIDE)))
    false_peak = (int(20 / STRIDE), int(100 / STRIDE), 0.3, float(np.log(8 / STRIDE)), float(np.log(20 / STRIDE)))
    # the decoder puts the centre at (cell + 0.5) * STRIDE: shift the truth box to match it exactly
    centre_x, centre_y = (cx + 0.5) * STRIDE, (cy + 0.5) * STRIDE
    frame = _frame([(int(centre_x - 4), int(centre_y - 10), int(centre_x + 4), int(centre_y + 10))])
    net = _FixedDetector([true_peak, false_peak])
    threshold, table = calibrate_threshold(net, [frame], target_precision=0.9)
    assert 0.3 < threshold <= 0.32  # the false peak is cut, the true one kept
    p, r = table[threshold]
    assert p == 1.0 and r == 1.0
    assert table[0.1] == (0.5, 1.0)
    # unreachable precision: best F1 instead (still cuts the false peak)
    only_false = _FixedDetector([false_peak])
    threshold, table = calibrate_threshold(only_false, [frame], target_precision=0.9)
    assert all(p == 0.0 for p, _ in table.values())
    assert calibrate_threshold(net, [], 0.9)[0] == 0.4


def test_a_pasted_clone_stands_beside_its_original_with_its_own_box() -> None:
    frame = _frame([(40, 20, 52, 80)])  # one person 12 px wide
    rgb, seg = frame.obs["rgb"][0].copy(), frame.obs["segmentation"][0]
    rgb[seg == SEG_PERSON_BASE] = (200, 30, 30)
    fronts = behinds = 0
    for seed in range(40):
        out_rgb, out_seg = paste_clone(rgb, seg, np.random.default_rng(seed))
        assert np.array_equal(seg, frame.obs["segmentation"][0]) and out_seg is not seg  # inputs untouched
        copy = out_seg == SEG_PERSON_BASE + 1
        ys, xs = np.nonzero(copy)
        shift = xs.max() + 1 - 52 if xs.mean() > 46 else 40 - xs.min()  # from the copy's far edge
        assert 6 <= shift <= 14 and ys.min() == 20 and ys.max() == 79  # 0.5-1.1 widths sideways, same rows
        assert np.all(out_rgb[copy] == (200, 30, 30))  # the same look
        original = np.count_nonzero(out_seg == SEG_PERSON_BASE)
        if original < 12 * 60:
            fronts += 1  # pasted in front: the original is partly hidden
        else:
            behinds += 1
            assert np.count_nonzero(copy) == 12 * 60 - max(0, 12 - shift) * 60  # only over the scene
    assert fronts > 5 and behinds > 5
    # a view without anyone tall enough is returned as it was
    small = _frame([(40, 20, 44, 26)])
    out_rgb, out_seg = paste_clone(small.obs["rgb"][0], small.obs["segmentation"][0], np.random.default_rng(0))
    assert np.array_equal(out_seg, small.obs["segmentation"][0]) and np.array_equal(out_rgb, small.obs["rgb"][0])


def test_pasting_adds_the_copies_to_the_detector_targets() -> None:
    frames = [_frame([(40, 20, 52, 80)]) for _ in range(5)]
    _, plain = build_detection_set(frames)
    _, pasted = build_detection_set(frames, paste=1.0, rng=np.random.default_rng(0))
    assert plain["mask"].sum() == 20 and pasted["mask"].sum() == 40  # one more centre in every view
    with pytest.raises(ValueError, match="rng"):
        build_detection_set(frames, paste=0.5)
    with pytest.raises(ValueError, match="paste must be in"):
        build_detection_set(frames, paste=1.5, rng=np.random.default_rng(0))


def test_token_noise_keeps_attribute_words_and_inserts_unknowns() -> None:
    vocab = Vocabulary(["follow", "the", "person", "in", "red", "shirt", "and", "blue", "trousers"])
    tokens = vocab.encode(["follow the person in red shirt and blue trousers"] * 200)
    keep = {vocab.index[w] for w in ("red", "shirt", "blue", "trousers")}
    rng = np.random.default_rng(0)
    noisy = token_noise(tokens, rng, keep, p_drop=0.5, p_insert=1.0)
    for row in noisy.tolist():
        ids = [t for t in row if t != 0]
        kept = [t for t in ids if t in keep]
        assert kept == [vocab.index[w] for w in ("red", "shirt", "blue", "trousers")]  # order kept
        assert 1 <= ids.count(UNK) <= 3
    again = token_noise(tokens, np.random.default_rng(0), keep, p_drop=0.5, p_insert=1.0)
    assert torch.equal(noisy, again)
    assert torch.equal(token_noise(tokens, rng, keep, p_drop=0.0, p_insert=0.0), tokens)


def test_augmentation_grammar_never_uses_the_test_templates_words() -> None:
    from comatrack.sim.instructions import DESCRIBED_TEMPLATES

    seen_words = {w for t in DESCRIBED_TEMPLATES["seen"] for w in tokenize(t)}
    unseen_only = {w for t in DESCRIBED_TEMPLATES["unseen"] for w in tokenize(t)} - seen_words
    assert unseen_only  # the pools do differ
    rng = np.random.default_rng(0)
    for _ in range(500):
        text = compose("red", "blue", rng, hat="white", backpack="black")
        words = set(tokenize(text))
        assert not words & unseen_only, text
        assert "red" in words and "blue" in words


def test_detector_targets_are_on_the_stride_grid() -> None:
    box = np.array([36.0, 40.0, 44.0, 60.0])
    t = detector_targets([(box, 0)], 96, 128)
    assert t["heat"].shape == (2, 96 // STRIDE, 128 // STRIDE)
    iy, ix = np.unravel_index(np.argmax(t["mask"]), t["mask"].shape)
    assert t["heat"][0, iy, ix] == 1.0 and t["mask"].sum() == 1
    cx = (ix + 0.5 + t["offset"][0, iy, ix]) * STRIDE
    cy = (iy + 0.5 + t["offset"][1, iy, ix]) * STRIDE
    assert cx == pytest.approx(40.0) and cy == pytest.approx(50.0)
    assert np.exp(t["size"][:, iy, ix]) * STRIDE == pytest.approx([8.0, 20.0])


def test_batchnorm_folding_keeps_the_outputs() -> None:
    torch.manual_seed(0)
    net = DetectorNet()
    net.train()
    with torch.no_grad():
        for _ in range(2):
            net(torch.rand(4, 3, 96, 128))
    net.eval()
    x = torch.rand(2, 3, 96, 128)
    with torch.no_grad():
        before = net(x)
        after = fuse_batchnorm(net)(x)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    for a, b in zip(before, after):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_detector_strides_and_warm_start() -> None:
    x = torch.rand(1, 3, 96, 128)
    with torch.no_grad():
        for stride in (2, 4):
            heat, size, offset = DetectorNet(stride=stride).eval()(x)
            cells = (1, 2, 96 // stride, 128 // stride)
            assert heat.shape == size.shape == offset.shape == cells
    with pytest.raises(ValueError, match="stride"):
        DetectorNet(stride=3)
    old = DetectorNet(stride=4)
    new = DetectorNet(stride=2)
    copied = warm_start(new, old.state_dict())
    assert 0 < copied < len(new.state_dict())
    torch.testing.assert_close(new.stem[0][0].weight, old.stem[0][0].weight, rtol=0, atol=0)


def test_detector_context_levels_and_warm_start_from_the_shallower_one() -> None:
    x = torch.rand(2, 3, 96, 128)
    with torch.no_grad():
        for coarsest in (8, 16):
            heat, _, _ = DetectorNet(coarsest=coarsest).eval()(x)
            assert heat.shape == (2, 2, 96 // STRIDE, 128 // STRIDE)
    with pytest.raises(ValueError, match="coarsest"):
        DetectorNet(coarsest=32)
    shallow, deep = DetectorNet(coarsest=8), DetectorNet(coarsest=16)
    assert warm_start(deep, shallow.state_dict()) == len(shallow.state_dict())  # every older tensor is reused
    assert set(deep.state_dict()) - set(shallow.state_dict()) >= {"lateral16.weight", "lateral16.bias"}


def _centre_maps(boxes: list[tuple[float, float, float, float]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(log-size, offset, mask) maps (B, ., 1, 1) of one centre cell per box ``(dx, dy, w, h)`` in cells."""
    b = torch.tensor(boxes, dtype=torch.float32)
    size = torch.log(b[:, 2:])[:, :, None, None]
    offset = b[:, :2][:, :, None, None]
    return size, offset, torch.ones(len(boxes), 1, 1, 1)


def test_centre_giou_loss_is_zero_on_the_truth_and_weighs_errors_by_box_size() -> None:
    truth = _centre_maps([(0.0, 0.0, 1.5, 4.0), (0.0, 0.0, 6.0, 16.0)])
    assert float(centre_giou_loss(*truth[:2], *truth)) == pytest.approx(0.0, abs=1e-6)
    shifted = _centre_maps([(0.5, 0.0, 1.5, 4.0), (0.5, 0.0, 6.0, 16.0)])
    small = float(centre_giou_loss(shifted[0][:1], shifted[1][:1], truth[0][:1], truth[1][:1], truth[2][:1]))
    large = float(centre_giou_loss(shifted[0][1:], shifted[1][1:], truth[0][1:], truth[1][1:], truth[2][1:]))
    assert 0.0 < large < small < 2.0  # the same half-cell shift costs a far (small) person more
    further = _centre_maps([(1.0, 0.0, 1.5, 4.0), (1.0, 0.0, 6.0, 16.0)])
    assert float(centre_giou_loss(*further[:2], *truth)) > float(centre_giou_loss(*shifted[:2], *truth))
    size = shifted[0].clone().requires_grad_(True)
    centre_giou_loss(size, shifted[1], *truth).backward()
    assert size.grad is not None and torch.count_nonzero(size.grad) > 0
    empty = torch.zeros(1, 1, 1, 1)
    assert float(centre_giou_loss(truth[0][:1], truth[1][:1], truth[0][:1], truth[1][:1], empty)) == 0.0


def test_detector_uses_the_checkpoint_threshold_and_stride(tmp_path: Path) -> None:
    from comatrack.perception.learned import DEFAULT_CHECKPOINT
    from comatrack.perception.synthetic import SyntheticPerson, SyntheticScene, render

    if not DEFAULT_CHECKPOINT.exists():
        pytest.skip("no trained perception checkpoint")
    state = torch.load(DEFAULT_CHECKPOINT, map_location="cpu", weights_only=True)
    state["config"] = {**state["config"], "threshold": 0.37}
    torch.save(state, tmp_path / "t.pt")
    assert CNNDetector(checkpoint=str(tmp_path / "t.pt")).threshold == 0.37
    assert CNNDetector(checkpoint=str(tmp_path / "t.pt"), threshold=0.6).threshold == 0.6
    # a checkpoint of the other architecture (stride 4, the first one's) loads and decodes at its stride
    other = 4 if state["config"].get("stride", 4) == 2 else 2
    state["detector"] = DetectorNet(stride=other).state_dict()
    state["config"].update(stride=other, coarsest=DetectorNet().coarsest)
    torch.save(state, tmp_path / "s.pt")
    detector = CNNDetector(checkpoint=str(tmp_path / "s.pt"), threshold=0.01)
    assert detector.models.detector.stride == other
    assert isinstance(detector.detect(render(SyntheticScene(people=(SyntheticPerson(3.0, 0.0),)))), list)
    # a checkpoint from before the stride-16 level (no "coarsest" in its config) loads as coarsest 8
    state["detector"] = DetectorNet(stride=4, coarsest=8).state_dict()
    state["config"] = {k: v for k, v in state["config"].items() if k != "coarsest"} | {"stride": 4}
    torch.save(state, tmp_path / "old.pt")
    assert CNNDetector(checkpoint=str(tmp_path / "old.pt")).models.detector.coarsest == 8
    state["config"]["stride"] = 3
    torch.save(state, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="stride"):
        CNNDetector(checkpoint=str(tmp_path / "bad.pt"))


@pytest.mark.parametrize("flags, message", [
    (["--stride", "3"], "--stride must be one of"),
    (["--paste", "2"], "--paste must be a share"),
    (["--calib-precision", "1.5"], "--calib-precision must be in"),
    (["--every", "0"], "--every must be an integer >= 1"),
    (["--detector-epochs", "0"], "needs --init"),
    (["--episodes", "0", "--duel-episodes", "0"], "no frames to train on"),
])
def test_bad_training_flags_stop_before_any_frame_is_rendered(flags, message, capsys) -> None:
    with pytest.raises(SystemExit) as stop:
        main(flags)
    assert stop.value.code == 2 and message in capsys.readouterr().err


def test_every_training_flag_has_its_field_docstring_as_help(capsys) -> None:
    docs = field_docs(TrainArgs)
    assert set(docs) == {f.name for f in fields(TrainArgs)}
    assert docs["every"] == "keep every n-th control step"
    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--every EVERY keep every n-th control step (default 4)" in text
    assert "(default 'runs/perception_cnn.pt')" in text


def test_training_flags_keep_their_defaults_as_help_without_the_source(monkeypatch, capsys) -> None:
    import inspect

    def no_source(obj):
        raise OSError("could not get source code")

    monkeypatch.setattr(inspect, "getsource", no_source)
    assert field_docs(TrainArgs) == {}
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "--every EVERY (default 4)" in " ".join(capsys.readouterr().out.split())


def test_a_training_run_writes_under_runs_unless_told_to_replace_the_shipped_checkpoint() -> None:
    assert Path(TrainArgs().out) == Path("runs/perception_cnn.pt")
    assert SHIPPED_CHECKPOINT.name == "perception_cnn.pt" and SHIPPED_CHECKPOINT.parent.name == "data"


def test_training_arguments_that_would_fail_late_are_refused_first(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="--init .* does not exist"):
        TrainArgs(out=str(tmp_path / "p.pt"), init=str(tmp_path / "missing.pt"))
    with pytest.raises(ValueError, match="--embed-steps must be an integer >= 1"):
        TrainArgs(out=str(tmp_path / "p.pt"), embed_steps=0)
    # a kept detector must have the init's shape: a warm start would leave the other layers untrained
    with pytest.raises(ValueError, match="--width 16 \\(the init's 24\\)"):
        TrainArgs(out=str(tmp_path / "p.pt"), init=str(SHIPPED_CHECKPOINT), detector_epochs=0, width=16)
    TrainArgs(out=str(tmp_path / "p.pt"), init=str(SHIPPED_CHECKPOINT), detector_epochs=0)  # the same shape: fine
    (tmp_path / "garbage.pt").write_bytes(b"\x80\x02 not a checkpoint")
    with pytest.raises(ValueError, match="garbage.pt' cannot be read as a perception checkpoint"):
        TrainArgs(out=str(tmp_path / "p.pt"), init=str(tmp_path / "garbage.pt"), detector_epochs=0)


def test_a_frame_cache_is_written_whole_or_not_at_all_and_a_damaged_one_is_named(tmp_path: Path) -> None:
    from comatrack.learning.perception_data import read_frame_cache, write_frame_cache

    path = tmp_path / "frames.pkl"
    write_frame_cache(path, {"every": 4}, [])
    assert read_frame_cache(path, {"every": 4}) == [] and not list(tmp_path.glob("*.tmp"))
    path.write_bytes(path.read_bytes()[:5])  # a write cut short (before the atomic write)
    with pytest.raises(ValueError, match="frames.pkl cannot be read .*delete it"):
        read_frame_cache(path, {"every": 4})
