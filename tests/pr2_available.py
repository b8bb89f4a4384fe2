"""Shared set-up of the tests that need the PR2 example (examples/pr2).

:func:`require_pr2` skips the calling test module, with a message, where MuJoCo or the
PR2 URDF of ``example-robot-data`` is missing, and puts the repository root on
``sys.path`` so that ``examples`` imports.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def require_pr2(*modules: str) -> None:
    """Skip the calling module unless MuJoCo, ``modules`` and the PR2 URDF are available."""
    for name in ("mujoco", *modules):
        pytest.importorskip(name)
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from examples.pr2 import arm

    try:
        arm.find_pr2_urdf()
    except FileNotFoundError as exc:  # pragma: no cover - depends on the environment
        pytest.skip(f"example-robot-data: {exc}", allow_module_level=True)
