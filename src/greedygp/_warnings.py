"""Warnings that point at the user's code, however deep in a fit they are raised.

A warning's ``stacklevel`` counts frames, and the frames between a warning and the
user's call of ``fit`` vary: scikit-learn's ``_fit_context`` wrapper, the estimator's
layers, and SciPy's L-BFGS-B, which calls the objective back (a float32 fallback
found in an evaluation was attributed to ``scipy/optimize/_optimize.py``). So
:func:`warn_at_caller` walks the stack to the first frame outside greedygp and the
libraries that call it back, and warns there.

An output fitted on a worker thread (``n_jobs``) has no user frame on its own stack:
:func:`greedygp._parallel.map_outputs` records the thread that started it
(:func:`set_parent_thread`), and the warning is attributed to that thread's first
user frame, the call of ``fit`` that is waiting for the workers.
"""

from __future__ import annotations

import sys
import threading
import warnings
from types import FrameType

__all__ = ["set_parent_thread", "warn_at_caller"]

#: top-level modules whose frames are not the user's: greedygp itself, the libraries
#: that call greedygp back (SciPy's optimiser, scikit-learn's fit wrapper) and the
#: machinery of a worker thread
_INTERNAL = frozenset(
    {"greedygp", "scipy", "sklearn", "threadpoolctl", "numpy", "concurrent", "threading",
     "contextlib", "functools"}
)

_local = threading.local()


def set_parent_thread(ident: int | None) -> None:
    """Record (``None``: forget) the thread whose call started this worker thread's work."""
    _local.parent = ident


def _internal(frame: FrameType) -> bool:
    name = frame.f_globals.get("__name__", "")
    return isinstance(name, str) and name.partition(".")[0] in _INTERNAL


def _first_user_frame(frame: FrameType | None) -> tuple[FrameType | None, int]:
    """The first frame from ``frame`` outward that is not internal, and its distance."""
    level = 1
    while frame is not None and _internal(frame):
        frame = frame.f_back
        level += 1
    return frame, level


def warn_at_caller(message: str, category: type[Warning]) -> None:
    """``warnings.warn(message, category)`` attributed to the first user frame.

    Parameters
    ----------
    message : str
    category : type of Warning
    """
    # the frame that called this function is stacklevel 1 of warnings.warn
    frame, level = _first_user_frame(sys._getframe(1))
    if frame is not None:
        warnings.warn(message, category, stacklevel=level + 1)  # + 1: this function
        return
    parent = getattr(_local, "parent", None)
    parent_frame = sys._current_frames().get(parent) if parent is not None else None
    frame, _ = _first_user_frame(parent_frame)
    if frame is None:  # no user code anywhere: the innermost frame, as warn() would
        warnings.warn(message, category, stacklevel=2)
        return
    registry = frame.f_globals.setdefault("__warningregistry__", {})
    warnings.warn_explicit(
        message,
        category,
        frame.f_code.co_filename,
        frame.f_lineno,
        module=frame.f_globals.get("__name__"),
        registry=registry,
        module_globals=frame.f_globals,
    )
