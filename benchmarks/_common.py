"""Shared helpers for the benchmark scripts: the machine description.

``machine_description()`` is :func:`greedygp._machine.machine_description`, the
one description every benchmark header and results file uses.
"""

from __future__ import annotations

from greedygp._machine import machine_description, machine_info

__all__ = ["machine_description", "machine_info"]
