"""The ``comatrack`` command line: ``bench``, ``ablate``, ``episodes generate``, ``video``, ``report``,
``compare``, ``eval-perception``, ``train-perception``, ``collect``, ``train sft`` and ``train grpo``; before
any of them, ``--cpu-dispatch avx2`` runs it with the kernels of an AVX2 machine (:mod:`comatrack.dispatch`)."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from comatrack.dispatch import PROFILES, dispatch_environment, dispatch_problems
from comatrack.registry import PluginNotFoundError

SUITE_HELP = "stt, dt, at, duel-static, duel-random or duel-competitive"
PLUGINS = ("comatrack.pipelines",)
"""Modules that register the pipeline policies (classical, learned, oracle, config files) with the bench."""


def _plugins(args: argparse.Namespace) -> tuple[str, ...]:
    """The pipeline plugin and the ``--plugin`` modules; the current directory is searched for them first, as
    ``python -m`` would (a spawned bench worker inherits this search path)."""
    if args.plugin and os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())
    return PLUGINS + tuple(m for m in args.plugin if m not in PLUGINS)


def _bench(args: argparse.Namespace) -> int:
    from comatrack.sim.bench import BenchConfig, run_bench, summary_table

    config = BenchConfig(suite=args.suite, split=args.split, policy=args.policy, opponent_policy=args.opponent_policy,
                         episodes=args.episodes, workers=args.workers, out=args.out, episodes_file=args.episodes_file,
                         seed=args.seed, overrides=tuple(args.set), opponent_overrides=tuple(args.opponent_set),
                         plugins=_plugins(args))
    summary = run_bench(config, progress=not args.quiet)
    print(summary_table([summary]), end="")
    print(f"SR {summary['SR']:.1f}  TR {summary['TR']:.1f}  CR {summary['CR']:.1f}  (written to {args.out})")
    return 0


def _ablate(args: argparse.Namespace) -> int:
    from comatrack.ablation import AXES, run_ablation

    values = {axis: [v.strip() for v in getattr(args, axis).split(",") if v.strip()]
              for axis in AXES if getattr(args, axis)}
    results = run_ablation(args.suite, values, args.out, split=args.split, episodes=args.episodes,
                           workers=args.workers, seed=args.seed, design=args.design, progress=not args.quiet,
                           plugins=_plugins(args))
    print((Path(args.out) / "ablation.md").read_text() if results else "empty grid", end="")
    return 0


def _generate(args: argparse.Namespace) -> int:
    from comatrack.sim.episodes import save_episodes
    from comatrack.sim.generate import generate_episodes

    episodes = generate_episodes(args.suite, args.split, args.seed, args.count, progress=not args.quiet)
    save_episodes(episodes, args.out)
    print(f"wrote {len(episodes)} {args.suite}/{args.split} episodes to {args.out}")
    return 0


def _video(args: argparse.Namespace) -> int:
    import imageio.v2 as imageio

    from comatrack.sim.bench import BenchConfig, load_plugins, make_env, policy_spec

    config = BenchConfig(suite=args.suite, split=args.split, policy=args.policy, episodes_file=args.episodes_file,
                         plugins=_plugins(args))
    load_plugins(config)
    env = make_env(config)
    env.max_steps_override = args.max_steps
    env.render_mode = "rgb_array"
    if not 0 <= args.episode < len(env.episodes):
        raise ValueError(f"--episode {args.episode} is outside [0, {len(env.episodes)}): the episodes of "
                         f"{args.suite}/{args.split}" + (f" in {args.episodes_file}" if args.episodes_file else ""))
    policy = policy_spec(args.policy).factory(env, "tracker", ())
    obs, info = env.reset(options={"episode_index": args.episode})
    if callable(getattr(policy, "reset", None)):
        policy.reset()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(args.out, fps=10, macro_block_size=1) as writer:
        writer.append_data(env.render())
        while True:
            obs, _, terminated, truncated, info = env.step(policy(obs, info))
            writer.append_data(env.render())
            if terminated or truncated:
                break
    env.close()
    print(json.dumps(info["outcome"]))
    print(f"wrote {args.out}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from comatrack.sim.bench import summary_table

    summaries = []
    for folder in args.runs:
        path = Path(folder) / "summary.json"
        if not path.exists():
            raise FileNotFoundError(f"{path} does not exist: run comatrack bench --out {folder} first")
        summaries.append(json.loads(path.read_text()))
    print(summary_table(summaries), end="")
    return 0


def _compare(args: argparse.Namespace) -> int:
    from comatrack.sim.compare import compare_folders

    print(compare_folders(args.base, args.new).markdown(args.base, args.new), end="")
    return 0


def _plugin_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--plugin", action="append", default=[], metavar="MODULE",
                        help="import this module first, e.g. one that registers your own stages or policies "
                             "(repeatable; found in the current directory or on PYTHONPATH)")


def _episode_source(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--suite", required=True, help=SUITE_HELP)
    parser.add_argument("--split", default="test", choices=["train", "val", "test"], help="episode split")
    parser.add_argument("--episodes-file", default=None, help="run the episodes of this JSON file instead")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="comatrack", description=__doc__)
    parser.add_argument("--cpu-dispatch", default="native", choices=PROFILES,
                        help="avx2: run the command with torch, oneDNN, numpy and OpenCV cut down to AVX2 kernels, "
                             "so that an AVX-512 machine gives an AVX2 machine's records (before the command)")
    sub = parser.add_subparsers(dest="command", required=True)

    bench = sub.add_parser("bench", help="run a policy over a suite and write SR/TR/CR")
    _episode_source(bench)
    bench.add_argument("--policy", default="expert",
                       help="expert, expert-view, gt-servo, classical, oracle, learned or a policy config file "
                            "(.json/.yaml)")
    bench.add_argument("--set", action="append", default=[], metavar="SLOT=NAME",
                       help="swap a stage (proposer=flow) or set a parameter (proposer.follow_distance=2.0)")
    bench.add_argument("--opponent-policy", default=None,
                       help="duel-competitive opponent (default: --policy, with the --set items)")
    bench.add_argument("--opponent-set", action="append", default=[], metavar="SLOT=NAME",
                       help="--set for the --opponent-policy (which never takes the tracker's --set items)")
    bench.add_argument("--episodes", type=int, default=None, help="run only the first N episodes")
    bench.add_argument("--workers", type=int, default=1, help="worker processes (the records do not depend on it)")
    bench.add_argument("--out", default="runs/bench",
                       help="folder for the records (episodes.jsonl) and summary.json/.md")
    bench.add_argument("--seed", type=int, default=0, help="bootstrap seed of the confidence intervals")
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    _plugin_option(bench)
    bench.set_defaults(run=_bench)

    ablate = sub.add_parser("ablate", help="a grid over stages on one suite, as a Markdown table with 95%% CIs")
    ablate.add_argument("--suite", required=True, help=SUITE_HELP)
    ablate.add_argument("--split", default="test", choices=["train", "val", "test"], help="episode split")
    ablate.add_argument("--perception", default="classical,learned",
                        help="comma-separated perception families: oracle, classical, learned")
    for axis, default in (("memory", "kalman,none"), ("proposer", "flow,pursuit"), ("safety", "mpc,none")):
        ablate.add_argument(f"--{axis}", default=default, help=f"comma-separated {axis} stages (default {default})")
    ablate.add_argument("--design", default="grid", choices=["grid", "one-at-a-time"],
                        help="every combination, or each family's preset with one stage swapped at a time")
    ablate.add_argument("--episodes", type=int, default=20, help="first N episodes of the split per cell")
    ablate.add_argument("--workers", type=int, default=1, help="worker processes (the records do not depend on it)")
    ablate.add_argument("--out", default="runs/ablate", help="folder for one bench run per cell and ablation.md")
    ablate.add_argument("--seed", type=int, default=0, help="bootstrap seed of the confidence intervals")
    ablate.add_argument("--quiet", action="store_true", help="no progress bar")
    _plugin_option(ablate)
    ablate.set_defaults(run=_ablate)

    episodes = sub.add_parser("episodes", help="episode files")
    episodes_sub = episodes.add_subparsers(dest="episodes_command", required=True)
    generate = episodes_sub.add_parser("generate", help="generate a suite's episodes deterministically")
    generate.add_argument("--suite", required=True, help=SUITE_HELP)
    generate.add_argument("--split", default="test", choices=["train", "val", "test"], help="episode split")
    generate.add_argument("--seed", type=int, default=0, help="generator seed")
    generate.add_argument("--count", type=int, default=100, help="episodes to generate")
    generate.add_argument("--out", required=True, help="JSON file to write")
    generate.add_argument("--quiet", action="store_true", help="no progress bar")
    generate.set_defaults(run=_generate)

    video = sub.add_parser("video", help="write an episode's four views and top-down map as a video")
    _episode_source(video)
    video.add_argument("--episode", type=int, default=0, help="index of the episode in the split or file")
    video.add_argument("--policy", default="expert", help="as for bench --policy")
    video.add_argument("--out", default="episode.mp4", help="video file to write")
    video.add_argument("--max-steps", type=int, default=None, help="stop the episode after this many steps")
    _plugin_option(video)
    video.set_defaults(run=_video)
    for name, text in (
            ("eval-perception", "precision/recall, floor error, re-ID and grounding of the perception families"),
            ("train-perception", "train the learned detector, crop and text encoders from simulator frames"),
            ("collect", "record expert-labelled proposer data through the real perception and memory"),
            ("train", "train sft | grpo: fine-tune the flow proposer on collected data, or by GRPO in closed loop")):
        sub.add_parser(name, help=f"{text} (see comatrack {name} --help)")

    report = sub.add_parser("report", help="one Markdown table from the summary.json of bench runs")
    report.add_argument("runs", nargs="+", help="bench output folders")
    report.set_defaults(run=_report)
    compare = sub.add_parser("compare", help="two bench runs episode by episode: gained, lost, exact McNemar test")
    compare.add_argument("base", help="bench output folder of the reference run")
    compare.add_argument("new", help="bench output folder of the run compared with it")
    compare.set_defaults(run=_compare)
    return parser


DELEGATED = {"eval-perception": "comatrack.learning.perception_eval",
             "train-perception": "comatrack.learning.perception_training",
             "collect": "comatrack.learning.collect", "train": "comatrack.learning.sft"}


def _leading_cpu_dispatch(argv: list[str]) -> tuple[str, list[str]]:
    """The ``--cpu-dispatch`` profile given before the command, and the arguments after it."""
    if argv and argv[0].startswith("--cpu-dispatch="):
        return argv[0].split("=", 1)[1], argv[1:]
    if argv and argv[0] == "--cpu-dispatch" and len(argv) > 1:
        return argv[1], argv[2:]
    return "native", argv


def _run_with_dispatch(profile: str, argv: list[str]) -> int | None:
    """Run ``comatrack argv`` in a child process whose environment has ``profile``'s variables and return its
    exit status; ``None`` when this process already has them and its libraries use the kernels asked for."""
    wanted = dispatch_environment(profile)
    if any(os.environ.get(name) != value for name, value in wanted.items()):
        sys.stdout.flush()
        sys.stderr.flush()
        return subprocess.call([sys.executable, "-m", "comatrack.cli", *argv], env={**os.environ, **wanted})
    problems = dispatch_problems(profile)
    if problems:
        raise ValueError(f"--cpu-dispatch {profile} did not take: " + "; ".join(problems))
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    profile, command = _leading_cpu_dispatch(argv)
    if profile != "native":
        try:
            status = _run_with_dispatch(profile, argv)
        except ValueError as error:
            print(f"comatrack: error: {error}", file=sys.stderr)
            return 2
        if status is not None:
            return status
    if command and command[0] in DELEGATED:  # these parse their own arguments
        import importlib

        return int(importlib.import_module(DELEGATED[command[0]]).main(command[1:]) or 0)
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (KeyError, ValueError, FileNotFoundError, PluginNotFoundError) as error:
        message = error.args[0] if isinstance(error, KeyError) and error.args else error
        print(f"comatrack: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
