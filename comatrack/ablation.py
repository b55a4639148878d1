"""``comatrack ablate``: a grid over pipeline stages on one suite, as a Markdown table with 95 % intervals.

Two designs: the full ``grid`` (every combination) or ``one-at-a-time`` (each family's preset, then one
stage swapped at a time).

The axes are the perception family (a preset's detector, embedder and grounder: ``oracle``, ``classical``
or ``learned``), ``memory``, ``proposer`` and ``safety``. Each combination is one ``comatrack bench`` run
(the family's preset plus ``--set`` overrides for the other three slots) in its own folder under ``out``,
so an interrupted grid resumes where it stopped. Like :mod:`comatrack.pipelines`, this module joins sim
and the stages.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

from comatrack.policy import PRESETS

AXES = ("perception", "memory", "proposer", "safety")
FAMILIES = ("oracle", "classical", "learned")
"""Perception families: the preset whose detector, embedder and grounder a grid cell uses."""


@dataclass(frozen=True)
class Cell:
    """One combination of the grid: a value per axis."""

    perception: str
    memory: str
    proposer: str
    safety: str

    @property
    def overrides(self) -> tuple[str, ...]:
        return (f"memory={self.memory}", f"proposer={self.proposer}", f"safety={self.safety}")

    @property
    def slug(self) -> str:
        return "-".join((self.perception, self.memory, self.proposer, self.safety))


def grid(values: Mapping[str, Sequence[str]]) -> list[Cell]:
    """Every combination of ``values`` (axis -> choices); an axis left out keeps the family preset's stage."""
    unknown = sorted(set(values) - set(AXES))
    if unknown:
        raise ValueError(f"unknown ablation axis {', '.join(unknown)}; valid: {', '.join(AXES)}")
    families = list(values.get("perception", ["classical"]))
    bad = [f for f in families if f not in FAMILIES]
    if bad:
        raise ValueError(f"unknown perception family {', '.join(bad)}; valid: {', '.join(FAMILIES)}")
    cells = []
    for family in families:
        default = PRESETS[family]
        choices = [values.get(axis) or [getattr(default, axis).name] for axis in AXES[1:]]
        for memory, proposer, safety in itertools.product(*choices):
            cells.append(Cell(family, memory, proposer, safety))
    return cells


def one_at_a_time(values: Mapping[str, Sequence[str]]) -> list[Cell]:
    """Per perception family: its preset, then each other choice of one axis with the rest at the preset.

    Cheaper than :func:`grid` (1 + sum of the extra choices per family instead of their product) and it
    reads as "what swapping this one stage does"."""
    cells: list[Cell] = []
    for base in grid({"perception": values.get("perception", ["classical"])}):
        cells.append(base)
        for axis in AXES[1:]:
            for choice in values.get(axis, []):
                cell = replace(base, **{axis: choice})
                if cell not in cells:
                    cells.append(cell)
    return cells


def run_ablation(suite: str, values: Mapping[str, Sequence[str]], out: str | Path, split: str = "test",
                 episodes: int | None = 20, workers: int = 1, seed: int = 0, design: str = "grid",
                 progress: bool = True, plugins: Sequence[str] = ("comatrack.pipelines",)
                 ) -> list[tuple[Cell, dict[str, Any]]]:
    """Bench every cell (``design``: ``grid`` or ``one-at-a-time``); returns (cell, summary) pairs and writes
    ``out/ablation.md``. ``plugins``: modules each cell's bench imports (the pipelines, and any that register
    stages named in ``values``)."""
    import comatrack.pipelines  # noqa: F401  (registers the presets with the bench)
    from comatrack.sim.bench import BenchConfig, run_bench

    if design not in DESIGNS:
        raise ValueError(f"unknown ablation design {design!r}; valid: {', '.join(DESIGNS)}")
    cells = DESIGNS[design](values)
    out = Path(out)
    results = []
    for cell in cells:
        config = BenchConfig(suite=suite, split=split, policy=cell.perception, episodes=episodes, workers=workers,
                             out=str(out / cell.slug), seed=seed, overrides=cell.overrides,
                             plugins=tuple(plugins))
        results.append((cell, run_bench(config, progress=progress)))
        (out / "ablation.md").write_text(ablation_table(results))
    return results


DESIGNS = {"grid": grid, "one-at-a-time": one_at_a_time}


def ablation_table(results: Sequence[tuple[Cell, Mapping[str, Any]]]) -> str:
    """Markdown: one row per cell, SR/TR/CR with their 95 % bootstrap intervals."""
    from comatrack.sim.bench import interval_cell

    if not results:
        return ""
    first = results[0][1]
    lines = [f"{first['suite']} / {first['split']}, {first['episodes']} episodes per row",
             "", "| perception | memory | proposer | safety | SR | TR | CR |", "|---|---|---|---|---|---|---|"]
    for cell, summary in results:
        lines.append(f"| {cell.perception} | {cell.memory} | {cell.proposer} | {cell.safety} | "
                     f"{interval_cell(summary, 'SR')} | {interval_cell(summary, 'TR')} | {interval_cell(summary, 'CR')} |")
    return "\n".join(lines) + "\n"
