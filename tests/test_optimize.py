"""The shared optimiser path: the guard, the acceptance rule and the bounds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from greedygp._optimize import (
    LOG_2PI,
    LOG_LENGTHSCALE_BOUNDS,
    LOG_NOISE_VAR_BOUNDS,
    LOG_SIGNAL_VAR_BOUNDS,
    guarded,
    hyperparameter_bounds,
    minimize_lbfgsb,
)


def quadratic(theta: np.ndarray) -> tuple[float, np.ndarray]:
    """``f = |theta - 1|^2`` with its gradient; minimum 0 at ones."""
    r = theta - 1.0
    return float(r @ r), 2.0 * r


def test_log_2pi_is_the_gaussian_constant():
    assert LOG_2PI == pytest.approx(math.log(2.0 * math.pi), rel=1e-15)


def test_bounds_layout_and_values():
    bounds = hyperparameter_bounds(3)
    assert len(bounds) == 5
    assert bounds[:3] == [LOG_LENGTHSCALE_BOUNDS] * 3
    assert bounds[3] == LOG_SIGNAL_VAR_BOUNDS
    assert bounds[4] == LOG_NOISE_VAR_BOUNDS
    # a standardised target has variance 1: the noise bound is a loose backstop
    assert math.exp(LOG_NOISE_VAR_BOUNDS[1]) == pytest.approx(1e2)
    assert math.exp(LOG_NOISE_VAR_BOUNDS[0]) == pytest.approx(1e-7)
    for low, high in bounds:
        assert low < high


@pytest.mark.parametrize("bad", [0, -1, 2.5])
def test_bounds_reject_bad_dimension(bad):
    with pytest.raises(ValueError, match="n_features"):
        hyperparameter_bounds(bad)


def test_guard_passes_good_values_through():
    theta = np.array([0.5, 2.0])
    value, grad = guarded(quadratic)(theta)
    expected_value, expected_grad = quadratic(theta)
    assert value == expected_value
    np.testing.assert_array_equal(grad, expected_grad)


def test_guard_turns_linalg_error_into_inf():
    def failing(theta):
        raise np.linalg.LinAlgError("not positive definite")

    value, grad = guarded(failing)(np.ones(3))
    assert value == math.inf
    np.testing.assert_array_equal(grad, np.zeros(3))


@pytest.mark.parametrize(
    "value, grad",
    [(math.nan, np.ones(2)), (math.inf, np.ones(2)), (1.0, np.array([1.0, np.nan]))],
)
def test_guard_turns_non_finite_into_inf(value, grad):
    out_value, out_grad = guarded(lambda theta: (value, grad))(np.ones(2))
    assert out_value == math.inf
    np.testing.assert_array_equal(out_grad, np.zeros(2))


def test_guard_lets_other_errors_through():
    def broken(theta):
        raise ValueError("a bug, not a degenerate point")

    with pytest.raises(ValueError, match="a bug"):
        guarded(broken)(np.ones(2))


def test_minimize_finds_the_quadratic_minimum_and_accepts():
    result, accepted = minimize_lbfgsb(
        quadratic, np.zeros(3), max_iter=50, bounds=[(-5.0, 5.0)] * 3
    )
    assert accepted
    np.testing.assert_allclose(result.x, np.ones(3), atol=1e-6)


def test_minimize_respects_bounds():
    result, accepted = minimize_lbfgsb(
        quadratic, np.zeros(2), max_iter=50, bounds=[(-1.0, 0.5), (None, None)]
    )
    assert accepted
    np.testing.assert_allclose(result.x, [0.5, 1.0], atol=1e-6)


def test_minimize_rejects_a_start_that_is_already_optimal():
    # no value strictly below the start exists: not accepted
    result, accepted = minimize_lbfgsb(quadratic, np.ones(2), max_iter=10, bounds=[(-5, 5)] * 2)
    assert not accepted
    assert result.fun == 0.0


def test_minimize_rejects_when_the_given_start_value_is_lower():
    # the caller's start value is the reference of the acceptance rule
    _, accepted = minimize_lbfgsb(
        quadratic, np.zeros(2), max_iter=10, bounds=[(-5, 5)] * 2, start_value=-1.0
    )
    assert not accepted


def test_minimize_rejects_a_non_finite_result():
    def always_failing(theta):
        raise np.linalg.LinAlgError("degenerate everywhere")

    result, accepted = minimize_lbfgsb(
        always_failing, np.zeros(2), max_iter=10, bounds=[(-5, 5)] * 2
    )
    assert not accepted
    assert result.fun == math.inf


def test_minimize_accepts_a_finite_value_below_an_infinite_start():
    def fails_at_zero(theta):
        if np.all(theta == 0.0):
            raise np.linalg.LinAlgError("degenerate start")
        return quadratic(theta)

    # the start is outside the bounds, so L-BFGS-B starts at the clipped point
    result, accepted = minimize_lbfgsb(
        fails_at_zero, np.zeros(2), max_iter=50, bounds=[(0.2, 5.0)] * 2
    )
    assert accepted
    np.testing.assert_allclose(result.x, np.ones(2), atol=1e-6)


def test_minimize_does_not_evaluate_the_start_twice():
    calls: list[np.ndarray] = []

    def counted(theta):
        calls.append(theta.copy())
        return quadratic(theta)

    result, _ = minimize_lbfgsb(counted, np.zeros(2), max_iter=20, bounds=[(-5, 5)] * 2)
    assert len(calls) == result.nfev
    assert sum(np.array_equal(c, np.zeros(2)) for c in calls) == 1


def test_minimize_honours_max_fun_and_callback():
    iterates: list[np.ndarray] = []
    result, _ = minimize_lbfgsb(
        lambda t: (float(np.sum(np.cosh(t))), np.sinh(t)),
        np.full(4, 3.0),
        max_iter=100,
        max_fun=3,
        bounds=[(None, None)] * 4,
        callback=iterates.append,
    )
    assert result.nfev <= 4  # SciPy may finish the evaluation it started
    assert len(iterates) == result.nit


def test_minimize_rejects_mismatched_bounds():
    with pytest.raises(ValueError, match="bounds"):
        minimize_lbfgsb(quadratic, np.zeros(3), max_iter=5, bounds=[(-1, 1)] * 2)


def rosenbrock(theta: np.ndarray) -> tuple[float, np.ndarray]:
    """SciPy's Rosenbrock function with its gradient; minimum 0 at ones."""
    from scipy.optimize import rosen, rosen_der

    return float(rosen(theta)), rosen_der(theta)


def failing_from(first_failure: int, only_once: bool):
    """Rosenbrock whose evaluation number ``first_failure`` (1-based) raises LinAlgError,
    and every later one too unless ``only_once``; the finite values it returned."""
    values: list[float] = []
    calls = [0]

    def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
        calls[0] += 1
        if calls[0] == first_failure or (calls[0] > first_failure and not only_once):
            raise np.linalg.LinAlgError("degenerate trial point")
        value, grad = rosenbrock(theta)
        values.append(value)
        return value, grad

    return objective, values


@pytest.mark.parametrize("first_failure", [6, 9, 13])
def test_minimize_keeps_the_best_point_when_every_later_evaluation_fails(first_failure):
    """SciPy returns x = the last good iterate but fun = inf (the failed trial's value):
    the acceptance rule, read off fun, threw away every step taken before the failure
    and the caller kept its start (checked: accepted was False on the old code)."""
    objective, values = failing_from(first_failure, only_once=False)
    result, accepted = minimize_lbfgsb(
        objective, np.array([-1.2, 1.0]), max_iter=50, bounds=[(-10.0, 10.0)] * 2
    )
    assert accepted
    assert result.fun == min(values) < values[0]
    assert rosenbrock(result.x)[0] == result.fun
    assert result.n_failed >= 1


@pytest.mark.parametrize("first_failure", [4, 6])
def test_minimize_backs_off_from_one_failed_trial_instead_of_stopping(first_failure):
    """An (inf, 0) trial made SciPy's line search stop at once, reporting convergence
    (at Rosenbrock values 24.2 and 4.7 on the old code); a finite penalty makes it back
    off and go on to the minimum."""
    objective, _ = failing_from(first_failure, only_once=True)
    result, accepted = minimize_lbfgsb(
        objective, np.array([-1.2, 1.0]), max_iter=200, bounds=[(-10.0, 10.0)] * 2
    )
    assert accepted and result.n_failed == 1
    assert result.fun < 1e-8
    np.testing.assert_allclose(result.x, np.ones(2), atol=1e-3)


def test_minimize_returns_the_values_of_the_function_not_the_penalty():
    # a region where every evaluation fails, across the path to the minimum: the
    # result is a point evaluated for real, below the start
    def walled(theta):
        if -0.9 < theta[0] < -0.5:
            raise np.linalg.LinAlgError("degenerate region")
        return rosenbrock(theta)

    result, accepted = minimize_lbfgsb(
        walled, np.array([-1.2, 1.0]), max_iter=200, bounds=[(-10.0, 10.0)] * 2
    )
    assert accepted and result.n_failed > 0
    assert result.fun == rosenbrock(result.x)[0] < rosenbrock(np.array([-1.2, 1.0]))[0]
    assert not -0.9 < result.x[0] < -0.5
