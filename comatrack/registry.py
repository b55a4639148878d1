"""String registries that map stage names ("hsv", "kalman", "mpc", ...) to classes.

A stage module registers its classes at import time::

    from comatrack.registry import register

    @register("memory", "kalman")
    class KalmanMemory: ...

and a config or CLI flag builds one by name with :func:`build`. Unknown names raise an error that
lists the valid ones.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import fields, is_dataclass, replace
from typing import Any, Callable, TypeVar

import numpy as np

KINDS: tuple[str, ...] = ("detector", "embedder", "grounder", "memory", "proposer", "safety", "controller")

_REGISTRY: dict[str, dict[str, Callable[..., Any]]] = {kind: {} for kind in KINDS}

T = TypeVar("T")
C = TypeVar("C")


class PluginNotFoundError(ModuleNotFoundError):
    """A plugin module (one imported for the stages or policies it registers, e.g. ``comatrack bench
    --plugin``) that cannot be found."""


def _check_kind(kind: str) -> dict[str, Callable[..., Any]]:
    if kind not in _REGISTRY:
        raise KeyError(f"unknown stage kind {kind!r}; valid kinds: {', '.join(KINDS)}")
    return _REGISTRY[kind]


def register(kind: str, name: str, overwrite: bool = False) -> Callable[[T], T]:
    """Class decorator registering a stage factory under ``kind``/``name``; a name taken by another factory
    raises ``ValueError`` unless ``overwrite`` (e.g. a notebook cell run again, which defines a new class)."""
    table = _check_kind(kind)

    def decorator(factory: T) -> T:
        if name in table and table[name] is not factory and not overwrite:
            raise ValueError(f"{kind} {name!r} is already registered to {table[name]!r} "
                             "(register(..., overwrite=True) replaces it)")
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


def make_config(config_type: type[C], config: C | None, overrides: dict[str, Any]) -> C:
    """``config`` (or the default ``config_type()``) with keyword ``overrides`` applied.

    Stages take ``(config=None, **overrides)`` through this, so a registry ``build`` can pass plain
    keyword parameters. Unknown names raise ``ValueError`` listing the valid ones, and so does a value of
    the wrong kind for a ``bool``, ``int``, ``float`` or ``str`` field (e.g. the text ``"False"`` for a
    switch, which would count as on) or a non-sequence for a ``tuple`` field (a list is taken as the
    tuple); value checks run in the config's ``__post_init__``. A field holding a nested config takes a
    dict of its parameters (``sight={"follow_distance": 2.0}``) or dotted names
    (``sight.follow_distance=2.0``), applied to the nested config it holds.
    """
    base = config if config is not None else config_type()
    if not isinstance(base, config_type):
        raise ValueError(f"config must be a {config_type.__name__}, got {type(base).__name__}")
    overrides = _nest_dotted(base, overrides)
    valid = {f.name for f in fields(config_type)}  # type: ignore[arg-type]
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"unknown {config_type.__name__} parameter(s) {', '.join(unknown)}; "
                         f"valid: {', '.join(sorted(valid))}")
    annotations = {f.name: f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
                   for f in fields(config_type)}  # type: ignore[arg-type]
    overrides = dict(overrides)
    for name, value in overrides.items():
        current = getattr(base, name)
        if is_dataclass(current) and not isinstance(current, type):  # a nested config: a dict of its parameters
            if not isinstance(value, (Mapping, type(current))):
                raise ValueError(f"{config_type.__name__}.{name} must be a {type(current).__name__} or a dict of its "
                                 f"parameters, got {value!r} ({type(value).__name__})")
            if isinstance(value, Mapping):
                try:
                    overrides[name] = make_config(type(current), current, dict(value))
                except ValueError as error:
                    raise ValueError(f"{config_type.__name__}.{name}: {error}") from None
            continue
        optional = annotations[name].endswith(" | None")
        annotation = annotations[name].removesuffix(" | None")
        if optional and value is None:
            continue
        if annotation.startswith("tuple["):
            if not (isinstance(value, (tuple, list)) or (isinstance(value, np.ndarray) and value.ndim > 0)):
                raise ValueError(f"{config_type.__name__}.{name} must be a list of values (e.g. [1, 2]), "
                                 f"got {value!r} ({type(value).__name__})")
            overrides[name] = tuple(value)  # a config file's or --set's list; the frozen config keeps a tuple
            continue
        expected = _KINDS_OF_VALUE.get(annotation)
        if expected is None:
            continue
        kind, accepts = expected
        if not accepts(value):
            raise ValueError(f"{config_type.__name__}.{name} must be {kind}, got {value!r} ({type(value).__name__})")
        if isinstance(value, np.generic):  # a numpy scalar: the plain Python value the stages expect
            overrides[name] = value.item()
    return replace(base, **overrides) if overrides else base  # type: ignore[type-var]


def _nest_dotted(base: Any, overrides: dict[str, Any]) -> dict[str, Any]:
    """``{"sight.follow_distance": 2.0}`` as ``{"sight": {"follow_distance": 2.0}}`` where ``sight`` is a field
    of ``base`` holding a nested config; a dict given for it and dotted items merge in the order given (a
    later value wins); other keys as they are."""
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        head, dot, rest = key.partition(".")
        nested = getattr(base, head, None)
        if not (is_dataclass(nested) and not isinstance(nested, type)):
            out[key] = value
            continue
        given = out.get(head)
        if dot:
            if given is not None and not isinstance(given, Mapping):
                raise ValueError(f"{head} is given both as {given!r} and through {key}")
            out[head] = {**(given or {}), rest: value}
        elif isinstance(value, Mapping) and isinstance(given, Mapping):
            out[head] = {**given, **value}
        else:
            out[head] = value
    return out


def is_integer(value: Any) -> bool:
    """Whether ``value`` is an integer, a numpy one too (not a bool)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def is_finite_number(value: Any) -> bool:
    """Whether ``value`` is a finite real number, a numpy one too (not a bool)."""
    if not isinstance(value, numbers.Real) or isinstance(value, (bool, np.bool_)):
        return False
    return isinstance(value, numbers.Integral) or math.isfinite(float(value))


_KINDS_OF_VALUE: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "bool": ("true or false", lambda v: isinstance(v, (bool, np.bool_))),
    "int": ("an integer", is_integer),
    "float": ("a number", lambda v: isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))),
    "str": ("text", lambda v: isinstance(v, str)),
}
"""What a simply annotated config field accepts (``X | None`` also takes ``None``); other annotations are
left to the config's own checks."""
