"""The command line: episodes generate, bench (with resume) and video, on tiny budgets."""

import fcntl
import json
import sys

import numpy as np
import pytest
import torch

from comatrack.cli import main
from comatrack.sim.bench import POLICIES, BenchConfig, PolicySpec, register_policy, run_bench
from comatrack.sim.episodes import load_episodes


@pytest.fixture(scope="module")
def episodes_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("eps") / "stt.json"
    assert main(["episodes", "generate", "--suite", "stt", "--split", "val", "--seed", "3", "--count", "2",
                 "--out", str(path), "--quiet"]) == 0
    return path


def test_generate_writes_a_valid_file_with_expert_reference_lengths(episodes_file):
    episodes = load_episodes(episodes_file)
    assert len(episodes) == 2 and all(e.reference_length > 1 for e in episodes)


def test_run_environment_records_the_cpu_dispatch_variables_set(monkeypatch):
    from comatrack.dispatch import DISPATCH_VARIABLES
    from comatrack.sim.bench import run_environment

    for name in DISPATCH_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    assert run_environment()["dispatch"] == {}
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    assert run_environment()["dispatch"] == {"ATEN_CPU_CAPABILITY": "avx2"}


def test_each_record_names_the_cpu_dispatch_variables_it_was_made_with(tmp_path, episodes_file, monkeypatch,
                                                                       capsys):
    from comatrack.dispatch import DISPATCH_VARIABLES

    for name in DISPATCH_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    base = ["bench", "--suite", "stt", "--split", "val", "--policy", "expert", "--episodes-file", str(episodes_file),
            "--episodes", "1", "--quiet"]
    assert main(base + ["--out", str(tmp_path / "plain")]) == 0
    assert "cpu_dispatch" not in json.loads((tmp_path / "plain" / "episodes.jsonl").read_text())
    monkeypatch.setenv("NPY_DISABLE_CPU_FEATURES", "X86_V4")  # read by numpy at import only: no effect here
    assert main(base + ["--out", str(tmp_path / "cut")]) == 0
    record = json.loads((tmp_path / "cut" / "episodes.jsonl").read_text())
    assert record["cpu_dispatch"] == {"NPY_DISABLE_CPU_FEATURES": "X86_V4"}
    capsys.readouterr()
    assert main(["compare", str(tmp_path / "plain"), str(tmp_path / "cut")]) == 0
    assert "paired episodes: 1 (1 with the same outcome record" in capsys.readouterr().out


def test_bench_writes_outputs_and_resumes(tmp_path, episodes_file, capsys):
    out = tmp_path / "run"
    args = ["bench", "--suite", "stt", "--split", "val", "--policy", "expert", "--episodes-file", str(episodes_file),
            "--out", str(out), "--quiet"]
    assert main(args + ["--episodes", "1"]) == 0
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 1
    assert main(args) == 0  # resumes: only the second episode runs
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(line)["episode_index"] for line in lines] == [0, 1]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 2 and {"SR", "TR", "CR", "SR_ci"} <= set(summary)
    assert summary["environment"]["versions"]["numpy"] == np.__version__  # what the figures depend on
    assert summary["environment"]["cpu_count"] >= 1
    assert "| stt | val | expert | 2 |" in (out / "summary.md").read_text()
    assert "SR " in capsys.readouterr().out
    assert main(["report", str(out)]) == 0
    assert "| stt | val | expert | 2 |" in capsys.readouterr().out


def test_bench_rejects_unknown_policy(tmp_path, capsys):
    assert main(["bench", "--suite", "stt", "--policy", "telepathy", "--out", str(tmp_path), "--quiet"]) == 2
    assert "valid policies" in capsys.readouterr().err


def test_video(tmp_path, episodes_file):
    out = tmp_path / "ep.mp4"
    assert main(["video", "--suite", "stt", "--split", "val", "--episodes-file", str(episodes_file), "--episode", "0",
                 "--max-steps", "15", "--out", str(out)]) == 0
    assert out.stat().st_size > 1000


def test_video_of_an_episode_past_the_end_says_so(tmp_path, episodes_file, capsys):
    code = main(["video", "--suite", "stt", "--split", "val", "--episodes-file", str(episodes_file), "--episode", "5",
                 "--out", str(tmp_path / "ep.mp4")])
    assert code == 2 and "--episode 5 is outside [0, 2)" in capsys.readouterr().err


def test_resume_ignores_records_of_other_episodes_or_policies(tmp_path, episodes_file):
    out = tmp_path / "run"
    base = ["bench", "--suite", "stt", "--split", "val", "--episodes-file", str(episodes_file), "--out", str(out),
            "--quiet", "--episodes", "1"]
    assert main(base + ["--policy", "expert"]) == 0
    record = json.loads((out / "episodes.jsonl").read_text())
    record["episode_hash"] = "0" * 16  # as if the episode file had changed since
    (out / "episodes.jsonl").write_text(json.dumps(record) + "\n")
    assert main(base + ["--policy", "expert"]) == 0
    fresh = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(fresh) == 1 and fresh[0]["episode_hash"] != "0" * 16
    assert main(base + ["--policy", "gt-servo"]) == 0  # another policy: its own records
    assert json.loads((out / "summary.json").read_text())["policy"] == "gt-servo"
    assert all(json.loads(l)["policy"] == "gt-servo" for l in (out / "episodes.jsonl").read_text().splitlines())
    # each set-aside file keeps its records: the second one does not overwrite the first
    set_aside = sorted(p.name for p in out.glob("episodes.jsonl.old*"))
    assert set_aside == ["episodes.jsonl.old", "episodes.jsonl.old.1"]
    assert json.loads((out / "episodes.jsonl.old").read_text())["episode_hash"] == "0" * 16
    assert json.loads((out / "episodes.jsonl.old.1").read_text())["policy"] == "expert"


def test_perception_commands_take_their_own_arguments():
    with pytest.raises(SystemExit) as exit_info:
        main(["eval-perception", "--help"])
    assert exit_info.value.code == 0


def test_resume_keeps_records_of_other_overrides_apart(tmp_path):
    from comatrack.sim.bench import BenchConfig, _done, run_label

    base = BenchConfig(suite="dt", policy="classical")
    swapped = BenchConfig(suite="dt", policy="classical", overrides=("proposer=flow",))
    assert run_label(base) != run_label(swapped)
    assert run_label(BenchConfig(suite="duel-competitive", policy="classical", opponent_policy="expert")) != \
        run_label(BenchConfig(suite="duel-competitive", policy="classical"))
    log = tmp_path / "episodes.jsonl"
    log.write_text(json.dumps({"episode_index": 0, "episode_hash": "abc", "policy": run_label(base)}) + "\n")
    assert set(_done(log, lambda index: "abc", 1, run_label(base))) == {0}
    assert _done(log, lambda index: "abc", 1, run_label(swapped)) == {}


def test_a_named_opponent_takes_its_own_set_items_and_never_the_trackers(tmp_path):
    from comatrack.sim.bench import make_env, opponent_overrides, run_label

    built: list[tuple[str, tuple[str, ...]]] = []

    def factory(env, robot, overrides):
        built.append((robot, tuple(overrides)))
        return lambda observation, info: np.zeros(3)

    register_policy("overrides-probe", PolicySpec(factory, sensors="none"))
    named = BenchConfig(suite="duel-competitive", split="val", policy="overrides-probe", overrides=("a.x=1",),
                        opponent_policy="overrides-probe", opponent_overrides=("b.y=2",))
    make_env(named).close()
    assert built == [("opponent", ("b.y=2",))]
    make_env(BenchConfig(suite="duel-competitive", split="val", policy="overrides-probe", overrides=("a.x=1",))).close()
    assert built[-1] == ("opponent", ("a.x=1",))  # playing itself, the opponent is the tracker's policy
    assert run_label(named) == "overrides-probe --set a.x=1 vs overrides-probe --set b.y=2"
    assert run_label(named) != run_label(BenchConfig(suite="duel-competitive", policy="overrides-probe",
                                                     overrides=("a.x=1",), opponent_policy="overrides-probe"))
    with pytest.raises(ValueError, match="needs a named opponent_policy"):
        opponent_overrides(BenchConfig(suite="duel-competitive", policy="learned", opponent_overrides=("b.y=2",)))


def test_bench_refuses_opponent_set_without_an_opponent_policy(tmp_path, capsys):
    code = main(["bench", "--suite", "duel-competitive", "--split", "val", "--policy", "expert", "--episodes", "1",
                 "--opponent-set", "proposer=pursuit", "--out", str(tmp_path)])
    assert code == 2 and "needs a named opponent_policy" in capsys.readouterr().err


@pytest.mark.parametrize("flags, message", [
    (["--suite", "stt", "--episodes", "0"], "episodes=0 must be at least 1"),
    (["--suite", "duel-random", "--opponent-policy", "expert"], "(duel-random: its opponent is scripted)"),
    (["--suite", "stt", "--opponent-policy", "expert"], "(stt: it has no opponent)"),
    (["--suite", "dt", "--episodes-file", None], "episodes are of stt"),
    (["--suite", "stt", "--episodes-file", None, "--policy", "oracle", "--set", "proposer.seek_sight=False"],
     "PursuitConfig.seek_sight must be true or false"),
])
def test_bench_refuses_runs_that_would_not_do_what_they_say(tmp_path, episodes_file, capsys, flags, message):
    flags = [str(episodes_file) if flag is None else flag for flag in flags]
    (tmp_path / "episodes.jsonl").write_text("{}\n")  # a run's records, which a refused run must leave alone
    code = main(["bench", "--split", "val", "--policy", "expert", "--out", str(tmp_path), "--quiet", *flags])
    assert code == 2 and message in capsys.readouterr().err
    assert (tmp_path / "episodes.jsonl").read_text() == "{}\n" and not list(tmp_path.glob("*.old*"))


@pytest.mark.parametrize("policy", ["expert", "gt-servo"])
def test_bench_refuses_set_items_for_a_policy_without_stages(tmp_path, episodes_file, capsys, policy):
    code = main(["bench", "--suite", "stt", "--episodes-file", str(episodes_file), "--policy", policy,
                 "--set", "memory=none", "--out", str(tmp_path), "--quiet"])
    assert code == 2 and f"policy {policy!r} has no stages" in capsys.readouterr().err


def test_the_summary_names_the_split_of_an_episodes_file(tmp_path, episodes_file):
    summary = run_bench(BenchConfig(suite="stt", policy="expert", episodes=1, episodes_file=str(episodes_file),
                                    out=str(tmp_path)), progress=False)
    assert summary["split"] == "val" and summary["episodes_file"] == str(episodes_file)


def test_a_pipeline_preset_without_its_plugin_names_the_plugin(monkeypatch):
    from comatrack.sim import bench

    # as in a session that has not imported comatrack.pipelines
    monkeypatch.setattr(bench, "RESOLVERS", [])
    stageless = {k: v for k, v in POLICIES.items() if k in ("expert", "expert-view", "gt-servo")}
    monkeypatch.setattr(bench, "POLICIES", stageless)
    with pytest.raises(KeyError, match="plugins=\\('comatrack.pipelines',\\)"):
        bench.policy_spec("classical")


def test_evaluate_refuses_an_oracle_policy_on_an_env_without_segmentation(episodes_file):
    from comatrack.policy import TrackingPolicy
    from comatrack.sim import TrackEnv
    from comatrack.sim.bench import evaluate

    env = TrackEnv(suite="stt", split="val", episodes=episodes_file, max_steps=2)
    try:
        with pytest.raises(ValueError, match="observe_segmentation=True"):
            evaluate(env, TrackingPolicy("oracle"), 1)
    finally:
        env.close()


def test_the_summary_names_the_opponent_that_played():
    from comatrack.sim.bench import opponent_label

    assert opponent_label(BenchConfig(suite="duel-competitive", policy="learned")) == "learned"
    assert opponent_label(BenchConfig(suite="duel-competitive", policy="learned", opponent_policy="oracle")) == "oracle"
    assert opponent_label(BenchConfig(suite="duel-random", policy="learned")) == "random"
    assert opponent_label(BenchConfig(suite="duel-static", policy="learned")) == "static"
    assert opponent_label(BenchConfig(suite="dt", policy="learned")) is None


def test_resume_fingerprints_only_the_episodes_it_has_records_of(tmp_path):
    """A fresh run of generated (val/train) episodes must not generate every episode in the main process
    just to compare hashes: only indices with a record of this run's policy are fingerprinted."""
    from comatrack.sim.bench import _done

    log = tmp_path / "episodes.jsonl"
    asked: list[int] = []

    def fingerprint(index: int) -> str:
        asked.append(index)
        return f"h{index}"

    assert _done(log, fingerprint, 100, "p") == {} and asked == []  # no records: nothing generated
    records = [{"episode_index": 3, "episode_hash": "h3", "policy": "p"},
               {"episode_index": 5, "episode_hash": "stale", "policy": "p"},
               {"episode_index": 7, "episode_hash": "h7", "policy": "other"},
               {"episode_index": 200, "episode_hash": "h200", "policy": "p"}]
    log.write_text("".join(json.dumps(r) + "\n" for r in records))
    assert set(_done(log, fingerprint, 100, "p")) == {3}
    assert sorted(asked) == [3, 5]


def test_a_one_worker_bench_runs_torch_on_one_thread_as_each_spawned_worker_does(tmp_path, episodes_file):
    """torch's rounding depends on its thread count, so ``--workers 1`` pins it to the workers' one thread
    for the run (and gives the caller's count back); otherwise it would record other episodes."""
    seen: list[int] = []

    def probe(obs, info):
        seen.append(torch.get_num_threads())
        return np.zeros(3, np.float32)

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    register_policy("thread-probe", PolicySpec(lambda env, robot, overrides: probe, sensors="none"))
    try:
        run_bench(BenchConfig(suite="stt", split="val", policy="thread-probe", episodes=1, workers=1,
                              episodes_file=str(episodes_file), out=str(tmp_path / "run")), progress=False)
        assert seen and set(seen) == {1}
        assert torch.get_num_threads() == 2
    finally:
        POLICIES.pop("thread-probe")
        torch.set_num_threads(before)


def test_a_second_bench_into_the_same_out_folder_is_refused_while_the_first_runs(tmp_path, episodes_file, capsys):
    out = tmp_path / "run"
    out.mkdir()
    args = ["bench", "--suite", "stt", "--split", "val", "--policy", "expert", "--episodes-file", str(episodes_file),
            "--out", str(out), "--quiet", "--episodes", "1"]
    with open(out / ".lock", "w") as held:  # as a running bench holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert main(args) == 2
        assert "being written by another bench run" in capsys.readouterr().err
        assert not (out / "episodes.jsonl").exists()
    assert main(args) == 0  # released: the run goes ahead
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 1


PROBE_PLUGIN = '''
import os
from pathlib import Path

import numpy as np
import torch

from comatrack.sim.bench import PolicySpec, register_policy


def _factory(env, robot, overrides):
    def probe(obs, info):
        Path(os.environ["THREAD_PROBE_DIR"], str(os.getpid())).write_text(str(torch.get_num_threads()))
        return np.zeros(3, np.float32)
    return probe


register_policy("thread-probe", PolicySpec(_factory, sensors="none"))
'''


def test_spawned_bench_workers_run_torch_on_one_thread_whatever_omp_num_threads_says(tmp_path, episodes_file,
                                                                                  monkeypatch):
    (tmp_path / "thread_probe_plugin.py").write_text(PROBE_PLUGIN)
    (tmp_path / "probes").mkdir()
    monkeypatch.syspath_prepend(str(tmp_path))  # spawned workers inherit sys.path
    monkeypatch.setenv("THREAD_PROBE_DIR", str(tmp_path / "probes"))
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    try:
        run_bench(BenchConfig(suite="stt", split="val", policy="thread-probe", workers=2, out=str(tmp_path / "run"),
                              episodes_file=str(episodes_file), plugins=("thread_probe_plugin",)), progress=False)
    finally:
        POLICIES.pop("thread-probe", None)
        sys.modules.pop("thread_probe_plugin", None)
    counts = [int(f.read_text()) for f in (tmp_path / "probes").iterdir()]
    assert counts and set(counts) == {1}
    capability = torch.backends.cpu.get_cpu_capability()  # each worker's record names its kernel set
    records = [json.loads(line) for line in (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()]
    assert [r["torch_cpu_capability"] for r in records] == [capability] * len(records)
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["environment"]["torch_cpu_capability"] \
        == capability


BROKEN_PLUGIN = '''
from comatrack.sim.bench import PolicySpec, register_policy


def _factory(env, role, overrides):
    raise ValueError("this policy cannot be built")


register_policy("broken", PolicySpec(_factory, sensors="none"))
'''


def test_a_policy_that_cannot_be_built_stops_a_bench_with_workers_with_its_error(tmp_path, episodes_file,
                                                                                 monkeypatch):
    import signal

    (tmp_path / "broken_plugin.py").write_text(BROKEN_PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))  # spawned workers inherit sys.path

    def hung(*_):
        raise TimeoutError("the bench did not stop")

    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(120)  # the workers' failing initializer used to be retried for ever
    try:
        with pytest.raises(ValueError, match="cannot be built"):
            run_bench(BenchConfig(suite="stt", split="val", policy="broken", workers=2, out=str(tmp_path / "run"),
                                  episodes_file=str(episodes_file), plugins=("broken_plugin",)), progress=False)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
        POLICIES.pop("broken", None)
        sys.modules.pop("broken_plugin", None)


def _record(index: int, success: bool, episode_hash: str = "h", following: int = 50, policy: str = "p") -> dict:
    return {"episode_index": index, "episode_hash": f"{episode_hash}{index}", "success": success,
            "collision": False, "lost": not success, "steps": 100, "following_steps": following,
            "end_reason": "target_stopped" if success else "lost", "robot_contact": False,
            "scene_contact_steps": 0, "reference_length": 100, "wall_time_s": len(policy) + index, "policy": policy}


def test_compare_pairs_episodes_by_content_and_tests_the_discordant_ones(tmp_path, capsys):
    from comatrack.sim.compare import compare_runs

    base = [_record(i, i < 6) for i in range(10)]
    new = [_record(i, i < 6, policy="other") for i in range(10)]
    for i in (0, 1, 2, 3):  # four lost, one gained, one changed without changing success
        new[i] = _record(i, False)
    new[8] = _record(8, True)
    new[9] = _record(9, False, following=70)
    new.append(_record(10, True))  # not in the base run
    new[5] = _record(5, True, episode_hash="other")  # other episode content at index 5: not paired
    result = compare_runs(base, new)
    assert result.episodes == 9 and result.unpaired == 3
    assert result.lost == (0, 1, 2, 3) and result.gained == (8,)
    assert result.unchanged == 3  # 4, 6, 7: their policy labels and wall times differ, which are not outcomes
    assert result.p_value == pytest.approx(0.375)  # two-sided binomial: P(X <= 1 or X >= 4 | 5, 1/2) = 12/32
    assert result.base["SR"] == pytest.approx(500 / 9) and result.new["SR"] == pytest.approx(200 / 9)
    identical = compare_runs(base, base)
    assert identical.gained == identical.lost == () and identical.p_value == 1.0 and identical.unchanged == 10
    with pytest.raises(ValueError, match="share no episode"):
        compare_runs(base, [_record(0, True, episode_hash="x")])
    for name, records in (("a", base), ("b", new)):
        (tmp_path / name).mkdir()
        lines = [json.dumps(r) for r in records] + ['{"episode_index": 3, "succ']  # a line cut short
        (tmp_path / name / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert ": 4 (0, 1, 2, 3)" in out and ": 1 (8)" in out and "p = 0.375" in out  # the cut line skipped
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_evaluate_pools_the_episodes_of_several_envs(episodes_file):
    from comatrack.sim import TrackEnv
    from comatrack.sim.bench import evaluate

    envs = [TrackEnv(suite="stt", split="val", episodes=episodes_file, sensors="none", max_steps=8) for _ in range(2)]
    try:
        policy = lambda obs, info: np.zeros(3)  # noqa: E731  (stands still: a bench Policy of obs, info)
        one = evaluate(envs[0], policy, 2)
        both = evaluate(envs, policy, 2)
    finally:
        for env in envs:
            env.close()
    assert one["episodes"] == 2 and both["episodes"] == 4
    assert both["SR"] == one["SR"] and both["TR"] == pytest.approx(one["TR"])  # the same episodes twice


PLUGIN = '''
import numpy as np
from comatrack.registry import register


@register("proposer", "plugin-hold-still")
class HoldStill:
    def propose(self, inputs):
        return np.zeros((5, 3))
'''


def test_a_plugin_module_registers_a_stage_the_bench_then_runs(tmp_path, episodes_file, monkeypatch):
    (tmp_path / "my_stages.py").write_text(PLUGIN)
    monkeypatch.chdir(tmp_path)  # found in the current directory, as `python -m` would find it
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "my_stages", raising=False)
    out = tmp_path / "run"
    assert main(["bench", "--suite", "stt", "--split", "val", "--episodes-file", str(episodes_file), "--episodes", "1",
                 "--policy", "oracle", "--set", "proposer=plugin-hold-still", "--plugin", "my_stages",
                 "--out", str(out), "--quiet"]) == 0
    record = json.loads((out / "episodes.jsonl").read_text().splitlines()[0])
    # a robot that never moves loses the walking target: the plugin's proposer drove it
    assert record["policy"] == "oracle --set proposer=plugin-hold-still" and record["end_reason"] == "lost"


def test_a_missing_plugin_module_is_named(tmp_path, capsys):
    code = main(["bench", "--suite", "stt", "--plugin", "no_such_plugin_module", "--out", str(tmp_path), "--quiet"])
    assert code == 2
    assert "plugin module 'no_such_plugin_module' not found" in capsys.readouterr().err
