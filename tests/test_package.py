"""The package's import-time set-up: numpy kept to the same SIMD kernels on every x86-64 CPU."""

from __future__ import annotations

import os
import subprocess
import sys

from calibrefine_cli import AVX512_TARGETS_GROUPED, AVX512_TARGETS_NAMED, numpy_avx512_targets

PROBE = (
    "import calibrefine_cli, os, numpy\n"
    "from numpy._core._multiarray_umath import __cpu_dispatch__ as targets, __cpu_features__ as features\n"
    "print(os.environ.get('NPY_DISABLE_CPU_FEATURES', ''))\n"
    "print(sorted(t for t in targets if features.get(t) and (t.startswith('AVX512') or t == 'X86_V4')))\n"
)


def probe(code: str, **environment: str) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k != "NPY_DISABLE_CPU_FEATURES"} | environment
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert "cannot disable" not in result.stderr, result.stderr  # every name is one this numpy dispatches
    return result.stdout.splitlines()


def test_each_numpy_release_gets_the_names_it_dispatches_above_avx2() -> None:
    assert numpy_avx512_targets("2.4.6") == numpy_avx512_targets("3.0.0") == AVX512_TARGETS_GROUPED
    assert numpy_avx512_targets("2.3.5") == numpy_avx512_targets("1.26.4") == AVX512_TARGETS_NAMED
    assert numpy_avx512_targets("2.5.0.dev0+git") == AVX512_TARGETS_GROUPED


def test_importing_the_package_first_keeps_numpy_off_its_avx512_kernels() -> None:
    """What `calib` and its worker processes run with: no AVX-512 dispatch target of numpy is enabled."""
    import numpy

    disabled, enabled = probe(PROBE)
    assert disabled == numpy_avx512_targets(numpy.__version__)
    assert enabled == "[]"


def test_a_users_own_setting_and_an_earlier_numpy_import_are_left_alone() -> None:
    own, _ = probe(PROBE, NPY_DISABLE_CPU_FEATURES="AVX512_SPR")
    assert own == "AVX512_SPR"
    numpy_first = "import numpy\n" + PROBE
    assert probe(numpy_first)[0] == ""


def test_the_tests_run_with_the_kernels_calib_runs_with() -> None:
    """conftest imports the package before numpy, so in-process results are those of the command."""
    import numpy

    assert os.environ.get("NPY_DISABLE_CPU_FEATURES") == numpy_avx512_targets(numpy.__version__)
