"""The machine a number was measured on: CPU, cores, memory, load, versions, BLAS.

One description for every benchmark script and example (``benchmarks/_common.py``,
``benchmarks/_paper_common.py``, ``examples/pr2``), so that results files and
printed headers name the same facts in the same words.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import subprocess
import sys
import time
from collections.abc import Iterable
from typing import Any

__all__ = ["DEFAULT_PACKAGES", "machine_description", "machine_info"]

#: Distributions whose versions every description names.
DEFAULT_PACKAGES = ("numpy", "scipy", "scikit-learn", "greedygp")


def _lscpu() -> dict[str, str]:
    """CPU model and cache sizes from ``lscpu`` (empty where it is absent)."""
    wanted = {"Model name": "cpu_model", "L2 cache": "l2_cache", "L3 cache": "l3_cache"}
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    found = {}
    for line in out.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in wanted:
            found[wanted[key.strip()]] = value.strip()
    return found


def _memory_gb() -> float | None:
    """Physical memory in GiB, or None where the OS does not say."""
    try:
        return round(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        return None


def _versions(packages: Iterable[str]) -> dict[str, str]:
    """Installed version of each distribution (``"absent"`` when not installed)."""
    versions = {}
    for name in packages:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions


def _blas() -> list[dict[str, Any]]:
    """The BLAS libraries loaded in this process and their thread counts (threadpoolctl)."""
    import numpy  # noqa: F401  (loads the BLAS that threadpoolctl reports)

    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return []
    return [
        {k: pool.get(k) for k in ("internal_api", "version", "num_threads")}
        for pool in threadpool_info()
        if pool.get("user_api") == "blas"
    ]


def machine_info(packages: Iterable[str] = DEFAULT_PACKAGES) -> dict[str, Any]:
    """Facts about this machine and process, for results files.

    Parameters
    ----------
    packages : iterable of str
        Distributions whose versions to record.

    Returns
    -------
    dict
        ``date_utc``, ``python``, ``platform``, ``cpu_count``, ``cpu_model``,
        ``l2_cache`` and ``l3_cache`` (where ``lscpu`` tells), ``mem_total_gb``,
        ``load_avg_at_start`` (1, 5 and 15 minutes), ``argv``, ``versions``
        (distribution -> version) and ``blas`` (one dict per loaded BLAS:
        ``internal_api``, ``version``, ``num_threads``). JSON-serialisable.
    """
    try:
        load: list[float] | None = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = None
    return {
        "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        **_lscpu(),
        "mem_total_gb": _memory_gb(),
        "load_avg_at_start": load,
        "argv": " ".join(sys.argv),
        "versions": _versions(packages),
        "blas": _blas(),
    }


def machine_description(info: dict[str, Any] | None = None) -> str:
    """The machine in four lines: CPU and memory, versions, BLAS, load average.

    Parameters
    ----------
    info : dict, optional
        A :func:`machine_info` result (``None``: describe this machine now).

    Returns
    -------
    str
    """
    info = machine_info() if info is None else info
    caches = ", ".join(
        f"{label} {info[key]}" for key, label in (("l2_cache", "L2"), ("l3_cache", "L3"))
        if info.get(key)
    )
    memory = "unknown memory" if info.get("mem_total_gb") is None else (
        f"{info['mem_total_gb']:g} GiB")
    cpu = info.get("cpu_model") or platform.processor() or "unknown CPU"
    blas = ", ".join(
        f"{b['internal_api']} {b.get('version')} ({b.get('num_threads')} threads)"
        for b in info.get("blas", [])
    ) or "unknown"
    load = info.get("load_avg_at_start")
    return "\n".join([
        f"machine: {cpu}, {info.get('cpu_count')} cores, {memory}"
        + (f", {caches}" if caches else ""),
        f"python {info.get('python')}, "
        + ", ".join(f"{k} {v}" for k, v in info.get("versions", {}).items()),
        f"BLAS: {blas}",
        "load average at start: "
        + ("unknown" if load is None else ", ".join(f"{v:.2f}" for v in load)),
    ])
