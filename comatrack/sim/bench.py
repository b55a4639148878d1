"""``comatrack bench``: run a policy over a suite's episodes and write EVT-Bench metrics.

Output directory: ``episodes.jsonl`` (one record per episode, appended as each ends, so a rerun resumes
and skips what is done), ``summary.json`` and ``summary.md``. Policies are looked up by name in
:data:`POLICIES`; packages outside sim add theirs with :func:`register_policy` (sim imports no stage).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import multiprocessing
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from comatrack.dispatch import cpu_dispatch
from comatrack.registry import PluginNotFoundError
from comatrack.sim.baselines import GTServo
from comatrack.sim.env import TrackEnv
from comatrack.sim.episodes import load_episodes
from comatrack.sim.expert import Expert, ExpertConfig
from comatrack.sim.metrics import outcome_from_dict, summarize
from comatrack.sim.tracking import OPPONENT

Policy = Callable[[Any, Any], np.ndarray]


@dataclass(frozen=True)
class PolicySpec:
    """How to build a policy for an env: ``factory(env, robot, overrides) -> policy`` (``overrides``: the
    bench's ``--set`` items) and the sensors it needs."""

    factory: Callable[[TrackEnv, str, tuple[str, ...]], Policy]
    sensors: str = "all"
    observe_segmentation: bool = False


def _without_stages(name: str, overrides: tuple[str, ...]) -> None:
    """Refuse ``--set`` items for a policy that has no stages to set (they would be ignored)."""
    if overrides:
        raise ValueError(f"policy {name!r} has no stages, so the items {' '.join(overrides)} (--set, or "
                         "--opponent-set for a named opponent) cannot apply; they take a pipeline policy (a "
                         "preset such as learned, or a config file)")


def _expert(name: str, view_goals: bool) -> PolicySpec:
    """The privileged expert (1.25 m behind the target as a competing opponent, else 2.25 m)."""
    def build(env: TrackEnv, robot: str, overrides: tuple[str, ...]) -> Policy:
        _without_stages(name, overrides)
        return Expert(env.sim, robot, ExpertConfig(follow_distance=2.25 if robot != OPPONENT else 1.25,
                                                   view_goals=view_goals))
    return PolicySpec(build, sensors="none")


def _gt_servo(env: TrackEnv, robot: str, overrides: tuple[str, ...]) -> Policy:
    _without_stages("gt-servo", overrides)
    return GTServo()


POLICIES: dict[str, PolicySpec] = {
    "expert": _expert("expert", view_goals=False),
    "expert-view": _expert("expert-view", view_goals=True),
    "gt-servo": PolicySpec(_gt_servo, sensors="front"),
}
RESOLVERS: list[Callable[[str], "PolicySpec | None"]] = []
"""Callables that map a policy name (e.g. a config file path) to a spec, tried after ``POLICIES``."""


def register_policy(name: str, spec: PolicySpec) -> None:
    """Make ``name`` available to ``comatrack bench --policy``."""
    POLICIES[name] = spec


def policy_spec(name: str) -> PolicySpec:
    if name in POLICIES:
        return POLICIES[name]
    for resolve in RESOLVERS:
        spec = resolve(name)
        if spec is not None:
            return spec
    hint = "" if RESOLVERS else (" (the pipeline presets and policy config files need "
                                 "plugins=('comatrack.pipelines',), which the comatrack command passes)")
    raise KeyError(f"unknown policy {name!r}; valid policies: {', '.join(sorted(POLICIES))} "
                   f"or a policy config file{hint}")


@dataclass(frozen=True)
class BenchConfig:
    """What to run: suite, split, policy names, episode count (None: all), workers and output folder."""

    suite: str
    split: str = "test"
    policy: str = "expert"
    opponent_policy: str | None = None
    episodes: int | None = None
    workers: int = 1
    out: str = "runs/bench"
    episodes_file: str | None = None
    seed: int = 0
    overrides: tuple[str, ...] = ()
    """``slot=name`` / ``slot.param=value`` items handed to the tracker's pipeline policy (``--set``), and to
    the duel-competitive opponent's when it plays itself (no ``opponent_policy``)."""
    opponent_overrides: tuple[str, ...] = ()
    """The same items for a named ``opponent_policy`` (``--opponent-set``): the tracker's ``overrides`` never
    reach a named opponent, so an ablation is measured against the opponent as named."""
    plugins: tuple[str, ...] = ()
    """Modules imported in every worker before policies are looked up (they register policies)."""


_WORKER: dict[str, Any] = {}


def opponent_overrides(config: BenchConfig) -> tuple[str, ...]:
    """The ``--set`` items the duel-competitive opponent is built with: the tracker's when it plays itself,
    else its own (``opponent_overrides``)."""
    if config.opponent_policy is None:
        if config.opponent_overrides:
            raise ValueError("opponent_overrides (--opponent-set) needs a named opponent_policy (--opponent-policy); "
                             "without one the opponent plays the tracker's policy with its --set items")
        return config.overrides
    return config.opponent_overrides


def make_env(config: BenchConfig) -> TrackEnv:
    """The env a benchmark of ``config`` runs in, with the sensors its policies need."""
    spec = policy_spec(config.policy)
    opponent_name = config.opponent_policy or config.policy
    opponent_spec = policy_spec(opponent_name)
    needs = {spec.sensors, opponent_spec.sensors if config.suite == "duel-competitive" else "none"}
    sensors = next(mode for mode in ("all", "front", "lidar", "none") if mode in needs)
    env = TrackEnv(suite=config.suite, split=config.split, episodes=config.episodes_file, sensors=sensors,
                   observe_segmentation=spec.observe_segmentation or (
                       config.suite == "duel-competitive" and opponent_spec.observe_segmentation))
    if config.suite == "duel-competitive":
        env.opponent_policy_arg = opponent_spec.factory(env, OPPONENT, opponent_overrides(config))
    return env


def opponent_label(config: BenchConfig) -> str | None:
    """Who played the opponent: the named or the tracker's policy in duel-competitive, ``"static"`` or
    ``"random"`` (scripted) in the other duels, ``None`` without one."""
    if config.suite == "duel-competitive":
        return config.opponent_policy or config.policy
    return config.suite.removeprefix("duel-") if config.suite.startswith("duel-") else None


def load_plugins(config: BenchConfig) -> None:
    """Import ``config.plugins`` (modules that register policies or stages); a missing one raises
    :class:`PluginNotFoundError` naming it."""
    import importlib

    for module in config.plugins:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as error:
            if error.name is None or not (module == error.name or module.startswith(error.name + ".")):
                raise  # the plugin itself imports something that is missing: that error says what
            raise PluginNotFoundError(f"plugin module {module!r} not found (give an importable module name: a "
                                      f"file {module.replace('.', '/')}.py in the current directory or on "
                                      "PYTHONPATH)", name=module) from None


def run_label(config: BenchConfig) -> str:
    """What a record was made by: the policy, its ``--set`` overrides and a named opponent with its own
    (``learned --set a=1 vs learned --set b=2``).

    A resumed run reuses only records with the same label, so changing a stage never mixes results. (Before
    ``--opponent-set`` a named opponent also took the tracker's items; its records, labelled ``...
    --opponent-policy NAME``, are not reused.)"""
    def with_sets(policy: str, items: tuple[str, ...]) -> str:
        return policy + "".join(f" --set {item}" for item in items)

    label = with_sets(config.policy, config.overrides)
    if config.opponent_policy is not None and config.suite == "duel-competitive":
        label += " vs " + with_sets(config.opponent_policy, config.opponent_overrides)
    return label


def _check_buildable(config: BenchConfig) -> None:
    """Build the run's env (with its duel-competitive opponent) and policy once and drop them, so that a bad
    ``--set`` item stops a run with workers before any record is set aside or any worker starts."""
    env = make_env(config)
    try:
        policy_spec(config.policy).factory(env, "tracker", config.overrides)
    finally:
        env.close()


def _init_worker(config: BenchConfig) -> None:
    load_plugins(config)
    env = make_env(config)
    _WORKER["env"] = env
    _WORKER["policy"] = policy_spec(config.policy).factory(env, "tracker", config.overrides)
    _WORKER["policy_name"] = run_label(config)
    _WORKER["torch_cpu_capability"] = _torch_cpu_capability()  # the policy has loaded its stages by now
    _WORKER["cpu_dispatch"] = cpu_dispatch()


def _loaded_torch() -> Any:
    """The torch module if a stage has imported it, else ``None``: sim needs no torch of its own."""
    return sys.modules.get("torch")


def _torch_cpu_capability() -> str | None:
    """The kernel set a learned stage's rounding depends on, where torch is loaded."""
    torch = _loaded_torch()
    return None if torch is None else str(torch.backends.cpu.get_cpu_capability())


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run the body with torch (if a stage has loaded it) on one intra-op thread, as each spawned worker
    runs it (:func:`_init_pool_worker`), restoring the caller's count afterwards. torch's float rounding
    depends on its thread count, and a closed loop turns a last-bit difference into another episode:
    without this a ``--workers 1`` run would not give the records of a ``--workers 2`` one."""
    torch = _loaded_torch()
    if torch is None:
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _init_pool_worker(config: BenchConfig) -> None:
    try:
        _init_worker(config)
    except Exception as error:  # raised by the first task instead: a pool replaces a worker whose initializer
        _WORKER["init_error"] = error  # fails, again and again, and the run would never end
        return
    torch = _loaded_torch()
    if torch is not None:  # one thread even where the caller's OMP_NUM_THREADS asks for more
        torch.set_num_threads(1)


def episode_fingerprint(episode) -> str:
    """A short hash of an episode's content: a resumed run only reuses records of identical episodes."""
    text = json.dumps(episode.to_dict(), sort_keys=True, default=float)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def run_episode(env: TrackEnv, policy: Policy, index: int) -> dict[str, Any]:
    """Run episode ``index`` of ``env`` with ``policy``; returns its record for ``episodes.jsonl``."""
    start = time.perf_counter()
    obs, info = env.reset(options={"episode_index": index})
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()
    while True:
        obs, _, terminated, truncated, info = env.step(policy(obs, info))
        if terminated or truncated:
            break
    return {"episode_index": index, "episode_id": info["episode_id"], "episode_hash": episode_fingerprint(env.episode),
            **info["outcome"],
            "reference_length": info["reference_length"], "wall_time_s": round(time.perf_counter() - start, 3)}


def evaluate(env: TrackEnv | Sequence[TrackEnv], policy: Policy, episodes: int, seed: int = 0) -> dict[str, Any]:
    """Run the first ``episodes`` episodes of ``env`` (of each env, pooled, when given several) with
    ``policy`` in this process; returns the :func:`~comatrack.sim.metrics.summarize` metrics (SR/TR/CR
    with 95 % intervals)."""
    envs = [env] if isinstance(env, TrackEnv) else list(env)
    if getattr(getattr(policy, "config", None), "needs_segmentation", False) and not all(
            e.config.observe_segmentation for e in envs):
        raise ValueError("the policy's detector reads segmentation masks (oracle): build the env with "
                         "observe_segmentation=True")
    with one_torch_thread():
        records = [run_episode(e, policy, index) for e in envs for index in range(episodes)]
    return summarize([outcome_from_dict(r) for r in records], [int(r["reference_length"]) for r in records],
                     seed=seed)


def _worker_run(index: int) -> dict[str, Any]:
    if "init_error" in _WORKER:
        raise _WORKER["init_error"]
    record = run_episode(_WORKER["env"], _WORKER["policy"], index)
    record["policy"] = _WORKER["policy_name"]
    if _WORKER["torch_cpu_capability"] is not None:
        record["torch_cpu_capability"] = _WORKER["torch_cpu_capability"]
    if _WORKER["cpu_dispatch"]:
        record["cpu_dispatch"] = _WORKER["cpu_dispatch"]
    return record


def read_records(path: Path) -> list[dict[str, Any]]:
    """The records of an ``episodes.jsonl`` (``episode_index`` as an int); a line cut short by an
    interruption is skipped, and none at all when the file does not exist."""
    records = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                record = json.loads(line)
                record["episode_index"] = int(record["episode_index"])
            except (json.JSONDecodeError, KeyError, ValueError, TypeError):
                continue  # blank, or cut short: that episode is run again
            records.append(record)
    return records


def _done(path: Path, fingerprint: Callable[[int], str], total: int, policy: str) -> dict[int, dict[str, Any]]:
    """Records of ``path`` that belong to this run: same policy, an index below ``total`` and the same
    episode content there. ``fingerprint(index)`` is asked only for indices that have such a record, so a
    fresh run of generated episodes does not generate them all first (duel-random val: about 6 s each)."""
    return {r["episode_index"]: r for r in read_records(path)
            if 0 <= r["episode_index"] < total and r.get("policy") == policy
            and r.get("episode_hash") == fingerprint(r["episode_index"])}


def _free_name(path: Path) -> Path:
    """``path`` if nothing is there, else the first of ``path.1``, ``path.2``, ... that is free."""
    candidate, n = path, 0
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.name}.{n}")
    return candidate


def run_bench(config: BenchConfig, progress: bool = True) -> dict[str, Any]:
    """Run (or resume) a benchmark and write its outputs; returns the summary."""
    if config.workers < 1:
        raise ValueError(f"workers={config.workers} must be at least 1")
    if config.episodes is not None and config.episodes < 1:
        raise ValueError(f"episodes={config.episodes} must be at least 1 (or None: the whole split)")
    if config.opponent_policy is not None and config.suite != "duel-competitive":
        why = "its opponent is scripted" if config.suite.startswith("duel") else "it has no opponent"
        raise ValueError(f"opponent_policy (--opponent-policy) drives the opponent of duel-competitive only "
                         f"({config.suite}: {why})")
    load_plugins(config)
    policy_spec(config.policy)
    if config.opponent_policy is not None:
        policy_spec(config.opponent_policy)
    opponent_overrides(config)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    with _sole_writer(out):
        return _run(config, out, progress)


@contextlib.contextmanager
def _sole_writer(out: Path) -> Iterator[None]:
    """Hold ``out/.lock`` while a run writes there: two runs appending to one ``episodes.jsonl`` would
    interleave their records, and the second would set the first's aside as another run's."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    with open(out / ".lock", "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(f"out={str(out)!r} is being written by another bench run; give this one its own "
                             "--out, or wait for that one to finish (it resumes from the records)") from None
        yield


def _run(config: BenchConfig, out: Path, progress: bool) -> dict[str, Any]:
    log = out / "episodes.jsonl"
    probe = TrackEnv(suite=config.suite, split=config.split, episodes=config.episodes_file, sensors="none")
    total = len(probe.episodes) if config.episodes is None else min(config.episodes, len(probe.episodes))
    try:
        done = _done(log, lambda index: episode_fingerprint(probe.episodes[index]), total, run_label(config))
    finally:
        probe.close()
    todo = [i for i in range(total) if i not in done]
    in_process = config.workers == 1 or len(todo) <= 1
    try:
        # the env and policy are built before any record moves, so a bad --set item stops the run harmlessly
        if in_process:
            _init_worker(config)
        else:
            _check_buildable(config)
        return _run_episodes(config, out, progress, log, total, done, todo, in_process)
    finally:
        env = _WORKER.pop("env", None)
        if env is not None:
            env.close()


def _run_episodes(config: BenchConfig, out: Path, progress: bool, log: Path, total: int,
                  done: dict[int, dict[str, Any]], todo: list[int], in_process: bool) -> dict[str, Any]:
    if log.exists() and len(log.read_text().splitlines()) != len(done):
        # records of other episode content, another policy or beyond --episodes: set the file aside (under
        # a name no earlier set-aside has), keep what still holds
        log.replace(_free_name(log.with_suffix(".jsonl.old")))
        log.write_text("".join(json.dumps(done[i]) + "\n" for i in sorted(done)))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=total - len(todo), desc=f"{config.policy} on {config.suite}/{config.split}",
                   unit="ep")
    with log.open("a") as handle:
        def record(result: dict[str, Any]) -> None:
            handle.write(json.dumps(result) + "\n")
            handle.flush()
            done[result["episode_index"]] = result
            if bar is not None:
                bar.update(1)

        if in_process:
            with one_torch_thread():
                for index in todo:
                    record(_worker_run(index))
        else:
            # one BLAS/OpenMP thread per worker (spawned workers read it at import): workers x threads
            # beyond the cores stalls torch stages. The caller's environment is restored afterwards.
            previous = os.environ.get("OMP_NUM_THREADS")
            os.environ.setdefault("OMP_NUM_THREADS", "1")
            try:
                context = multiprocessing.get_context("spawn")
                with context.Pool(config.workers, initializer=_init_pool_worker, initargs=(config,)) as pool:
                    for result in pool.imap_unordered(_worker_run, todo):
                        record(result)
            finally:
                if previous is None:
                    os.environ.pop("OMP_NUM_THREADS", None)
    if bar is not None:
        bar.close()
    records = [done[i] for i in range(total)]
    return write_summary(config, records, out)


RECORDED_VERSIONS = ("comatrack", "numpy", "scipy", "torch", "opencv-python-headless", "filterpy", "casadi", "osqp",
                     "pybullet", "gymnasium")
"""Packages whose versions ``summary.json`` records."""


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as handle:
            return next((line.split(":", 1)[1].strip() for line in handle if line.startswith("model name")),
                        platform.processor())
    except OSError:
        return platform.processor()


def run_environment(records: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
    """What a run's records depend on beyond the code and the episodes: package versions, the CPU, the
    ``DISPATCH_VARIABLES`` set here (``dispatch``; each record made with some names them as
    ``cpu_dispatch``), and torch's kernel sets (``torch_cpu_capability``: those the
    ``records`` name, each worker's, else this process's when a stage has loaded torch). Learned stages
    round differently on another CPU, and a closed loop turns that into other episodes (README,
    "Reproducibility")."""
    from importlib import metadata

    versions: dict[str, str | None] = {}
    for name in RECORDED_VERSIONS:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    environment: dict[str, Any] = {"python": platform.python_version(), "machine": platform.machine(),
                                   "cpu": _cpu_model(), "cpu_count": os.cpu_count(), "versions": versions,
                                   "dispatch": cpu_dispatch()}
    capabilities = sorted({r["torch_cpu_capability"] for r in records if "torch_cpu_capability" in r})
    if not capabilities:
        capabilities = [c for c in [_torch_cpu_capability()] if c is not None]
    if capabilities:
        environment["torch_cpu_capability"] = capabilities[0] if len(capabilities) == 1 else capabilities
    return environment


def run_split(config: BenchConfig) -> str:
    """The split a run's episodes come from: ``config.split``, or that of its ``episodes_file``'s episodes
    (their splits joined by ``+`` if they mix)."""
    if config.episodes_file is None:
        return config.split
    episodes = load_episodes(config.episodes_file)[: config.episodes]  # the ones the run plays
    return "+".join(sorted({episode.split for episode in episodes}))


def write_summary(config: BenchConfig, records: list[dict[str, Any]], out: Path) -> dict[str, Any]:
    """Write ``summary.json`` (metrics, run label and :func:`run_environment`: the package versions and
    CPU are this process's, while a resumed run may hold records made elsewhere) and ``summary.md``;
    returns the summary."""
    outcomes = [outcome_from_dict(r) for r in records]
    metrics = summarize(outcomes, [int(r["reference_length"]) for r in records], seed=config.seed)
    summary = {"suite": config.suite, "split": run_split(config), "policy": config.policy, "label": run_label(config),
               "episodes_file": config.episodes_file,
               "overrides": list(config.overrides),
               "opponent_overrides": list(opponent_overrides(config)) if config.suite == "duel-competitive" else [],
               "opponent_policy": opponent_label(config),
               **metrics, "environment": run_environment(records)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "summary.md").write_text(summary_table([summary]))
    return summary


def interval_cell(summary: Mapping[str, Any], key: str) -> str:
    """``"value [low, high]"`` of a metric of :func:`~comatrack.sim.metrics.summarize` (one decimal)."""
    low, high = summary[f"{key}_ci"]
    return f"{summary[key]:.1f} [{low:.1f}, {high:.1f}]"


def summary_table(summaries: list[dict[str, Any]]) -> str:
    """A Markdown table of summaries (one row each) with 95 % intervals."""
    lines = ["| suite | split | policy | episodes | SR | TR | CR | scene contact | robot contact |",
             "|---|---|---|---:|---|---|---|---:|---:|"]
    for s in summaries:
        metrics = " | ".join(interval_cell(s, key) for key in ("SR", "TR", "CR"))
        lines.append(f"| {s['suite']} | {s['split']} | {s.get('label', s['policy'])} | {s['episodes']} | {metrics} | "
                     f"{s['scene_contact_rate']:.1f} | {s['robot_contact_rate']:.1f} |")
    return "\n".join(lines) + "\n"
