"""``benchmarks/memory.py``: the episode-by-episode comparison of two memory configurations, and recordings
driven by a policy."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

spec = importlib.util.spec_from_file_location("memory_benchmark", Path(__file__).parents[1] / "benchmarks" / "memory.py")
memory_benchmark = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = memory_benchmark
spec.loader.exec_module(memory_benchmark)


def test_paired_comparison_counts_the_episodes_that_moved() -> None:
    base = [0.9, 0.5, 0.8, 1.0, 0.7]
    new = [0.9, 0.9, 0.6, 1.0, 0.705]  # one up by 40 points, one down by 20, three within a point
    line = memory_benchmark.paired_comparison(base, new, "x=1")
    assert line.startswith("kalman with x=1: +4.1 points")
    assert "1 episodes up, 1 down, 3 within a point" in line and "p = 1.00" in line


def test_the_bootstrap_interval_holds_the_mean_and_narrows_with_more_episodes() -> None:
    rng = np.random.default_rng(0)
    few, many = rng.uniform(0, 1, 10), rng.uniform(0, 1, 1000)
    (a, b), (c, d) = memory_benchmark.bootstrap_interval(few), memory_benchmark.bootstrap_interval(many)
    assert a < few.mean() < b and c < many.mean() < d and d - c < b - a


def test_overrides_are_read_as_json_and_bad_items_stop_the_run() -> None:
    assert memory_benchmark.parse_overrides("rescue_distance=0,cascade=false,selection=auto") == \
        {"rescue_distance": 0, "cascade": False, "selection": "auto"}
    assert memory_benchmark.parse_overrides("gates=[1, 2.5],extra={\"a\": [3,4]},hold=8") == \
        {"gates": [1, 2.5], "extra": {"a": [3, 4]}, "hold": 8}
    with pytest.raises(SystemExit, match="key=value"):
        memory_benchmark.parse_overrides("rescue_distance")
    with pytest.raises(SystemExit, match="unclosed"):
        memory_benchmark.parse_overrides("gates=[1,2")
    with pytest.raises(SystemExit, match="unmatched"):
        memory_benchmark.parse_overrides("gates=1],hold=2")
    assert memory_benchmark.parse_overrides("", "--detector-set") == {}
    with pytest.raises(SystemExit, match="--detector-set wants key=value"):  # the error names the flag given
        memory_benchmark.parse_overrides("lidar", "--detector-set")


@pytest.mark.slow
def test_a_policy_driven_recording_replays_to_the_policys_own_beliefs() -> None:
    """``--drive``: kalman replayed on what the policy's stages gave its memory is what it did in closed loop."""
    from comatrack.memory.evaluation import run_memory
    from comatrack.policy import load_policy, preset
    from comatrack.registry import build
    from comatrack.sim.env import TrackEnv

    episode, = memory_benchmark.record_sim("at", "val", "unused", 1, max_steps=25, drive="oracle")
    env = TrackEnv(suite="at", split="val", observe_segmentation=True, episode_count=1, max_steps=25)
    policy = load_policy("oracle")
    obs, info = env.reset(options={"episode_index": 0})
    policy.reset()
    closed_loop = []
    while True:
        obs, _, terminated, truncated, info = env.step(policy(obs, info))
        closed_loop.append(policy.last_debug.memory.target)
        if terminated or truncated:
            break
    replayed = run_memory(build("memory", "kalman", **dict(preset("oracle").memory.params)), episode)
    assert len(replayed) == len(closed_loop) == len(episode) == 25
    for live, again in zip(closed_loop, replayed):
        assert (live is None) == (again.target is None)
        if live is not None:
            assert np.allclose(live.position, again.target.position) and live.track_id == again.target.track_id
