"""Shared estimator pieces: initial hyperparameters in the caller's units."""

import numpy as np
import pytest
from reference import smooth_problem
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel

import greedygp
from greedygp import ExactGPRegressor, SparseGPRegressor
from greedygp.base import initial_hyperparameters


def test_initial_hyperparameters_convert_units():
    x_scale = np.array([2.0, 4.0])
    hyp = initial_hyperparameters(
        [1.0, 2.0], 9.0, [18.0, 0.5], x_scale, 3.0, output=0, n_outputs=2, default_noise=0.5
    )
    np.testing.assert_allclose(hyp.lengthscale, [0.5, 0.5])
    np.testing.assert_allclose([hyp.signal_var, hyp.noise_var], [1.0, 2.0])
    default = initial_hyperparameters(None, None, None, x_scale, 3.0, default_noise=0.25)
    np.testing.assert_allclose(default.lengthscale, np.sqrt(2))
    np.testing.assert_allclose([default.signal_var, default.noise_var], [1.0, 0.25])
    with pytest.raises(ValueError, match="one entry per output"):
        initial_hyperparameters(None, None, [1, 2, 3], x_scale, 1.0, n_outputs=2, default_noise=0.1)


def test_exact_and_sparse_read_hyperparameters_in_the_same_units():
    X, y = smooth_problem(80)
    X = X * np.array([3.0, 0.5, 2.0])
    y = 4.0 * y + 1.0
    params = dict(lengthscale=np.array([2.0, 0.6, 1.5]), signal_var=20.0, noise_var=0.5)
    exact = ExactGPRegressor(optimizer=None, **params).fit(X, y)
    sparse = SparseGPRegressor(n_active=1000, n_em_iter=0, **params).fit(X, y)
    np.testing.assert_allclose(exact.predict(X[:10]), sparse.predict(X[:10]), rtol=1e-8)
    y_std = y.std()
    peer = GaussianProcessRegressor(
        ConstantKernel(20.0 / y_std**2, "fixed") * RBF(params["lengthscale"], "fixed"),
        alpha=0.5 / y_std**2,
        optimizer=None,
        normalize_y=True,
    ).fit(X, y)
    np.testing.assert_allclose(exact.predict(X[:10]), peer.predict(X[:10]), rtol=1e-8)


def _toy(n: int = 120, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 3))
    Y = np.column_stack([np.sin(X[:, 0]), X[:, 1] * X[:, 2], np.cos(X.sum(axis=1))])
    return X, Y + 0.05 * rng.normal(size=Y.shape)


@pytest.mark.parametrize("cls", [greedygp.SparseGPRegressor, greedygp.FITCRegressor])
def test_stack_outputs_predicts_as_the_single_output_models(cls, tmp_path):
    X, Y = _toy()
    params = {"n_active": 15} if cls is greedygp.SparseGPRegressor else {"n_active": 10}
    singles = [cls(**params, random_state=j).fit(X, Y[:, j]) for j in range(3)]
    stacked = greedygp.stack_outputs(singles)
    Xt = _toy(30, seed=1)[0]
    mean, std = stacked.predict(Xt, return_std=True)
    assert mean.shape == std.shape == (30, 3)
    for j, single in enumerate(singles):
        m_j, s_j = single.predict(Xt, return_std=True)
        np.testing.assert_array_equal(mean[:, j], m_j)
        np.testing.assert_array_equal(std[:, j], s_j)
    # the stacked model keeps per-output fit metadata and survives its file
    if cls is greedygp.SparseGPRegressor:
        assert [len(a) for a in stacked.active_set_] == [15, 15, 15]
        assert stacked.fit_time_ == [s.fit_time_[0] for s in singles]
    stacked.save(tmp_path / "stacked.ggp")
    np.testing.assert_array_equal(greedygp.load(tmp_path / "stacked.ggp").predict(Xt), mean)


def test_stack_outputs_rejects_models_of_other_inputs_or_classes():
    X, Y = _toy()
    a = greedygp.SparseGPRegressor(n_active=10).fit(X, Y[:, 0])
    b = greedygp.SparseGPRegressor(n_active=10).fit(X[:-1], Y[:-1, 1])
    with pytest.raises(ValueError, match="standardise their inputs differently"):
        greedygp.stack_outputs([a, b])
    c = greedygp.FITCRegressor(n_active=5).fit(X, Y[:, 1])
    with pytest.raises(ValueError, match="cannot stack"):
        greedygp.stack_outputs([a, c])
    with pytest.raises(ValueError, match="at least one"):
        greedygp.stack_outputs([])
    # the joined model predicted, but its save() failed: one kernel per model file
    d = greedygp.SparseGPRegressor(n_active=10, kernel="matern52").fit(X, Y[:, 1])
    with pytest.raises(ValueError, match=r"different kernels \(matern52, se\)"):
        greedygp.stack_outputs([a, d])


class NamedColumns:
    """The two things fit reads from a DataFrame-like y: its values and ``columns``."""

    def __init__(self, values: np.ndarray, columns: list[str]):
        self.values, self.columns = values, columns
        self.shape, self.ndim = values.shape, values.ndim

    def __array__(self, dtype=None, copy=None):
        return self.values if dtype is None else self.values.astype(dtype)

    def __len__(self) -> int:
        return len(self.values)


def test_target_names_are_kept_through_the_model_file(tmp_path):
    X, Y = _toy()
    model = greedygp.SparseGPRegressor(n_active=10, n_em_iter=0)
    model.fit(X, NamedColumns(Y, ["tau1", "tau2", "tau3"]))
    assert list(model.target_names_) == ["tau1", "tau2", "tau3"]
    model.save(tmp_path / "m.ggp")
    assert list(greedygp.load(tmp_path / "m.ggp").target_names_) == ["tau1", "tau2", "tau3"]
    model.fit(X, Y)  # a refit without names forgets the old ones
    assert not hasattr(model, "target_names_")
    model.save(tmp_path / "plain.ggp")
    assert not hasattr(greedygp.load(tmp_path / "plain.ggp"), "target_names_")


# ---------------------------------------------------------------- random_state
ESTIMATORS = {
    "dtc": lambda rs: SparseGPRegressor(n_active=12, n_em_iter=1, criterion="random",
                                        random_state=rs),
    "fitc": lambda rs: greedygp.FITCRegressor(n_active=6, n_steps=3, random_state=rs),
    "exact": lambda rs: ExactGPRegressor(optimize_max_samples=30, max_iter=3, random_state=rs),
}


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_random_state_takes_what_scikit_learn_takes_and_a_generator(name):
    X, y = smooth_problem(60)
    make = ESTIMATORS[name]
    Xt = X[:5]
    seeded = make(7).fit(X, y).predict(Xt)
    np.testing.assert_array_equal(make(7).fit(X, y).predict(Xt), seeded)  # an int repeats
    # RandomState and Generator: the same seed gives the same fit; the instance advances
    for factory in (np.random.RandomState, np.random.default_rng):
        first = make(factory(3)).fit(X, y).predict(Xt)
        np.testing.assert_array_equal(make(factory(3)).fit(X, y).predict(Xt), first)
        model = make(factory(3))
        again = model.fit(X, y).predict(Xt)
        np.testing.assert_array_equal(again, first)
        assert not np.array_equal(model.fit(X, y).predict(Xt), first)  # drawn on, not reset
    assert np.isfinite(make(None).fit(X, y).predict(Xt)).all()
    with pytest.raises(ValueError, match="'random_state' parameter"):
        make("seven").fit(X, y)


def test_random_generator_and_seed_follow_scikit_learn():
    from sklearn.utils import check_random_state

    from greedygp.base import random_generator, random_seed

    assert random_seed(5) == int(check_random_state(5).randint(2**31 - 1))
    gen = np.random.default_rng(1)
    assert random_generator(gen) is gen
    expected = int(np.random.default_rng(1).integers(2**31 - 1))
    assert random_seed(np.random.default_rng(1)) == expected
    a, b = np.random.RandomState(2), np.random.RandomState(2)
    assert random_generator(a).random() == random_generator(b).random()
    assert random_generator(a).random() != random_generator(np.random.RandomState(2)).random()
    np.testing.assert_array_equal(random_generator(4).random(3), np.random.default_rng(4).random(3))
    with pytest.raises(ValueError, match="random_state must be"):
        random_generator(True)


# -------------------------------------------------------- one callback payload
def test_every_estimator_reports_progress_with_the_same_type():
    from greedygp.em import Progress

    X, y = smooth_problem(50)
    for name, make in ESTIMATORS.items():
        events = []
        model = make(0)
        model.set_params(callback=events.append)
        model.fit(X, y)
        assert events and all(isinstance(e, Progress) for e in events), name
        assert events[-1].stage == "done", name


def test_cli_info_reads_the_format_version_from_the_file(tmp_path, capsys):
    import json

    from greedygp.cli import main
    from greedygp.model_file import FORMAT_VERSION

    X, y = smooth_problem(40)
    SparseGPRegressor(n_active=8, n_em_iter=0).fit(X, y).save(tmp_path / "m.ggp")
    assert main(["info", str(tmp_path / "m.ggp"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["format_version"] == FORMAT_VERSION


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_one_metadata_and_restore_pair_keeps_the_fit_record(name, tmp_path):
    X, y = smooth_problem(50)
    model = ESTIMATORS[name](0).fit(X, np.column_stack([y, -y]))
    model.save(tmp_path / "m.ggp")
    back = greedygp.load(tmp_path / "m.ggp")
    assert type(back) is type(model)
    np.testing.assert_array_equal(back.n_iter_, model.n_iter_)
    assert back.fit_time_ == model.fit_time_
    assert back.nll_trace_ == getattr(model, "nll_trace_", [[], []])
    np.testing.assert_array_equal(back.log_marginal_likelihood_value_,
                                  model.log_marginal_likelihood_value_)
    assert back.hyperparameters_[1]["noise_var"] == model.hyperparameters_[1]["noise_var"]


def test_the_n_active_warning_points_at_the_caller():
    X = np.repeat(smooth_problem(10)[0], 3, axis=0)  # every row three times
    y = np.sin(X[:, 0])
    with pytest.warns(UserWarning, match="active points asked for") as record:
        SparseGPRegressor(n_active=30, n_em_iter=0, lengthscale=1.0).fit(X, y)
    assert record[0].filename == __file__


def test_the_n_active_warning_names_the_cap_when_n_active_exceeds_n():
    # n_active=500 on 30 rows said "only 10 of the 30 active points asked for"
    X = np.repeat(smooth_problem(10)[0], 3, axis=0)
    y = np.sin(X[:, 0])
    with pytest.warns(UserWarning, match=r"of the 30 training rows \(n_active=500 asks for all\)"):
        SparseGPRegressor(n_active=500, n_em_iter=0, lengthscale=1.0).fit(X, y)
