"""greedygp: sparse GP regression (DTC) with greedy maximum-error active-set selection.

The estimator API::

    import greedygp
    model = greedygp.SparseGPRegressor(n_active=1000, criterion="me").fit(X, y)
    mean, std = model.predict(X_test, return_std=True)
    model.save("model.ggp")
    same = greedygp.load("model.ggp")
"""

from ._version import __version__
from .base import load, stack_outputs
from .criteria import CRITERIA
from .estimator import ExactGPRegressor, FITCRegressor, SparseGPRegressor
from .model_file import ModelFileError

__all__ = [
    "CRITERIA",
    "ExactGPRegressor",
    "FITCRegressor",
    "ModelFileError",
    "SparseGPRegressor",
    "__version__",
    "load",
    "stack_outputs",
]

