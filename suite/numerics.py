"""Pinned numerics: the same run key gives the same numbers on every x86-64 CPU with AVX2.

Left to themselves, the libraries pick their kernels from the CPU they find,
and the kernels round differently: ATen's vectorised ops (and torch's random
normals) have AVX2 and AVX-512 versions, MKL's matrix products a branch per
instruction set and vendor, NumPy dispatches its transcendental functions up
to AVX-512, and OpenBLAS (NumPy's products and eigensolver, SciPy's SLSQP)
picks a kernel per CPU model. Each library reads a switch from the
environment when it loads, so :func:`pin` sets them before NumPy and torch
are imported: ``import suite`` does it, and every process the suite starts
(pool workers, Ray workers) inherits it.

The pins, and why:

- ``ATEN_CPU_CAPABILITY=avx2``: ATen's AVX2 kernels (the same code on any AVX2
  CPU; ``default`` costs about 2x in a learner's update).
- ``MKL_CBWR=COMPATIBLE``: MKL's conditional-numerical-reproducibility branch
  that Intel documents as identical on all Intel and compatible (AMD) CPUs
  (its other branches are Intel-only; on AMD they fall back to AUTO). It is
  SSE2 code, so the off-policy learners' products go through NumPy's OpenBLAS
  instead (:mod:`algos.common.products`).
- ``NPY_DISABLE_CPU_FEATURES``: NumPy's AVX-512 targets off, so it runs its
  AVX2 kernels on every CPU that has AVX2.
- ``OPENBLAS_CORETYPE=Haswell``: OpenBLAS's AVX2 kernels whatever the CPU model.
- one thread in MKL, OpenMP and OpenBLAS: a product split over threads sums in
  another order (torch is set to one thread per job as well).

``SUITE_NUMERICS=native`` leaves the environment as it is (the libraries'
fastest kernels, or whatever switches the user set, e.g. to run the tests
under another ``ATEN_CPU_CAPABILITY``); runs then depend on the CPU, and
their code version says so (:func:`numerics_tag`), so their checkpoints are
never resumed by pinned runs. A CPU without AVX2 cannot run the pinned
kernels: torch then falls back to its default ones, which
:func:`check_pinned` reports.
"""

from __future__ import annotations

import os
import sys

MODE_VARIABLE = "SUITE_NUMERICS"

PINNED_ENVIRONMENT: dict[str, str] = {
    "ATEN_CPU_CAPABILITY": "avx2",
    "MKL_CBWR": "COMPATIBLE",
    "MKL_DYNAMIC": "FALSE",
    "MKL_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "OPENBLAS_CORETYPE": "Haswell",
    # NumPy 1.x's AVX-512 dispatch targets (names it does not build only warn).
    "NPY_DISABLE_CPU_FEATURES": (
        "AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL"
    ),
    # oneDNN is not on the suite's float32 paths; capped in case a kernel reaches it.
    "ONEDNN_MAX_CPU_ISA": "AVX2",
}

def native() -> bool:
    """Whether the user turned pinning off (``SUITE_NUMERICS=native``)."""
    return os.environ.get(MODE_VARIABLE, "pinned") == "native"


def pin() -> None:
    """Set the pinned switches in this process's environment (inherited by its children).

    Before NumPy or torch is imported, this decides their kernels; after, it
    still reaches the processes this one starts, and :func:`check_pinned`
    tells whether this one computes pinned.
    """
    if native():
        return
    os.environ.update(PINNED_ENVIRONMENT)


def numerics_tag() -> str:
    """'' for pinned numerics, '+native-numerics' otherwise: appended to the code version."""
    return "+native-numerics" if native() else ""


def check_pinned() -> str | None:
    """None where this process computes with the pinned kernels, else what differs.

    Checks what the libraries report, not only the environment: NumPy and torch
    read the switches once, at import, so a process that imported them before
    ``import suite`` runs on its CPU's own kernels.
    """
    if native():
        return None
    problems = [
        f"{name}={os.environ.get(name)!r} (pinned: {value!r})"
        for name, value in PINNED_ENVIRONMENT.items()
        if os.environ.get(name) != value
    ]
    if "torch" in sys.modules:
        import torch

        capability = torch.backends.cpu.get_cpu_capability()
        if capability != "AVX2":
            problems.append(f"torch runs its {capability} kernels (pinned: AVX2)")
    if "numpy" in sys.modules:
        from numpy.core._multiarray_umath import __cpu_features__

        wide = [name for name in ("AVX512F", "AVX512_SKX") if __cpu_features__.get(name)]
        if wide:
            problems.append(f"numpy dispatches to {', '.join(wide)} (pinned: AVX2 at most)")
    return "; ".join(problems) or None


def pinned_environment() -> dict[str, str]:
    """The variables a process must start with to compute as this one (for Ray workers)."""
    if native():
        return {MODE_VARIABLE: "native"}
    return dict(PINNED_ENVIRONMENT)
