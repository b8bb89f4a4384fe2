"""greedygp: sparse GP regression (DTC) with greedy maximum-error active-set selection.

The estimator API::

    import greedygp
    model = greedygp.SparseGPRegressor(n_active=1000, criterion="me").fit(X, y)
    mean, std = model.predict(X_test, return_std=True)
    model.save("model.ggp")
    same = greedygp.load("model.ggp")
"""

__version__ = "0.1.0"

from .base import load, stack_outputs  # noqa: E402
from .criteria import CRITERIA  # noqa: E402
from .estimator import SparseGPRegressor  # noqa: E402
from .exact import ExactGPRegressor  # noqa: E402
from .fitc import FITCRegressor  # noqa: E402
from .model_file import ModelFileError  # noqa: E402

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

