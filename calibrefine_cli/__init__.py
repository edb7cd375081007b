"""calibrefine: automatic targetless LiDAR-camera calibration (CalibRefine) over ROS logs."""

from __future__ import annotations

import os
import sys
from importlib import metadata

__version__ = "0.3.11"

# numpy's dispatch targets above AVX2, by numpy release: 2.4 groups them, earlier releases name each
AVX512_TARGETS_GROUPED = "X86_V4 AVX512_ICL AVX512_SPR"
AVX512_TARGETS_NAMED = (
    "AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR"
)


def numpy_avx512_targets(numpy_version: str) -> str:
    """The NPY_DISABLE_CPU_FEATURES value that keeps that numpy release to its AVX2 kernels on x86-64 (on other
    CPUs numpy dispatches none of these names, and disabling them changes nothing)."""
    try:
        major, minor = (int(part) for part in numpy_version.split(".")[:2])
    except ValueError:
        return AVX512_TARGETS_GROUPED
    return AVX512_TARGETS_GROUPED if (major, minor) >= (2, 4) else AVX512_TARGETS_NAMED


def pin_numpy_kernels() -> None:
    """The same results on every x86-64 CPU with AVX2: numpy picks its SIMD kernels by the CPU when it is imported,
    and its AVX-512 kernels round sums, norms and transcendental functions differently from its AVX2 ones. On the
    README's sample that moved LiDAR clusters by float rounding and turned the label-free search's answer (confidence
    0.54 on an AVX2 machine) into a refusal (0.01 on an AVX-512 one). So numpy keeps to its AVX2 kernels, unless
    NPY_DISABLE_CPU_FEATURES is set already. This takes effect only where numpy is imported after this package: in
    the `calib` command and the processes it starts; a program that imported numpy first keeps its CPU's kernels."""
    if "numpy" in sys.modules or "NPY_DISABLE_CPU_FEATURES" in os.environ:
        return
    try:
        version = metadata.version("numpy")
    except metadata.PackageNotFoundError:
        return
    os.environ["NPY_DISABLE_CPU_FEATURES"] = numpy_avx512_targets(version)


pin_numpy_kernels()
