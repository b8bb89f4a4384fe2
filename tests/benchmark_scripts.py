"""The scripts of ``benchmarks/`` as modules, for the tests of the experiment harness."""

from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
# the scripts import their siblings (``_paper_common``, ``_common``), and so do the tests
if str(BENCH) not in sys.path:
    sys.path.insert(0, str(BENCH))


def load_benchmark(name: str) -> ModuleType:
    """``benchmarks/<name>.py`` imported afresh; each call returns a new module object."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def csv_rows(path: Path) -> list[dict]:
    """The rows of a results CSV, as dicts keyed by its header."""
    with Path(path).open() as f:
        return list(csv.DictReader(f))
