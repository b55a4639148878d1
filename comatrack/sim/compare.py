"""Two bench runs over the same episodes, compared episode by episode.

Closed-loop episodes are sensitive to any change: a different floor point a few centimetres off early on
can turn one episode into a success and another into a loss, so two runs of similar policies differ in
many episodes each way while their SRs barely move (a DT test run at ac43fd9 gained 5 episodes and lost
4 against bb8cb71). :func:`compare_runs` pairs two runs' records by episode index and content hash,
lists the episodes each run won alone, and gives the two-sided exact McNemar test on them (a binomial
test of the discordant pairs): the chance of a split at least that uneven between two equally good
policies.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from scipy.stats import binomtest

from comatrack.sim.bench import interval_cell, read_records
from comatrack.sim.metrics import outcome_from_dict, summarize

RUN_ONLY_KEYS = frozenset({"wall_time_s", "policy", "torch_cpu_capability", "cpu_dispatch"})
"""Record fields that describe the run, not the episode's outcome (left out of "unchanged")."""


@dataclass(frozen=True)
class RunComparison:
    """The paired episodes of a base and a new run. ``gained``: episode indices the new run succeeded in
    and the base failed; ``lost``: the reverse; ``unchanged``: pairs whose outcome records are identical;
    ``unpaired``: records of either run without a partner of the same content; ``p_value``: two-sided
    exact McNemar test on ``gained`` against ``lost`` (1 when none differ); ``base``, ``new``: each run's
    :func:`~comatrack.sim.metrics.summarize` metrics over the paired episodes."""

    episodes: int
    gained: tuple[int, ...]
    lost: tuple[int, ...]
    unchanged: int
    unpaired: int
    p_value: float
    base: dict[str, Any]
    new: dict[str, Any]

    def markdown(self, base_name: str = "base", new_name: str = "new") -> str:
        """A table of both runs' SR/TR/CR over the paired episodes, then the episode lists and the test."""
        lines = ["| run | episodes | SR | TR | CR |", "|---|---:|---|---|---|"]
        for name, s in ((base_name, self.base), (new_name, self.new)):
            lines.append(f"| {name} | {self.episodes} | "
                         + " | ".join(interval_cell(s, key) for key in ("SR", "TR", "CR")) + " |")
        lines += ["",
                  f"paired episodes: {self.episodes} ({self.unchanged} with the same outcome record; "
                  f"{self.unpaired} records without a partner of the same content)",
                  f"gained by {new_name}: {len(self.gained)} ({_listed(self.gained)})",
                  f"lost by {new_name}: {len(self.lost)} ({_listed(self.lost)})",
                  f"exact McNemar test, two-sided: p = {self.p_value:.3g}"]
        return "\n".join(lines) + "\n"


def compare_runs(base: Sequence[dict[str, Any]], new: Sequence[dict[str, Any]], seed: int = 0) -> RunComparison:
    """Pair the records of two runs (as in ``episodes.jsonl``) by ``episode_index`` and ``episode_hash``;
    raises ``ValueError`` when no episode of one run is in the other."""
    def keyed(records: Sequence[dict[str, Any]]) -> dict[tuple[int, Any], dict[str, Any]]:
        return {(int(r["episode_index"]), r.get("episode_hash")): r for r in records}

    a, b = keyed(base), keyed(new)
    common = sorted(set(a) & set(b))
    if not common:
        raise ValueError(f"the runs share no episode ({len(a)} and {len(b)} records; pairs need the same "
                         "episode index and content hash)")
    gained = tuple(index for index, h in common if b[index, h]["success"] and not a[index, h]["success"])
    lost = tuple(index for index, h in common if a[index, h]["success"] and not b[index, h]["success"])
    unchanged = sum(_outcome(a[key]) == _outcome(b[key]) for key in common)
    discordant = len(gained) + len(lost)
    p_value = float(binomtest(len(gained), discordant, 0.5).pvalue) if discordant else 1.0

    def metrics(records: dict[tuple[int, Any], dict[str, Any]]) -> dict[str, Any]:
        paired = [records[key] for key in common]
        return summarize([outcome_from_dict(r) for r in paired], [int(r["reference_length"]) for r in paired],
                         seed=seed)

    return RunComparison(len(common), gained, lost, unchanged, len(a) + len(b) - 2 * len(common), p_value,
                         metrics(a), metrics(b))


def compare_folders(base: str | Path, new: str | Path) -> RunComparison:
    """:func:`compare_runs` of two ``comatrack bench --out`` folders."""
    runs = []
    for folder in (base, new):
        log = Path(folder) / "episodes.jsonl"
        if not log.exists():
            raise FileNotFoundError(f"{log} does not exist: run comatrack bench --out {folder} first")
        runs.append(read_records(log))
    return compare_runs(*runs)


def _outcome(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in RUN_ONLY_KEYS}


def _listed(indices: tuple[int, ...]) -> str:
    return ", ".join(map(str, indices)) or "none"
