"""Shared helpers for the benchmark scripts: machine description and data."""

from __future__ import annotations

import os
import platform
import subprocess

import numpy as np


def machine_description() -> str:
    """CPU model, cores, memory, library versions and BLAS threads, one line each."""
    import scipy
    import sklearn

    import greedygp

    cpu = platform.processor() or "unknown CPU"
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                cpu = line.split(":", 1)[1].strip()
    except OSError:
        pass
    try:
        pages = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / 2**30
        memory = f"{pages:.0f} GiB"
    except (ValueError, OSError):
        memory = "unknown"
    blas = "unknown"
    try:
        from threadpoolctl import threadpool_info

        blas = ", ".join(
            f"{i['internal_api']} {i.get('version')} ({i['num_threads']} threads)"
            for i in threadpool_info()
            if i["user_api"] == "blas"
        )
    except ImportError:
        pass
    return "\n".join(
        [
            f"machine: {cpu}, {os.cpu_count()} cores, {memory}",
            f"python {platform.python_version()}, numpy {np.__version__}, "
            f"scipy {scipy.__version__}, scikit-learn {sklearn.__version__}, "
            f"greedygp {greedygp.__version__}",
            f"BLAS: {blas}",
            f"load average at start: {', '.join(f'{v:.2f}' for v in os.getloadavg())}",
        ]
    )
