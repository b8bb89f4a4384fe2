"""Checks of caller-supplied arrays shared by the estimators and the C bindings."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["refuse_masked"]


def refuse_masked(**arrays: Any) -> None:
    """Raise ``TypeError`` for a masked array among ``arrays`` (name -> value).

    ``np.asarray`` (and so scikit-learn's validation) drops the mask: the values
    under it would be fitted, learned or predicted from as if measured.

    Raises
    ------
    TypeError
        Naming the argument and the two ways out (``filled`` or leaving the rows out).
    """
    for name, value in arrays.items():
        if isinstance(value, np.ma.MaskedArray):
            raise TypeError(
                f"{name} is a masked array: its mask would be dropped and the values under "
                f"it used as they are; pass {name}.filled(value) or leave out the masked rows"
            )
