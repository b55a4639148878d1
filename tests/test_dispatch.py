"""CPU dispatch profiles: the variables of ``avx2``, the checks that the cut took, and ``comatrack
--cpu-dispatch`` running its command in a child process that has them."""

import json
import os
import platform
import subprocess
import sys

import pytest
import torch

from comatrack.cli import main
from comatrack.dispatch import DISPATCH_VARIABLES, _numpy_dispatch, dispatch_environment, dispatch_problems

X86 = platform.machine().lower() in ("x86_64", "amd64")
HAS_AVX2 = str(torch.backends.cpu.get_cpu_capability()) in ("AVX2", "AVX512")


@pytest.fixture
def no_dispatch_variables(monkeypatch):
    for name in DISPATCH_VARIABLES:
        monkeypatch.delenv(name, raising=False)


def test_an_unknown_profile_is_refused_by_name():
    with pytest.raises(ValueError, match="unknown CPU dispatch profile 'avx9'; valid profiles: native, avx2"):
        dispatch_environment("avx9")


def test_native_sets_nothing_and_checks_nothing(no_dispatch_variables):
    assert dispatch_environment("native") == {} and dispatch_problems("native") == []


@pytest.mark.skipif(not X86, reason="the avx2 profile is for x86-64")
def test_avx2_disables_every_numpy_target_above_avx2_and_nothing_else():
    targets, _ = _numpy_dispatch()
    environment = dispatch_environment("avx2")
    assert set(environment) <= set(DISPATCH_VARIABLES)
    assert environment["ATEN_CPU_CAPABILITY"] == "avx2" and environment["ONEDNN_MAX_CPU_ISA"] == "AVX2"
    disabled = environment["NPY_DISABLE_CPU_FEATURES"].split()
    assert disabled == [t for t in targets if t.startswith(("AVX512", "X86_V4"))]
    assert "X86_V3" not in disabled  # numpy's AVX2 level stays
    assert all(f.startswith("AVX512") for f in environment["OPENCV_CPU_DISABLE"].split(",") if f)


@pytest.mark.skipif(not X86, reason="the avx2 profile is for x86-64")
def test_a_process_without_the_variables_is_told_what_is_missing(no_dispatch_variables):
    problems = dispatch_problems("avx2")
    assert "ATEN_CPU_CAPABILITY is None, not 'avx2'" in problems
    if str(torch.backends.cpu.get_cpu_capability()) == "AVX512":
        assert "torch runs its AVX512 kernels, not AVX2" in problems


def test_the_cli_refuses_an_unknown_profile(capsys):
    assert main(["--cpu-dispatch", "avx9", "bench", "--suite", "stt"]) == 2
    assert "unknown CPU dispatch profile 'avx9'" in capsys.readouterr().err


def _comatrack(*args: str) -> subprocess.CompletedProcess:
    environment = {k: v for k, v in os.environ.items() if k not in DISPATCH_VARIABLES}
    return subprocess.run([sys.executable, "-m", "comatrack.cli", *args], env=environment, capture_output=True,
                          text=True, timeout=300)


@pytest.mark.skipif(not (X86 and HAS_AVX2), reason="needs an x86-64 CPU with AVX2")
def test_bench_under_avx2_runs_in_a_child_with_the_cut_and_records_it(tmp_path):
    out = tmp_path / "run"
    result = _comatrack("--cpu-dispatch", "avx2", "bench", "--suite", "stt", "--split", "test", "--policy",
                        "expert", "--episodes", "1", "--quiet", "--out", str(out))
    assert result.returncode == 0, result.stderr
    environment = json.loads((out / "summary.json").read_text())["environment"]
    assert environment["dispatch"] == dispatch_environment("avx2")
    assert environment["torch_cpu_capability"] == "AVX2"
    record = json.loads((out / "episodes.jsonl").read_text())
    assert record["cpu_dispatch"] == dispatch_environment("avx2")


@pytest.mark.skipif(not (X86 and HAS_AVX2), reason="needs an x86-64 CPU with AVX2")
def test_the_childs_exit_status_and_errors_come_back():
    result = _comatrack("--cpu-dispatch=avx2", "bench", "--suite", "nope")
    assert result.returncode == 2 and "unknown suite 'nope'" in result.stderr
