"""The PR2 payload experiment (examples/pr2/payload.py): pieces and a tiny run.

Skipped when the optional ``robot`` extra (mujoco, example-robot-data) is absent.
"""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from pr2_available import require_pr2

require_pr2()
import mujoco  # noqa: E402

from examples.pr2.arm import build_arm, inverse_dynamics  # noqa: E402
from examples.pr2.payload import (  # noqa: E402
    main,
    recovery_time,
    sliding_rmse,
    with_payload,
)
from greedygp.realtime import is_available  # noqa: E402


@pytest.fixture(scope="module")
def arm():
    return build_arm()


def test_payload_adds_its_gravity_at_the_tool(arm):
    loaded = with_payload(arm, 1.5)
    assert loaded.model.body_mass[arm.tool_body] == pytest.approx(
        arm.model.body_mass[arm.tool_body] + 1.5
    )
    assert arm.model.body_mass[arm.tool_body] != loaded.model.body_mass[arm.tool_body]
    q = np.array([0.2, 0.3, -0.4, -1.2, 0.5, -0.6, 0.1])
    zero = np.zeros(7)
    extra = inverse_dynamics(loaded, q, zero, zero) - inverse_dynamics(arm, q, zero, zero)
    # a point mass at the tool site: J_p^T (0, 0, m g) more torque to hold the posture
    d = mujoco.MjData(arm.model)
    d.qpos[:] = q
    mujoco.mj_forward(arm.model, d)
    jac = np.zeros((3, 7))
    mujoco.mj_jacSite(arm.model, d, jac, None, arm.tool_site)
    g = -float(arm.model.opt.gravity[2])
    np.testing.assert_allclose(extra, jac.T @ np.array([0.0, 0.0, 1.5 * g]), atol=1e-6)
    with pytest.raises(ValueError, match="payload mass"):
        with_payload(arm, -1.0)


def test_sliding_rmse_and_recovery_time():
    t = np.arange(0, 3, 0.01)
    error = np.where(t < 1.5, 2.0, 0.5)
    rmse = sliding_rmse(t, error, 0.5)
    naive = [np.sqrt(np.mean(error[(t >= ti - 0.5) & (t <= ti)] ** 2)) for ti in t]
    np.testing.assert_allclose(rmse, naive)
    recovered = recovery_time(t, rmse, 0.6, 0.5)
    assert 1.9 < recovered < 2.1  # one window after the error dropped
    assert math.isnan(recovery_time(t, rmse, 0.1, 0.5))


@pytest.mark.skipif(
    not is_available(), reason="greedygp_rt C library not built: payload.py runs the C update"
)
def test_tiny_payload_run(tmp_path):
    main(["--tiny", "--laps", "1", "--shapes", "circle", "--out", str(tmp_path)])
    with open(tmp_path / "payload_rmse.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["controller"] for r in rows] == [
        "no_adaptation",
        "online",
        "online_growth",
        "refit",
        "issgpr",
    ]
    for r in rows:
        assert float(r["rmse_m"]) > 0 and math.isfinite(float(r["rmse_m"]))
    with open(tmp_path / "payload_latency.csv") as f:
        latency = list(csv.DictReader(f))
    by = {r["controller"]: r for r in latency}
    # the Python update is timed in the loop; the C update is fused into the predict
    assert float(by["no_adaptation"]["update_median_ms"]) < float(
        by["online_growth"]["update_median_ms"]
    )
    assert float(by["online"]["update_median_ms"]) < 0.1
    assert int(by["online"]["refreshes"]) > 0  # forgetting 0.998 < 1: the C model refreshed
    assert all(float(r["cpu_p99_ms"]) > 0 for r in latency)
    assert (tmp_path / "payload_rmse.png").stat().st_size > 0
    assert (tmp_path / "payload_rmse_over_time.csv").exists()


def test_a_model_of_another_example_is_refused(tmp_path):
    # the CLI demo's kind of model (6 inputs, 2 outputs) used to fail deep in the first
    # control cycle ("x has 21 values, the model has 6 features")
    import greedygp

    rng = np.random.default_rng(0)
    greedygp.SparseGPRegressor(n_active=5, n_em_iter=0).fit(
        rng.normal(size=(40, 6)), rng.normal(size=(40, 2))).save(tmp_path / "other.ggp")
    with pytest.raises(ValueError, match="not a PR2 arm model"):
        main(["--model", str(tmp_path / "other.ggp"), "--conditions", "no_adaptation",
              "--shapes", "circle", "--laps", "1", "--out", str(tmp_path / "out")])


def test_tiny_uses_a_model_given_beside_it(tmp_path, monkeypatch):
    # --tiny fitted its own model and silently ignored an explicit --model
    import greedygp
    from examples.pr2 import payload

    def no_tiny_model(*args, **kwargs):
        raise AssertionError("the tiny model was fitted although --model was given")

    monkeypatch.setattr(payload, "_tiny_model", no_tiny_model)
    rng = np.random.default_rng(0)
    greedygp.SparseGPRegressor(n_active=5, n_em_iter=0).fit(
        rng.normal(size=(40, 6)), rng.normal(size=(40, 2))).save(tmp_path / "other.ggp")
    with pytest.raises(ValueError, match="not a PR2 arm model"):  # the given model is read
        main(["--tiny", "--model", str(tmp_path / "other.ggp"), "--conditions",
              "no_adaptation", "--shapes", "circle", "--laps", "1", "--out",
              str(tmp_path / "out")])


def test_a_prior_mean_model_is_refused_with_a_clear_error(tmp_path):
    # a model of examples.pr2.run --prior-mean holds the residual's GP only; it failed in
    # the first control cycle with "pass prior_mean=f", which this command cannot do
    import greedygp

    rng = np.random.default_rng(0)
    greedygp.SparseGPRegressor(n_active=5, n_em_iter=0, prior_mean=_zero_prior).fit(
        rng.normal(size=(40, 21)), rng.normal(size=(40, 7))).save(tmp_path / "prior.ggp")
    with pytest.raises(ValueError, match="fitted with the rigid-body prior mean"):
        main(["--model", str(tmp_path / "prior.ggp"), "--conditions", "no_adaptation",
              "--shapes", "circle", "--laps", "1", "--out", str(tmp_path / "out")])


def _zero_prior(X: np.ndarray) -> np.ndarray:
    return np.zeros((len(X), 7))


@pytest.mark.parametrize("argv", [
    ["--laps", "0"], ["--rates", "0"], ["--rates", "300"], ["--window", "0"],
    ["--window", "-1"], ["--period", "0"], ["--refresh-s", "0"], ["--payload-kg", "-1"],
    ["--extra-active", "-1"], ["--issgpr-rows", "0"],
])
def test_bad_options_are_refused_by_the_parser(argv):
    # --laps 0 and --rates 0 ended in a ZeroDivisionError, --window 0 or -1 ran
    from examples.pr2.payload import parse_args

    with pytest.raises(SystemExit):
        parse_args(["--tiny", *argv])


def test_tiny_sets_defaults_only():
    # --tiny replaced an explicit --period by 1.5 s and capped --laps at 2
    from examples.pr2.payload import parse_args

    a = parse_args(["--tiny"])
    assert (a.laps, a.period, a.issgpr_frequencies) == (2, 1.5, 40)
    a = parse_args(["--tiny", "--laps", "3", "--period", "2.5", "--issgpr-frequencies", "60"])
    assert (a.laps, a.period, a.issgpr_frequencies) == (3, 2.5, 60)
    a = parse_args(["--model", "m.ggp"])
    assert (a.laps, a.period, a.issgpr_frequencies) == (3, 4.0, 200)
