"""Cut the CPU dispatch of torch, oneDNN, numpy and OpenCV down to one instruction set.

Learned stages round differently with another kernel set, and a closed loop turns a last-bit difference into
another episode, so an AVX-512 machine does not give an AVX2 machine's records. With the ``avx2`` profile it
does (README, "Reproducibility"). Each library reads its variable once, when it is imported, so the cut has to
be in a process's environment before it starts: ``comatrack --cpu-dispatch avx2 ...`` runs its command in a
child process that has it (:func:`dispatch_environment`), which checks the cut took (:func:`dispatch_problems`).
"""

from __future__ import annotations

import importlib.util
import os
import platform

DISPATCH_VARIABLES = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "NPY_DISABLE_CPU_FEATURES", "OPENCV_CPU_DISABLE")
"""Environment variables that cut down torch's, oneDNN's, numpy's and OpenCV's CPU dispatch; ``summary.json``
records those set."""
PROFILES = ("native", "avx2")
"""``native``: each library picks its kernels for this CPU; ``avx2``: none uses anything above AVX2."""


def cpu_dispatch() -> dict[str, str]:
    """The ``DISPATCH_VARIABLES`` set in this process's environment, by name."""
    return {name: os.environ[name] for name in DISPATCH_VARIABLES if name in os.environ}


def _numpy_dispatch() -> tuple[list[str], dict[str, bool]]:
    """numpy's dispatch targets (``X86_V3 X86_V4 AVX512_ICL AVX512_SPR`` in numpy 2.4) and its CPU features,
    True where this process uses them."""
    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:  # numpy 1.x
        from numpy.core import _multiarray_umath as umath
    return list(umath.__cpu_dispatch__), dict(umath.__cpu_features__)


def _above_avx2(name: str) -> bool:
    """A numpy target or OpenCV feature name of a kernel set above AVX2 (the psABI level X86_V4 or AVX-512)."""
    return name.upper().replace("-", "_").startswith(("AVX512", "X86_V4"))


def _opencv_features() -> list[str]:
    """OpenCV's dispatched features, as ``cv2.getCPUFeaturesLine`` names them (``?``: disabled or missing)."""
    import cv2

    return [token[1:] for token in cv2.getCPUFeaturesLine().split() if token.startswith("*")]


def _check_profile(profile: str) -> None:
    if profile not in PROFILES:
        raise ValueError(f"unknown CPU dispatch profile {profile!r}; valid profiles: {', '.join(PROFILES)}")
    if profile != "native" and platform.machine().lower() not in ("x86_64", "amd64"):
        raise ValueError(f"CPU dispatch profile {profile!r} is for x86-64 CPUs; this one is {platform.machine()}")


def dispatch_environment(profile: str) -> dict[str, str]:
    """The variables that give ``profile``: for ``avx2`` torch's and oneDNN's AVX2 kernels, and every numpy
    target and OpenCV feature above AVX2 that the installed releases dispatch to, disabled. Empty for
    ``native``. Raises ``ValueError`` for an unknown profile, or ``avx2`` off x86-64."""
    _check_profile(profile)
    if profile == "native":
        return {}
    targets, _ = _numpy_dispatch()
    environment = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2",
                   "NPY_DISABLE_CPU_FEATURES": " ".join(t for t in targets if _above_avx2(t))}
    if importlib.util.find_spec("cv2") is not None:
        environment["OPENCV_CPU_DISABLE"] = ",".join(f.rstrip("?") for f in _opencv_features() if _above_avx2(f))
    return environment


def dispatch_problems(profile: str) -> list[str]:
    """Where this process's libraries use kernels other than ``profile`` asks for, one line each (empty when
    the cut took): the variables missing from the environment, numpy targets or OpenCV features above AVX2
    still in use, or torch on another kernel set than AVX2 (a CPU without AVX2 cannot give it)."""
    wanted = dispatch_environment(profile)
    if not wanted:
        return []
    problems = [f"{name} is {os.environ.get(name)!r}, not {value!r}" for name, value in wanted.items()
                if os.environ.get(name) != value]
    targets, features = _numpy_dispatch()
    numpy_used = [t for t in targets if _above_avx2(t) and features.get(t)]
    if numpy_used:
        problems.append(f"numpy still dispatches to {' '.join(numpy_used)}")
    if "OPENCV_CPU_DISABLE" in wanted:
        opencv_used = [f for f in _opencv_features() if _above_avx2(f) and not f.endswith("?")]
        if opencv_used:
            problems.append(f"OpenCV still dispatches to {' '.join(opencv_used)}")
    if importlib.util.find_spec("torch") is not None:
        import torch

        capability = str(torch.backends.cpu.get_cpu_capability())
        if capability != "AVX2":
            problems.append(f"torch runs its {capability} kernels, not AVX2")
    return problems
