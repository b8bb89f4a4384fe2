"""Fig. 3's comparison methods against obvious references on small problems."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.svm import NuSVR

from greedygp.base import standardize_columns
from greedygp.baselines import (
    LocalGPRegressor,
    NuSVRRegressor,
    RandomFourierRLS,
    subset_hyperparameters,
)
from greedygp.estimator import ExactGPRegressor
from greedygp.kernels import Hyperparameters

HYP = {"lengthscale": np.array([0.7, 1.3, 2.0]), "signal_var": 2.0, "noise_var": 0.05}


def _data(n=150, n_test=60, d=3, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-2, 2, size=(n, d)) * np.array([1.0, 2.0, 0.5])[:d]
    f = lambda A: np.sin(2 * A[:, 0]) + 0.5 * A[:, 1] * np.cos(A[:, -1]) + 3.0  # noqa: E731
    Xt = rng.uniform(-2, 2, size=(n_test, d)) * np.array([1.0, 2.0, 0.5])[:d]
    return X, f(X) + 0.1 * rng.standard_normal(n), Xt, f(Xt)


def _exact_mean(X, y, Xt, hyp):
    """The GP posterior mean with the prior mean mean(y), by a dense solve."""
    kern = Hyperparameters.from_values(hyp["lengthscale"], hyp["signal_var"], hyp["noise_var"],
                                       X.shape[1]).kernel()
    K = kern.evaluate(X, X) + hyp["noise_var"] * np.eye(X.shape[0])
    return y.mean() + kern.evaluate(Xt, X) @ np.linalg.solve(K, y - y.mean())


# --- nu-SVR -------------------------------------------------------------------------------


def test_nusvr_with_fixed_parameters_is_nusvr_on_standardised_data():
    X, y, Xt, _ = _data()
    ours = NuSVRRegressor(C=30.0, nu=0.4, gamma=0.2).fit(X, y)
    assert ours.cv_results_ is None and ours.params_ == {"C": 30.0, "nu": 0.4, "gamma": 0.2}
    # libsvm stops at tol = 1e-3, so its answer moves by ~1e-4 when y moves by one ulp:
    # standardise exactly as the wrapper documents (column mean and standard deviation)
    (mx, sx), (my, sy) = standardize_columns(X), standardize_columns(y[:, None])
    ref = NuSVR(kernel="rbf", C=30.0, nu=0.4, gamma=0.2).fit((X - mx) / sx, (y - my) / sy)
    np.testing.assert_allclose(ours.predict(Xt), my + sy * ref.predict((Xt - mx) / sx),
                               rtol=1e-10, atol=1e-10)


def test_nusvr_cross_validation_picks_the_best_grid_point():
    X, y, Xt, ft = _data(n=200)
    est = NuSVRRegressor(C_grid=(0.01, 100.0), nu_grid=(0.5,), gamma_factor_grid=(1.0,),
                         n_cv_samples=200, random_state=0).fit(X, y)
    # C = 0.01 leaves the model almost flat: CV must reject it
    assert est.params_["C"] == 100.0
    scores = est.cv_results_["mean_test_score"]
    assert scores[list(est.cv_results_["param_C"]).index(100.0)] == scores.max()
    assert np.mean((est.predict(Xt) - ft) ** 2) < 0.1 * np.var(ft)


def test_nusvr_rejects_bad_input():
    X, y, _, _ = _data(n=20)
    with pytest.raises(ValueError, match="one output column"):
        NuSVRRegressor(C=1.0, nu=0.5, gamma=1.0).fit(X, np.column_stack([y, y]))
    with pytest.raises(ValueError, match="cv"):
        NuSVRRegressor(cv=1).fit(X, y)
    with pytest.raises(ValueError, match="C_grid must be a sequence"):  # not "not iterable"
        NuSVRRegressor(C_grid=5.0).fit(X, y)


def test_nusvr_cross_validation_on_too_few_rows_says_how_to_avoid_it():
    X, y, Xt, _ = _data(n=20)
    # scikit-learn's "Cannot have number of splits n_splits=3 greater than the number of
    # samples: n_samples=2" named neither n_cv_samples nor the way out
    message = (r"cross-validation in 3 folds needs at least 3 rows, got 2 "
               r"\(min\(n_cv_samples, n\)\); give C, nu and gamma")
    with pytest.raises(ValueError, match=message):
        NuSVRRegressor().fit(X[:2], y[:2])
    with pytest.raises(ValueError, match=message):
        NuSVRRegressor(n_cv_samples=2).fit(X, y)
    # with every parameter given there is no search, and two rows fit
    assert NuSVRRegressor(C=1.0, nu=0.5, gamma=0.5).fit(X[:2], y[:2]).predict(Xt).shape == (60,)


@pytest.mark.parametrize(
    "make",
    [
        lambda: NuSVRRegressor(C=1.0, nu=0.5, gamma=1.0),
        lambda: RandomFourierRLS(n_features=10, **HYP),
        lambda: LocalGPRegressor(**HYP),
    ],
    ids=["nusvr", "rfrls", "lgp"],
)
def test_baselines_refuse_string_targets(make):
    """y of strings: a clear error at validation, not a ufunc error from deep in fit."""
    X, y, _, _ = _data(n=20)
    with pytest.raises(ValueError, match="y must hold real numbers"):
        make().fit(X, y.astype(str))


# --- RFRLS --------------------------------------------------------------------------------


def test_rfrls_is_the_gp_mean_of_its_feature_kernel():
    """The RLS solve against a dense GP with the kernel z(x)^T z(x')."""
    X, y, Xt, _ = _data()
    for D in (64, 400):  # the primal (D < n) and the dual (D > n) solve
        est = RandomFourierRLS(n_features=D, random_state=0, **HYP).fit(X, y)
        Z, Zt = est._features(X), est._features(Xt)
        K = Z @ Z.T + HYP["noise_var"] * np.eye(X.shape[0])
        ref = y.mean() + Zt @ Z.T @ np.linalg.solve(K, y - y.mean())
        np.testing.assert_allclose(est.predict(Xt), ref, rtol=1e-8, atol=1e-8)


def test_rfrls_converges_to_the_exact_gp_as_features_grow():
    X, y, Xt, _ = _data()
    exact = _exact_mean(X, y, Xt, HYP)
    # the reference itself agrees with the library's exact GP
    gp = ExactGPRegressor(optimizer=None, **HYP).fit(X, y)
    np.testing.assert_allclose(gp.predict(Xt), exact, rtol=1e-8, atol=1e-8)
    errors = []
    for D in (20, 200, 2000, 20000):
        # average over seeds so the Monte Carlo error, not one draw, is compared
        err = [np.sqrt(np.mean((RandomFourierRLS(D, random_state=s, **HYP).fit(X, y)
                                .predict(Xt) - exact) ** 2)) for s in range(3)]
        errors.append(np.mean(err))
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors
    # O(D^-1/2): 1000x the features at least 10x smaller error (with slack)
    assert errors[-1] < errors[0] / 10
    assert errors[-1] < 0.03 * np.std(exact)


def test_rfrls_learns_hyperparameters_on_a_subset_and_checks_input():
    X, y, Xt, ft = _data(n=200)
    est = RandomFourierRLS(n_features=400, n_subset=120, random_state=1).fit(X, y)
    assert set(est.hyperparameters_) == {"lengthscale", "signal_var", "noise_var"}
    assert np.mean((est.predict(Xt) - ft) ** 2) < 0.1 * np.var(ft)
    with pytest.raises(ValueError, match="even"):
        RandomFourierRLS(n_features=7, **HYP).fit(X, y)
    with pytest.raises(ValueError, match="all of lengthscale"):
        RandomFourierRLS(lengthscale=1.0).fit(X, y)


def test_subset_hyperparameters_are_in_data_units():
    """Scaling X and y scales the learned length scales and variances alike."""
    X, y, _, _ = _data(n=100)
    h1 = subset_hyperparameters(X, y, random_state=0)
    h2 = subset_hyperparameters(10.0 * X, 3.0 * y, random_state=0)
    np.testing.assert_allclose(h2["lengthscale"], 10.0 * h1["lengthscale"], rtol=1e-4)
    np.testing.assert_allclose(h2["signal_var"], 9.0 * h1["signal_var"], rtol=1e-4)
    np.testing.assert_allclose(h2["noise_var"], 9.0 * h1["noise_var"], rtol=1e-4)


# --- LGP ----------------------------------------------------------------------------------


def test_lgp_with_one_local_model_is_the_exact_gp():
    X, y, Xt, _ = _data()
    est = LocalGPRegressor(generation_threshold=0.0, max_local_size=len(X), **HYP).fit(X, y)
    assert est.local_sizes_.tolist() == [len(X)]
    np.testing.assert_allclose(est.centers_[0], X.mean(0), rtol=1e-10)
    np.testing.assert_allclose(est.predict(Xt), _exact_mean(X, y, Xt, HYP), rtol=1e-8,
                               atol=1e-8)


def test_lgp_partition_respects_threshold_and_size_limit():
    X, y, Xt, ft = _data(n=300)
    est = LocalGPRegressor(generation_threshold=0.6, max_local_size=40, **HYP).fit(X, y)
    assert est.local_sizes_.sum() == len(X) and est.local_sizes_.max() <= 40
    assert len(est.local_sizes_) >= len(X) // 40
    # a higher threshold makes more, smaller models
    finer = LocalGPRegressor(generation_threshold=0.95, max_local_size=40, **HYP).fit(X, y)
    assert len(finer.local_sizes_) > len(est.local_sizes_)
    # the weighted local prediction is still a good regressor here
    assert np.mean((est.predict(Xt) - ft) ** 2) < 0.1 * np.var(ft)


def test_lgp_prediction_is_the_weighted_average_of_the_nearest_models():
    X, y, Xt, _ = _data(n=120)
    est = LocalGPRegressor(generation_threshold=0.8, max_local_size=30, n_predict_models=2,
                           **HYP).fit(X, y)
    kern = est._kernel
    x = Xt[:1]
    w = np.exp(-0.5 * np.sum(((x - est.centers_) / HYP["lengthscale"]) ** 2, axis=1))
    top = np.argsort(-w)[:2]
    mus = [kern.evaluate(x, est._local_inputs[k] * kern.lengthscale) @ est._local_alpha[k]
           for k in top]
    ref = est.y_mean_ + sum(w[k] * mu for k, mu in zip(top, mus, strict=True)) / w[top].sum()
    np.testing.assert_allclose(est.predict(x), ref, rtol=1e-10)


def test_lgp_weights_do_not_depend_on_an_input_offset():
    """LGP works on the raw inputs; the weights' ||z - c||^2 by |z|^2 + |c|^2 - 2 z c
    cancelled to O(1) errors for inputs 1e8 from the origin, which moved the prediction
    by 0.11 (the exact GP on the same data moves by 5e-9, the rounding of X itself)."""
    X, y, Xt, _ = _data(n=200)
    est = LocalGPRegressor(generation_threshold=0.5, max_local_size=40, **HYP)
    near = est.fit(X, y).predict(Xt)
    for offset in (1e4, 1e8):
        shifted = est.fit(X + offset, y).predict(Xt + offset)
        np.testing.assert_allclose(shifted, near, rtol=0, atol=1e-14 * offset)


def test_lgp_rejects_bad_parameters():
    X, y, _, _ = _data(n=20)
    with pytest.raises(ValueError, match="generation_threshold"):
        LocalGPRegressor(generation_threshold=1.5, **HYP).fit(X, y)
    for bad in ("0.5", None, True):  # a TypeError deep in the partition before
        with pytest.raises(ValueError, match="generation_threshold"):
            LocalGPRegressor(generation_threshold=bad, **HYP).fit(X, y)
    with pytest.raises(ValueError, match="max_local_size"):
        LocalGPRegressor(max_local_size=0, **HYP).fit(X, y)


# --- the Fig. 3 driver's shared hyperparameters --------------------------------------------


def _fig3_module():
    from benchmark_scripts import load_benchmark

    return load_benchmark("paper_fig3")


def test_fig3_hyperparameters_come_from_x_hyper_and_are_cached(tmp_path):
    from greedygp.datasets import Dataset

    fig3 = _fig3_module()
    X, y, Xt, ft = _data(n=120)
    Y, Yt = np.column_stack([y, -y]), np.column_stack([ft, -ft])
    ds = Dataset("toy", X, Y, Xt, Yt, X_hyper=X[:50], Y_hyper=Y[:50])
    cache = tmp_path / "hyp.json"
    hyp, seconds = fig3.shared_hyperparameters(ds, 1, cache, n_subset=80, seed=0)
    ref = subset_hyperparameters(X[:50], -y[:50], random_state=0)
    np.testing.assert_allclose(hyp["lengthscale"], ref["lengthscale"])
    assert hyp["noise_var"] == pytest.approx(ref["noise_var"]) and seconds > 0
    # the second call reads the cache (same values, same recorded time)
    assert fig3.shared_hyperparameters(ds, 1, cache, n_subset=80, seed=0)[1] == seconds
    # without X_hyper: the random rows ExactGPRegressor(n_subset, seed) would use
    plain = Dataset("plain", X, Y, Xt, Yt)
    hyp2, _ = fig3.shared_hyperparameters(plain, 0, cache, n_subset=80, seed=3)
    rows = np.sort(np.random.default_rng(3).choice(120, 80, replace=False))
    exact = ExactGPRegressor(optimize_max_samples=80, random_state=3, max_iter=0)
    np.testing.assert_array_equal(exact.fit(X, y).subset_, rows)
    ref2 = subset_hyperparameters(X[rows], y[rows], random_state=3)
    np.testing.assert_allclose(hyp2["lengthscale"], ref2["lengthscale"])


# --- scikit-learn's estimator checks --------------------------------------------------------
from sklearn.utils.estimator_checks import parametrize_with_checks  # noqa: E402

_HYP = {"lengthscale": 1.0, "signal_var": 1.0, "noise_var": 0.1}


@parametrize_with_checks(
    [
        NuSVRRegressor(C=1.0, nu=0.5, gamma=0.5),
        RandomFourierRLS(n_features=200, n_subset=100, random_state=0),
        LocalGPRegressor(max_local_size=20, **_HYP),
    ]
)
def test_baselines_pass_the_sklearn_estimator_checks(estimator, check):
    # check_supervised_y_2d failed before y (n, 1) was accepted with a DataConversionWarning
    check(estimator)


# --- a fit that fails or is interrupted leaves no half-updated model --------------------------


@pytest.mark.parametrize(
    "make, step, calls",
    [
        # the inputs' standardisation done, the target's interrupted
        (lambda: NuSVRRegressor(C=1.0, nu=0.5, gamma=0.5),
         "greedygp.baselines.standardize_columns", 1),
        (lambda: RandomFourierRLS(n_features=40, random_state=0, **HYP),
         "greedygp.baselines.jittered_cholesky", 0),
        (lambda: LocalGPRegressor(max_local_size=30, **HYP),
         "greedygp.baselines.jittered_cholesky", 0),
    ],
    ids=["nusvr", "rfrls", "lgp"],
)
def test_an_interrupted_refit_leaves_the_baseline_unfitted(monkeypatch, make, step, calls):
    """fit replaces its fitted attributes one after another: a refit interrupted after
    the new standardisation, frequencies or kernel predicted with the old model and the
    new half (here on 3x the inputs and 2y + 5: nu-SVR off by up to 9.8 and RFRLS by 5.9,
    silently, for targets of standard deviation 1.7-1.9; LGP died with an IndexError)."""
    import importlib

    from sklearn.exceptions import NotFittedError

    X, y, Xt, _ = _data(n=80)
    est = make().fit(X, y)
    est.predict(Xt)
    module, name = step.rsplit(".", 1)
    real = getattr(importlib.import_module(module), name)
    done = []

    def interrupt(*args, **kwargs):
        if len(done) == calls:
            raise KeyboardInterrupt
        done.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(step, interrupt)
    with pytest.raises(KeyboardInterrupt):
        est.fit(3.0 * X, 2.0 * y + 5.0)
    with pytest.raises(NotFittedError):
        est.predict(3.0 * Xt)
    monkeypatch.undo()
    np.testing.assert_allclose(est.fit(X, y).predict(Xt), make().fit(X, y).predict(Xt),
                               rtol=1e-12)


@pytest.mark.parametrize("cls", [RandomFourierRLS, LocalGPRegressor], ids=["rfrls", "lgp"])
def test_a_failed_refit_with_other_columns_leaves_the_baseline_unfitted(cls):
    """A refit on 2 columns with 3 length scales failed after recording n_features_in_ = 2:
    predict then took 2 columns and died in numpy ('matmul: Input operand 1 has a
    mismatch', 'operands could not be broadcast') instead of saying it is not fitted."""
    from sklearn.exceptions import NotFittedError

    X, y, Xt, _ = _data(n=60)
    est = cls(**HYP).fit(X, y)
    with pytest.raises(ValueError, match="lengthscale must be a scalar or have 2 entries"):
        est.fit(X[:, :2], y)
    for columns in (2, 3):
        with pytest.raises(NotFittedError):
            est.predict(Xt[:, :columns])


def test_fig3_hyperparameter_cache_is_not_reused_for_other_rows_or_settings(tmp_path):
    # --n-train keeps the data set's name, and the cache is keyed by name/DoF: a run on
    # fewer rows, another subset size or seed in the same --out reused the entry
    from greedygp.datasets import Dataset

    fig3 = _fig3_module()
    X, y, Xt, ft = _data(n=120)
    Y, Yt = np.column_stack([y, -y]), np.column_stack([ft, -ft])
    cache = tmp_path / "hyp.json"
    full = Dataset("plain", X, Y, Xt, Yt)
    first, seconds = fig3.shared_hyperparameters(full, 0, cache, n_subset=80, seed=3)
    assert fig3.shared_hyperparameters(full, 0, cache, n_subset=80, seed=3)[1] == seconds
    fewer = Dataset("plain", X[:90], Y[:90], Xt, Yt)
    rows = np.sort(np.random.default_rng(3).choice(90, 80, replace=False))
    ref = subset_hyperparameters(X[:90][rows], y[:90][rows], random_state=3)
    hyp, _ = fig3.shared_hyperparameters(fewer, 0, cache, n_subset=80, seed=3)
    np.testing.assert_allclose(hyp["lengthscale"], ref["lengthscale"])
    assert not np.allclose(hyp["lengthscale"], first["lengthscale"])
    for n_subset, seed in [(60, 3), (80, 4)]:
        entry = fig3.shared_hyperparameters(full, 0, cache, n_subset=n_subset, seed=seed)
        assert entry[1] != seconds  # recomputed, not the cached entry
