"""The Examples sections of the public docstrings run, and print what they say.

Each example fits a model of a few hundred rows (well under a second) and may
write model files, so it runs in a temporary directory.
"""

import doctest

import numpy as np
import pytest

import greedygp
import greedygp.realtime
from greedygp.base import load, stack_outputs

DOCUMENTED = {
    "SparseGPRegressor": greedygp.SparseGPRegressor,
    "FITCRegressor": greedygp.FITCRegressor,
    "ExactGPRegressor": greedygp.ExactGPRegressor,
    "load": load,
    "stack_outputs": stack_outputs,
    "RealtimePredictor": greedygp.realtime.RealtimePredictor,
}


@pytest.mark.parametrize("name", list(DOCUMENTED))
def test_docstring_examples_run(name, tmp_path, monkeypatch):
    if name == "RealtimePredictor" and not greedygp.realtime.is_available():
        pytest.skip("the C library greedygp_rt is not built here")
    obj = DOCUMENTED[name]
    assert "Examples\n    --------" in obj.__doc__, f"{name} has no Examples section"
    monkeypatch.chdir(tmp_path)
    parser = doctest.DocTestParser()
    test = parser.get_doctest(obj.__doc__, {"np": np}, name, None, 0)
    assert test.examples, f"{name}'s Examples section has no >>> lines"
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    runner.run(test)
    failed, attempted = runner.summarize(verbose=False)
    assert failed == 0, f"{failed} of {attempted} examples of {name} failed (output above)"
