"""Small validators for the frozen config dataclasses: each raises ``ValueError`` naming the parameter."""

from __future__ import annotations

from typing import Sequence

from comatrack.registry import is_finite_number as _real


def _integer(value: object) -> bool:
    """A Python ``int`` (not a bool): the stages use these as counts and sizes, where a numpy integer can
    fail (``registry.make_config`` turns numpy scalars into Python ones before they get here)."""
    return isinstance(value, int) and not isinstance(value, bool)


def positive(name: str, value: float) -> None:
    """Require a finite ``value > 0``."""
    if not (_real(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


def non_negative(name: str, value: float) -> None:
    """Require a finite ``value >= 0``."""
    if not (_real(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


def positive_int(name: str, value: int) -> None:
    """Require an integer ``value >= 1``."""
    if not (_integer(value) and value >= 1):
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


def non_negative_int(name: str, value: int) -> None:
    """Require an integer ``value >= 0``."""
    if not (_integer(value) and value >= 0):
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")


def positive_vector(name: str, value: Sequence[float], length: int) -> None:
    """Require ``length`` finite entries, each > 0."""
    if len(value) != length or not all(_real(v) and v > 0 for v in value):
        raise ValueError(f"{name} must be {length} finite numbers > 0, got {value!r}")


def non_negative_vector(name: str, value: Sequence[float], length: int) -> None:
    """Require ``length`` finite entries, each >= 0."""
    if len(value) != length or not all(_real(v) and v >= 0 for v in value):
        raise ValueError(f"{name} must be {length} finite numbers >= 0, got {value!r}")
