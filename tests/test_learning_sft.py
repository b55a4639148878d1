"""Expert data collection, SFT of the flow proposer (resume, bad checkpoints) and the shipped default."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from comatrack.cli import main as cli_main
from comatrack.contract import N_WAYPOINTS
from comatrack.learning.collect import CollectArgs, collect, label_experts, load_dataset
from comatrack.learning.sft import SFTArgs, load_state, log_path, state_path, train
from comatrack.planning.condition import ConditionConfig, condition_dim
from comatrack.planning.flow_model import FlowModelConfig, FlowWaypointModel, load_checkpoint, save_checkpoint
from comatrack.planning.flow_proposer import FlowProposer, FlowProposerConfig
from comatrack.policy import TrackingPolicy, preset

D = condition_dim(ConditionConfig())


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("flow-data")
    manifest = collect(CollectArgs(out=str(out), suite="stt", split="train", episodes=1, max_steps=12,
                                   shard_size=5, quiet=True))
    return out, manifest


def test_collect_writes_shards_and_manifest_without_pickle(dataset):
    out, manifest = dataset
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk == json.loads(json.dumps(manifest))
    assert on_disk["suites"] == ["stt"] and on_disk["split"] == "train" and on_disk["seed"] == 0
    assert on_disk["condition"] == {"window": 8, "lidar_bins": 36, "max_steps_since_seen": 30}
    assert on_disk["steps"] == 12 and on_disk["samples"] + on_disk["skipped"] == 12
    assert on_disk["samples"] >= 8, "the target stands in front of the robot: most steps have a belief"
    assert [s["name"] for s in on_disk["shards"]][:2] == ["shard_00000.npz", "shard_00001.npz"]
    assert all(s["samples"] <= 5 for s in on_disk["shards"])
    for shard in on_disk["shards"]:
        with np.load(out / shard["name"], allow_pickle=False) as data:
            assert data["conditions"].dtype == np.float32 and data["conditions"].shape == (shard["samples"], D)
            assert data["waypoints"].shape == (shard["samples"], N_WAYPOINTS, 3)
            assert not data["policy_drove"].any()
    conditions, waypoints, _ = load_dataset(out)
    assert conditions.shape == (on_disk["samples"], D) and np.all(np.isfinite(conditions))
    # the expert follows a target ahead: its label moves the robot forward
    assert np.median(waypoints[:, -1, 0]) > 0.0


def test_collect_is_deterministic_and_dagger_drives(dataset, tmp_path):
    out, _ = dataset
    again = collect(CollectArgs(out=str(tmp_path / "again"), suite="stt", split="train", episodes=1, max_steps=12,
                                shard_size=5, quiet=True))
    a, _, _ = load_dataset(out)
    b, _, _ = load_dataset(tmp_path / "again")
    assert again["samples"] == len(a) and np.array_equal(a, b)
    dagger = collect(CollectArgs(out=str(tmp_path / "dagger"), suite="stt", split="train", episodes=1, max_steps=6,
                                 dagger_policy="classical", beta=1.0, quiet=True))
    assert dagger["policy_steps"] == 6 and dagger["dagger_policy"] == "classical"
    assert dagger["perception"] == "classical"  # the conditions came through the DAgger policy's own stages
    with np.load(tmp_path / "dagger" / "shard_00000.npz", allow_pickle=False) as data:
        assert data["policy_drove"].all()


def test_collect_labels_with_the_expert_at_the_asked_distance(dataset, tmp_path):
    out, manifest = dataset
    assert manifest["expert"]["follow_distance"] == 2.25 and not manifest["expert"]["view_goals"]
    close = collect(CollectArgs(out=str(tmp_path / "close"), suite="stt", split="train", episodes=1, max_steps=12,
                                expert_follow_distance=1.4, quiet=True))
    assert close["expert"]["follow_distance"] == 1.4
    far_conditions, far, _ = load_dataset(out)
    near_conditions, near, _ = load_dataset(tmp_path / "close")
    assert np.array_equal(far_conditions[0], near_conditions[0])  # the same first step ...
    assert near[0, -1, 0] > far[0, -1, 0] + 0.1  # ... labelled with a goal nearer the target ahead
    with pytest.raises(ValueError, match="follow_distance"):
        collect(CollectArgs(out=str(tmp_path / "bad"), suite="stt", episodes=1, max_steps=2,
                            expert_follow_distance=0.5, quiet=True))


def test_collect_leaves_out_steps_whose_belief_is_off_the_target(dataset, tmp_path):
    out, manifest = dataset
    assert manifest["off_target"] == 0  # off by default
    loose = collect(CollectArgs(out=str(tmp_path / "loose"), suite="stt", split="train", episodes=1, max_steps=12,
                                max_belief_error=5.0, quiet=True))
    assert loose["samples"] == manifest["samples"] and loose["off_target"] == 0
    assert np.array_equal(load_dataset(tmp_path / "loose")[0], load_dataset(out)[0])
    # no floor point is within a micrometre of the truth: every step with a belief is left out
    strict = collect(CollectArgs(out=str(tmp_path / "strict"), suite="stt", split="train", episodes=1, max_steps=12,
                                 max_belief_error=1e-6, quiet=True))
    assert strict["samples"] == 0 and strict["off_target"] == manifest["samples"]
    with pytest.raises(ValueError, match="max_belief_error"):
        collect(CollectArgs(out=str(tmp_path / "bad"), suite="stt", episodes=1, max_steps=2, max_belief_error=-1.0,
                            quiet=True))


def test_label_experts_groups_the_suites_of_each_labelling_expert():
    near, far = {"follow_distance": 1.6}, {"follow_distance": 2.25}
    manifests = [{"suites": ["stt"]}, {"expert": near, "suites": ["dt"]}, {"expert": far, "suites": ["duel-static"]},
                 {"expert": near, "suites": ["at", "dt"]}]
    assert label_experts(manifests) == [{"expert": None, "suites": ["stt"]},  # collected before manifests said
                                        {"expert": near, "suites": ["dt", "at"]},
                                        {"expert": far, "suites": ["duel-static"]}]


def test_load_dataset_rejects_a_shard_that_disagrees_with_the_manifest(dataset, tmp_path):
    out, manifest = dataset
    bad = tmp_path / "bad"
    bad.mkdir()
    for shard in manifest["shards"]:
        (bad / shard["name"]).write_bytes((out / shard["name"]).read_bytes())
    broken = dict(manifest, shards=[dict(manifest["shards"][0], samples=99)] + manifest["shards"][1:])
    (bad / "manifest.json").write_text(json.dumps(broken))
    with pytest.raises(ValueError, match="manifest says 99"):
        load_dataset(bad)


def test_a_collection_cut_short_in_an_old_folder_leaves_nothing_that_loads(dataset, tmp_path, monkeypatch):
    import comatrack.learning.collect as collect_module

    out, manifest = dataset
    folder = tmp_path / "reused"
    folder.mkdir()
    for path in out.iterdir():
        (folder / path.name).write_bytes(path.read_bytes())
    (folder / "shard_00009.npz").write_bytes((out / "shard_00000.npz").read_bytes())  # an older, longer run's
    calls = []
    real = collect_module.encode_condition

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt  # after a shard of the new run is on disk
        return real(*args, **kwargs)

    monkeypatch.setattr(collect_module, "encode_condition", interrupted)
    with pytest.raises(KeyboardInterrupt):
        collect(CollectArgs(out=str(folder), suite="stt", split="train", episodes=1, max_steps=12, shard_size=2,
                            seed=5, quiet=True))
    assert (folder / "shard_00000.npz").exists() and not (folder / "shard_00009.npz").exists()
    with pytest.raises(FileNotFoundError, match="manifest.json does not exist"):
        load_dataset(folder)  # not the old manifest over the new run's shards


def test_bad_collect_arguments_and_damaged_folders_are_named(dataset, tmp_path):
    out, manifest = dataset
    with pytest.raises(ValueError, match="names no suite"):
        collect(CollectArgs(out=str(tmp_path / "none"), suite=" , ", episodes=1, quiet=True))
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="is a file"):
        collect(CollectArgs(out=str(tmp_path / "file"), suite="stt", episodes=1, quiet=True))
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "manifest.json").write_text(json.dumps(manifest))
    for shard in manifest["shards"]:
        (damaged / shard["name"]).write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(ValueError, match="cannot be read as a shard"):
        load_dataset(damaged)
    (damaged / "manifest.json").write_text(json.dumps({k: v for k, v in manifest.items() if k != "condition_dim"}))
    with pytest.raises(ValueError, match="lacks condition_dim"):
        load_dataset(damaged)
    for shards in (3, [{}], [{"name": "shard_00000.npz"}]):
        (damaged / "manifest.json").write_text(json.dumps(dict(manifest, shards=shards)))
        with pytest.raises(ValueError, match="shards must be a list of"):
            load_dataset(damaged)
    # a bad argument stops a collection before it touches an earlier one in the folder
    kept = tmp_path / "kept"
    kept.mkdir()
    for path in out.iterdir():
        (kept / path.name).write_bytes(path.read_bytes())
    with pytest.raises(KeyError, match="clasical"):
        collect(CollectArgs(out=str(kept), suite="stt", episodes=1, perception="clasical", quiet=True))
    assert load_dataset(kept)[2] == manifest


def test_the_log_sits_beside_the_checkpoint_and_never_beside_another_runs():
    assert log_path("runs/flow.pt") == Path("runs/flow.csv")
    assert log_path("runs/sft.lr1e-3") != log_path("runs/sft.lr3e-4")
    assert log_path("runs/sft.lr1e-3") == Path("runs/sft.lr1e-3.csv")


def _args(data, out, **kw):
    return SFTArgs(data=[str(data)], out=str(out), epochs=3, batch=4, hidden=16, depth=2, threads=1, quiet=True,
                   **kw)


def test_resumed_training_ends_with_the_same_weights(dataset, tmp_path):
    data, _ = dataset
    whole = train(_args(data, tmp_path / "whole" / "flow.pt"))
    first = train(_args(data, tmp_path / "split" / "flow.pt", stop_after=1))
    assert first["epoch"] == 1 and load_state(state_path(tmp_path / "split" / "flow.pt"))["epoch"] == 1
    resumed = train(_args(data, tmp_path / "split" / "flow.pt", resume=True))
    assert resumed["epoch"] == 3 and resumed["losses"] == whole["losses"]
    a, _ = load_checkpoint(tmp_path / "whole" / "flow.pt")
    b, condition = load_checkpoint(tmp_path / "split" / "flow.pt")
    assert condition == ConditionConfig()
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key
    extra = torch.load(tmp_path / "split" / "flow.pt", weights_only=True)["extra"]
    assert extra["experts"] == [{"expert": dataset[1]["expert"], "suites": ["stt"]}]  # who labelled the data
    rows = log_path(tmp_path / "split" / "flow.pt").read_text().splitlines()
    assert rows[0] == "epoch,steps,loss,lr,seconds" and [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"]
    # a fresh run (no --resume) with another seed starts over and differs
    other = train(_args(data, tmp_path / "other" / "flow.pt", seed=1))
    assert other["losses"] != whole["losses"]


def test_corrupt_or_mismatched_checkpoints_give_clear_errors(dataset, tmp_path):
    data, _ = dataset
    out = tmp_path / "flow.pt"
    train(_args(data, out, stop_after=1))
    with pytest.raises(ValueError, match=r"lr \(checkpoint 0.001, now 0.01\)"):
        train(_args(data, out, resume=True, lr=0.01))
    with pytest.raises(ValueError, match="is not a comatrack.flow_waypoints/1 checkpoint"):
        FlowProposer(FlowProposerConfig(checkpoint=str(state_path(out))))  # the resume state is no proposer
    raw = state_path(out).read_bytes()
    state_path(out).write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        train(_args(data, out, resume=True))
    wrong = FlowWaypointModel(FlowModelConfig(cond_dim=D - 36 + 12, hidden=8, depth=1))
    save_checkpoint(wrong, tmp_path / "wrong.pt")  # no condition layout stored: the default one is assumed
    with pytest.raises(ValueError, match="condition layout gives 124 features, model expects 100"):
        FlowProposer(FlowProposerConfig(checkpoint=str(tmp_path / "wrong.pt")))
    assert cli_main(["train", "sft", "--data", str(data), "--out", str(out), "--resume", "--quiet"]) == 2
    (tmp_path / "garbage.pt").write_bytes(b"\x80\x02 not a checkpoint")
    with pytest.raises(ValueError, match="garbage.pt is not a comatrack.flow_waypoints/1 checkpoint"):
        load_checkpoint(tmp_path / "garbage.pt")
    with pytest.raises(ValueError, match="is a folder"):
        train(_args(data, tmp_path))


def test_learned_preset_runs_with_the_shipped_checkpoint(stt_episode):
    from comatrack.sim.env import TrackEnv

    assert TrackingPolicy("learned").proposer.config.seek_sight
    # the imitation check is on the flow's own plans (seek_sight hands hidden-target steps to pursuit)
    policy = TrackingPolicy(preset("learned").with_overrides(["proposer.seek_sight=false"]))
    assert Path(policy.proposer.config.checkpoint).name == "flow_default.pt"
    assert Path(policy.proposer.config.checkpoint).stat().st_size < 3_000_000
    from comatrack.sim.expert import ExpertConfig

    env = TrackEnv(suite="stt", split="val", episodes=[stt_episode], max_steps=12)
    obs, info = env.reset(seed=0)
    experts = torch.load(policy.proposer.config.checkpoint, weights_only=True)["extra"]["experts"]
    labeller = next(e["expert"] for e in experts if "stt" in e["suites"])
    expert = env.expert(config=ExpertConfig(**labeller))  # the expert that labelled its STT data
    policy.reset()
    errors = []
    for _ in range(12):
        label = expert.act().waypoints
        action = policy(obs, info)
        assert action.shape == (3,) and np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1)
        debug = policy.last_debug
        assert debug.safe_stop is None, debug.safe_stop
        assert debug.proposed.shape == (N_WAYPOINTS, 3)
        errors.append(float(np.linalg.norm(debug.proposed[-1, :2] - label[-1, :2])))
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    env.close()
    assert policy.proposer.last_error is None
    # the SFT proposer imitates the expert: its last waypoint lands near the expert's label
    assert np.median(errors) < 0.25, errors
