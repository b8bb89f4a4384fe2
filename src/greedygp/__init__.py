"""greedygp: sparse GP regression (DTC) with greedy maximum-error active-set selection."""

__version__ = "0.1.0"
