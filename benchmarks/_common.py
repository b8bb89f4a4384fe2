"""Shared helpers for the benchmark scripts: the machine description, same-run baselines.

``load_package`` imports a baseline source tree under another name; ``gemm_rate``
is the GEMM rate a step's time is compared with.

``machine_description()`` is :func:`greedygp._machine.machine_description`, the
one description every benchmark header and results file uses.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType

import numpy as np

from greedygp._machine import machine_description, machine_info

__all__ = ["gemm_rate", "load_package", "machine_description", "machine_info"]


def load_package(
    source: Path,
    name: str,
    submodules: Sequence[str] = ("dtc", "em", "criteria", "fitc", "kernels"),
) -> ModuleType:
    """Import the package in ``source`` (a greedygp directory) under another name.

    Used for the same-run baselines: the code as it was, from a git worktree.
    """
    spec = importlib.util.spec_from_file_location(
        name, source / "__init__.py", submodule_search_locations=[str(source)]
    )
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot import a package from {source}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    for sub in submodules:
        importlib.import_module(f"{name}.{sub}")
    return module


def gemm_rate(
    dtype: type, m: int, clock: Callable[[], float], chunk: int = 8192, repeats: int = 3
) -> float:
    """Best-of GFLOP/s of an ``[m, m] x [m, chunk]`` product in ``dtype``."""
    rng = np.random.default_rng(0)
    A = rng.standard_normal((m, m)).astype(dtype)
    B = rng.standard_normal((m, chunk)).astype(dtype)
    best = np.inf
    for _ in range(repeats):
        start = clock()
        A @ B
        best = min(best, clock() - start)
    return 2.0 * m * m * chunk / best / 1e9
