"""Shared helpers for the benchmark scripts: the machine description, same-run baselines.

``load_package`` imports a baseline source tree under another name; ``gemm_rate``
is the GEMM rate a step's time is compared with.

``machine_description()`` is :func:`greedygp._machine.machine_description`, the
one description every benchmark header and results file uses.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from types import ModuleType

import numpy as np

from greedygp._machine import machine_description, machine_info

__all__ = [
    "check_dofs",
    "dof_index",
    "gemm_rate",
    "load_package",
    "machine_description",
    "machine_info",
]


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


def dof_index(text: str) -> int:
    """argparse type of a 0-based DoF (output column): an integer >= 0.

    A negative index would silently select a joint counted from the end and be
    labelled with a DoF number that does not exist.
    """
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} is negative; DoFs are 0-based (0 is the first)")
    return value


def check_dofs(dofs: int | Iterable[int], n_outputs: int, data_name: str) -> None:
    """Refuse (SystemExit) DoFs that the data set ``data_name`` with ``n_outputs``
    output columns does not have, before any fit runs."""
    bad = [d for d in ([dofs] if isinstance(dofs, int) else dofs) if not 0 <= d < n_outputs]
    if bad:
        raise SystemExit(
            f"DoF {', '.join(map(str, bad))}: {data_name} has {n_outputs} outputs, "
            f"0-based DoFs 0-{n_outputs - 1}"
        )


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
