"""Files of a resumable training run (shared by ``train sft`` and ``train grpo``): the proposer checkpoint
``OUT``, its resume state ``OUT.state.pt`` and its CSV log ``OUT.csv``, each written atomically (a
temporary file, then ``os.replace``), so an interrupted run never leaves a half-written file."""

from __future__ import annotations

import csv
import hashlib
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import torch

from comatrack.planning.condition import ConditionConfig
from comatrack.planning.flow_model import FlowWaypointModel, save_checkpoint


def state_path(out: str | Path) -> Path:
    """The resume state next to the checkpoint ``out``."""
    return Path(str(out) + ".state.pt")


def log_path(out: str | Path) -> Path:
    """The CSV log next to the checkpoint ``out``: ``flow.pt`` -> ``flow.csv``; a name without the ``.pt``
    suffix gets ``.csv`` appended (``sft.lr1e-3`` -> ``sft.lr1e-3.csv``, apart from ``sft.lr3e-4``'s)."""
    out = Path(out)
    return out.with_suffix(".csv") if out.suffix == ".pt" else Path(str(out) + ".csv")


def file_digest(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes; raises ``FileNotFoundError`` naming it if it does not exist."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist (or is not a file)")
    return hashlib.sha256(path.read_bytes()).hexdigest()


def atomic_write(write: Callable[[Path], None], path: Path) -> None:
    """``write(tmp)`` to a temporary file beside ``path``, then move it over ``path``."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def save_state(payload: dict[str, Any], path: Path) -> None:
    atomic_write(lambda tmp: torch.save(payload, tmp), path)


def save_proposer(model: FlowWaypointModel, path: Path, condition: ConditionConfig, extra: dict) -> None:
    atomic_write(lambda tmp: save_checkpoint(model, tmp, condition, extra), path)


def write_log(path: Path, rows: Sequence[dict[str, Any]], fieldnames: Sequence[str]) -> None:
    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(fieldnames))
            writer.writeheader()
            writer.writerows(rows)

    atomic_write(write, path)


def load_state(path: str | Path, state_format: str, kind: str) -> dict[str, Any]:
    """The resume state at ``path`` (``weights_only=True``); ``ValueError`` naming ``kind`` (e.g. "SFT") if
    it is corrupt, truncated or not a ``state_format`` state."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as error:  # truncated zip, garbage bytes, disallowed pickled objects
        raise ValueError(f"{path} is not a readable {kind} resume state (corrupt or truncated?): {error}") from error
    if not isinstance(state, dict) or state.get("format") != state_format:
        raise ValueError(f"{path} is not a {state_format} resume state")
    return state


def require_same_arguments(path: Path, stored: dict[str, Any], now: dict[str, Any]) -> None:
    """Raise ``ValueError`` if a resumed run's arguments ``now`` differ from the ``stored`` ones."""
    changed = [f"{key} (checkpoint {stored.get(key)!r}, now {value!r})" for key, value in now.items()
               if stored.get(key) != value]
    if changed:
        raise ValueError(f"{path} was trained with other arguments: {', '.join(changed)}; "
                         f"rerun without --resume to start over")
