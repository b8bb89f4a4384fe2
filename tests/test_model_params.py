"""Model files keep every constructor parameter they can, exactly, and name the rest.

``greedygp.load`` restored only the scalar parameters: an array of initial length
scales, a NumPy integer ``n_active`` (as a grid search passes it), a ``RandomState``
were replaced by the defaults, so ``clone(greedygp.load(f)).fit(X, y)`` fitted
another model than refitting the saved estimator. These tests check, for every
estimator and every kind of parameter value, that ``get_params()`` of the loaded
estimator equals the saved one's (arrays with their dtype and shape) and that the
clone of the loaded estimator fits bitwise what a clone of the original fits; that
values a file cannot hold are named (``ParameterNotStoredWarning``, ``greedygp
info``), and that old files (only ``"params"``) still load.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.exceptions import ConvergenceWarning

import greedygp
from greedygp import ExactGPRegressor, FITCRegressor, SparseGPRegressor
from greedygp.cli import main
from greedygp.model_file import (
    PARAM_VALUES_KEY,
    PARAMS_NOT_STORED_KEY,
    ModelFileContents,
    ModelFileError,
    ParameterNotStoredWarning,
    decode_parameter,
    encode_parameter,
    read_model,
    write_model,
)


def problem(n: int = 40, k: int = 2) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    X = rng.uniform(-2, 2, size=(n, 2))
    Y = np.column_stack([np.sin(X[:, 0]) * (j + 1) + 0.3 * X[:, 1] for j in range(k)])
    return X, Y + 0.05 * rng.standard_normal(Y.shape)


def same(a: object, b: object) -> bool:
    """``a`` and ``b`` are the same value of the same type (arrays: dtype, shape, bits)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, np.generic):
        return np.asarray(a).dtype == np.asarray(b).dtype and (
            np.asarray(a).tobytes() == np.asarray(b).tobytes()
        )
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[key], b[key]) for key in a)
    if isinstance(a, np.random.RandomState):
        return same(a.get_state(legacy=False), b.get_state(legacy=False))
    if isinstance(a, np.random.Generator):
        return same(a.bit_generator.state, b.bit_generator.state)
    if isinstance(a, float) and np.isnan(a):
        return np.isnan(b)
    return a == b


def assert_same_params(loaded, original) -> None:
    got, want = loaded.get_params(deep=False), original.get_params(deep=False)
    assert got.keys() == want.keys()
    for name in want:
        assert same(got[name], want[name]), (name, got[name], want[name])


def assert_same_fit(a, b, X) -> None:
    """Two fitted estimators predict, and hold, the same model bit for bit."""
    mean_a, std_a = a.predict(X, return_std=True)
    mean_b, std_b = b.predict(X, return_std=True)
    assert mean_a.tobytes() == mean_b.tobytes() and std_a.tobytes() == std_b.tobytes()
    for pa, pb in zip(a.predictors_, b.predictors_, strict=True):
        assert pa.active_inputs.tobytes() == pb.active_inputs.tobytes()
        assert pa.hyperparameters.to_vector().tobytes() == pb.hyperparameters.to_vector().tobytes()
    assert getattr(a, "nll_trace_", None) == getattr(b, "nll_trace_", None)


# every kind of value a parameter can have; blas_threads=1 keeps each fit bitwise
# reproducible on any machine (docs: "With blas_threads set ...")
CASES = {
    "dtc-independent": lambda: SparseGPRegressor(
        n_active=np.int64(12),  # a NumPy integer (a grid search passes them): was dropped
        n_em_iter=np.int32(2),
        m_step_iter=3,
        lengthscale=np.array([1.5, 0.75], dtype=np.float32),  # array: dtype and shape kept
        signal_var=[1.0, np.float64(2.5)],  # a list, with a NumPy scalar in it
        noise_var=(0.1, 0.2),  # a tuple stays a tuple
        min_novelty=np.float32(0.25),
        kernel=np.str_("matern52"),  # a NumPy string
        random_state=np.random.RandomState(7),  # its state at save
        blas_threads=1,
    ),
    "dtc-shared": lambda: SparseGPRegressor(
        n_active=10,
        n_em_iter=2,
        m_step_iter=2,
        multi_output="shared",
        lengthscale=np.array([[1.0, 2.0]]).ravel(),  # float64 (d,)
        signal_var=np.array([1.0, 3.0]),
        noise_var=np.float64(0.05),
        random_state=np.random.default_rng(11),  # a Generator: its state at save
        blas_threads=1,
    ),
    "dtc-batch-restart": lambda: SparseGPRegressor(
        n_active=10,
        batch_size=np.uint8(4),
        n_em_iter=2,
        m_step_iter=2,
        em_schedule="restart",
        lengthscale=[np.float32(1.0), 2.0],
        optimize_max_samples=np.int16(30),
        random_state=np.random.Generator(np.random.Philox(5)),
        blas_threads=1,
    ),
    "fitc": lambda: FITCRegressor(
        n_active=np.int64(5),
        n_steps=np.int64(4),
        lengthscale=(1.0, 1.5),
        signal_var=np.array([2.0, 1.0], dtype=np.float32),
        noise_var=[0.1, np.float32(0.2)],
        optimize_inducing=np.bool_(True),
        random_state=np.random.RandomState(3),
        blas_threads=1,
    ),
    "exact": lambda: ExactGPRegressor(
        optimize_max_samples=np.int64(30),
        max_iter=np.int64(5),
        n_starts=np.int8(2),
        lengthscale=np.array([0.8, 1.2]).reshape(2, 1)[:, 0],  # a non-contiguous view
        noise_var=np.array([0.05, 0.1]),
        keep_factor=np.bool_(True),
        random_state=np.random.default_rng(np.random.SeedSequence(4)),
    ),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_load_restores_every_parameter_and_a_clone_refits_bitwise(case, tmp_path):
    X, Y = problem()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # tiny iteration caps
        model = CASES[case]().fit(X, Y)
        model.save(tmp_path / "m.ggp")
        with warnings.catch_warnings():
            warnings.simplefilter("error", ParameterNotStoredWarning)
            loaded = greedygp.load(tmp_path / "m.ggp")
        assert_same_params(loaded, model)
        # the generator's state is the one at save: so is the original's now, and a
        # clone of either copies it
        refit_loaded = clone(loaded).fit(X, Y)
        refit_original = clone(model).fit(X, Y)
    assert_same_fit(refit_loaded, refit_original, X)
    # and a loaded model saved again stores the same parameters
    loaded.save(tmp_path / "again.ggp")
    assert_same_params(greedygp.load(tmp_path / "again.ggp"), model)


def test_the_file_keeps_the_scalar_params_for_older_readers(tmp_path):
    X, Y = problem(k=1)
    model = SparseGPRegressor(
        n_active=np.int64(8), n_em_iter=1, lengthscale=np.array([1.0, 2.0]),
        min_novelty=np.float64(0.3), random_state=0,
    ).fit(X, Y[:, 0])
    model.save(tmp_path / "m.ggp")
    meta = read_model(tmp_path / "m.ggp").metadata
    # "params": what greedygp before "param_values" read; JSON's own types as before
    assert meta["params"]["random_state"] == 0 and meta["params"]["min_novelty"] == 0.3
    assert "n_active" not in meta["params"] and "lengthscale" not in meta["params"]
    # "param_values": what "params" does not hold exactly (np.float64 is a float)
    assert set(meta[PARAM_VALUES_KEY]) == {"n_active", "lengthscale", "min_novelty"}
    assert meta[PARAMS_NOT_STORED_KEY] == {}
    # a file written before "param_values": the scalars load, the rest are defaults
    contents = read_model(tmp_path / "m.ggp")
    del contents.metadata[PARAM_VALUES_KEY], contents.metadata[PARAMS_NOT_STORED_KEY]
    write_model(tmp_path / "old.ggp", contents)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        old = greedygp.load(tmp_path / "old.ggp")
    assert old.n_active == 1000 and old.lengthscale is None  # not in the old file
    assert old.min_novelty == 0.3 and old.random_state == 0
    np.testing.assert_array_equal(old.predict(X[:3]), model.predict(X[:3]))


def test_the_checked_in_old_files_still_load():
    # written by earlier greedygp versions (tests/data): only "params"
    from pathlib import Path

    for path in sorted((Path(__file__).parent / "data").glob("*.ggp")):
        try:
            model = greedygp.load(path)
        except ModelFileError:
            continue  # a fuzz seed that is meant to be refused
        assert model.get_params()


def test_values_a_file_cannot_hold_are_named_on_load_and_in_info(tmp_path, capsys):
    X, Y = problem(k=1)
    seen = []
    trend = lambda A: 0.1 * A[:, 1]  # noqa: E731
    model = SparseGPRegressor(
        n_active=8, n_em_iter=1, callback=seen.append, prior_mean=trend, random_state=0,
    ).fit(X, Y[:, 0])
    assert seen
    # save stores get_params(): set after the fit, so that the fit need not use them
    model.set_params(checkpoint=str(tmp_path / "log"), lengthscale=[1.0, np.inf])
    model.save(tmp_path / "m.ggp")
    meta = read_model(tmp_path / "m.ggp").metadata
    assert meta[PARAMS_NOT_STORED_KEY] == {
        "callback": "builtin_function_or_method", "prior_mean": "function", "checkpoint": "str"
    }
    # the callback is named; the checkpoint (never stored, by rule) and the prior mean
    # (the file says it is required; load takes it) are not
    with pytest.warns(ParameterNotStoredWarning, match=r"callback \(a builtin_function") as got:
        loaded = greedygp.load(tmp_path / "m.ggp", prior_mean=trend)
    assert len(got) == 1 and "checkpoint" not in str(got[0].message)
    assert "prior_mean" not in str(got[0].message) and got[0].filename == __file__
    assert loaded.callback is None and loaded.checkpoint is None and loaded.prior_mean is trend
    assert same(loaded.lengthscale, [1.0, np.inf])  # a non-finite float is stored too
    np.testing.assert_array_equal(loaded.predict(X[:3]), model.predict(X[:3]))
    capsys.readouterr()
    assert main(["info", str(tmp_path / "m.ggp")]) == 0
    text = capsys.readouterr().out
    assert "parameters not stored (greedygp.load sets them to their defaults): callback (a " in text
    assert "lengthscale=[1.0, inf]" in text
    assert main(["info", str(tmp_path / "m.ggp"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["params_not_stored"]["checkpoint"] == "str"
    assert info["param_values"] == {"lengthscale": "[1.0, inf]"}


def test_the_cli_does_not_store_its_progress_bars(tmp_path):
    X, Y = problem(k=1)
    table = tmp_path / "d.csv"
    np.savetxt(table, np.column_stack([X, Y]), delimiter=",", header="a,b,t", comments="")
    assert main(["fit", str(table), "--targets", "t", "-o", str(tmp_path / "m.ggp"),
                 "--n-active", "8", "--n-em-iter", "1", "-q"]) == 0
    assert read_model(tmp_path / "m.ggp").metadata[PARAMS_NOT_STORED_KEY] == {}
    with warnings.catch_warnings():
        warnings.simplefilter("error", ParameterNotStoredWarning)
        greedygp.load(tmp_path / "m.ggp")


@pytest.mark.parametrize(
    "value",
    [
        np.arange(6, dtype=">i4").reshape(2, 3),  # big-endian, 2-D
        np.zeros((0, 3)),
        np.array(2.5),  # 0-d array, not a scalar
        np.array([1 + 2j], dtype=np.complex64),
        np.array(["se", "matern52"]),
        np.array([True, False]),
        np.array(["2020-01-01"], dtype="datetime64[D]"),
        np.asfortranarray(np.arange(6.0).reshape(2, 3)),
        np.float16(0.1),
        np.longdouble(1) / 3,
        np.uint64(2**64 - 1),
        np.bool_(False),
        -0.0,
        float("nan"),
        float("-inf"),
        2**80,
        {"a": [1, (2.0, None)], "b": np.int8(-1)},
        [],
        (),
        np.random.RandomState(np.random.PCG64(2)),
        np.random.Generator(np.random.SFC64(1)),
        np.random.Generator(np.random.MT19937(1)),
        np.random.Generator(np.random.PCG64DXSM(1)),
    ],
    ids=repr,
)
def test_encode_parameter_round_trips_exactly(value):
    encoded = encode_parameter(value)
    back = decode_parameter(json.loads(json.dumps(encoded, allow_nan=False)))
    assert same(back, value)
    if isinstance(value, (np.random.RandomState, np.random.Generator)):
        draw = value.random if isinstance(value, np.random.Generator) else value.random_sample
        again = back.random if isinstance(back, np.random.Generator) else back.random_sample
        assert draw(5).tobytes() == again(5).tobytes()


@pytest.mark.parametrize(
    "value",
    [len, lambda: 0, np.array([object()]), np.zeros(2, dtype=[("a", "f8")]), {1: 2},
     np.ma.masked_array([1.0]), [[[[[[[[[1]]]]]]]]],  # 9 containers deep
     __import__("pathlib").Path("x")],
    ids=repr,
)
def test_values_that_cannot_be_stored_are_refused(value):
    with pytest.raises(TypeError):
        encode_parameter(value)


def test_the_deepest_value_stored_fits_the_metadata_depth_limit(tmp_path):
    # 8 containers of the deepest kind (a dict: three JSON levels each) around an array
    X, Y = problem(k=1)
    model = SparseGPRegressor(n_active=6, n_em_iter=0).fit(X, Y[:, 0])
    value: object = np.zeros((1, 1))
    for _ in range(8):
        value = {"a": value}
    model.set_params(lengthscale=value)
    model.save(tmp_path / "m.ggp")
    with warnings.catch_warnings():
        warnings.simplefilter("error", ParameterNotStoredWarning)
        assert same(greedygp.load(tmp_path / "m.ggp").lengthscale, value)
    model.set_params(lengthscale={"a": value})  # one more: named, not stored
    model.save(tmp_path / "m.ggp")
    with pytest.warns(ParameterNotStoredWarning, match=r"lengthscale \(a dict\)"):
        assert greedygp.load(tmp_path / "m.ggp").lengthscale is None


@pytest.mark.parametrize(
    ("encoded", "message"),
    [
        ({"type": "ndarray", "dtype": "<f8", "shape": [3], "data": "AAAA"}, "holds 3 bytes"),
        ({"type": "ndarray", "dtype": "|O", "shape": [1], "data": ""}, "cannot be stored"),
        ({"type": "ndarray", "dtype": "<f8", "shape": [-1], "data": ""}, "'shape'"),
        ({"type": "scalar", "dtype": 5, "data": ""}, "'dtype'"),
        ({"type": "float", "hex": "nope"}, "float"),
        ({"type": "generator", "state": {"type": "dict", "items": [["bit_generator", "X"]]}},
         "'state'"),
        ({"type": "random_state", "state": {"type": "dict", "items": [
            ["bit_generator", "MT19937"], ["state", 1]]}}, "random_state"),
        ({"type": "pickle"}, "unknown encoded type"),
        ([1, 2], "not an encoded value"),
    ],
)
def test_a_malformed_param_value_is_a_model_file_error(tmp_path, encoded, message):
    X, Y = problem(k=1)
    SparseGPRegressor(n_active=6, n_em_iter=0).fit(X, Y[:, 0]).save(tmp_path / "m.ggp")
    contents = read_model(tmp_path / "m.ggp")
    contents.metadata[PARAM_VALUES_KEY] = {"lengthscale": encoded}
    with pytest.raises(ModelFileError, match=rf"param_values\.lengthscale: .*{message}"):
        write_model(tmp_path / "bad.ggp", ModelFileContents(
            contents.x_mean, contents.x_scale, contents.outputs, contents.metadata))
    contents.metadata[PARAM_VALUES_KEY] = {}
    contents.metadata[PARAMS_NOT_STORED_KEY] = {"callback": 3}
    with pytest.raises(ModelFileError, match="params_not_stored"):
        write_model(tmp_path / "bad.ggp", contents)
