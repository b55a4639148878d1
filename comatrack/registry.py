"""String registries that map stage names ("hsv", "kalman", "mpc", ...) to classes.

A stage module registers its classes at import time::

    from comatrack.registry import register

    @register("memory", "kalman")
    class KalmanMemory: ...

and a config or CLI flag builds one by name with :func:`build`. Unknown names raise an error that
lists the valid ones.
"""

from __future__ import annotations

from typing import Any, Callable, TypeVar

KINDS: tuple[str, ...] = ("detector", "embedder", "grounder", "memory", "proposer", "safety", "controller")

_REGISTRY: dict[str, dict[str, Callable[..., Any]]] = {kind: {} for kind in KINDS}

T = TypeVar("T")


def _check_kind(kind: str) -> dict[str, Callable[..., Any]]:
    if kind not in _REGISTRY:
        raise KeyError(f"unknown stage kind {kind!r}; valid kinds: {', '.join(KINDS)}")
    return _REGISTRY[kind]


def register(kind: str, name: str) -> Callable[[T], T]:
    """Class decorator registering a stage factory under ``kind``/``name``."""
    table = _check_kind(kind)

    def decorator(factory: T) -> T:
        if name in table and table[name] is not factory:
            raise ValueError(f"{kind} {name!r} is already registered to {table[name]!r}")
        table[name] = factory  # type: ignore[assignment]
        return factory

    return decorator


def names(kind: str) -> list[str]:
    """Registered names for ``kind``, sorted."""
    return sorted(_check_kind(kind))


def lookup(kind: str, name: str) -> Callable[..., Any]:
    """The factory registered as ``kind``/``name``; raises ``KeyError`` listing the valid names."""
    table = _check_kind(kind)
    if name not in table:
        valid = ", ".join(sorted(table)) or "(none registered)"
        raise KeyError(f"unknown {kind} {name!r}; valid names: {valid}")
    return table[name]


def build(kind: str, name: str, **params: Any) -> Any:
    """Instantiate the stage registered as ``kind``/``name`` with ``params``."""
    return lookup(kind, name)(**params)
