"""Tests of the PR2 simulation example (examples/pr2), on small data.

Skipped when the optional ``robot`` extra (mujoco, example-robot-data) is absent.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from pr2_available import require_pr2

require_pr2()


from examples.pr2.arm import (  # noqa: E402
    ARM_JOINTS,
    build_arm,
    inverse_dynamics,
    nominal_arm,
    tool_position,
)
from examples.pr2.collect import Dataset, collect, random_motion  # noqa: E402
from examples.pr2.control import (  # noqa: E402
    LOW_KD,
    LOW_KP,
    InverseDynamicsFeedforward,
    Push,
    run_tracking,
)
from examples.pr2.sensing import PR2_REDUCTION, SensingModel  # noqa: E402
from examples.pr2.trajectories import SHAPES, ik_position, make_trajectory  # noqa: E402

PR2_RIGHT_ARM = (
    "r_shoulder_pan_joint",
    "r_shoulder_lift_joint",
    "r_upper_arm_roll_joint",
    "r_elbow_flex_joint",
    "r_forearm_roll_joint",
    "r_wrist_flex_joint",
    "r_wrist_roll_joint",
)


@pytest.fixture(scope="module")
def arm():
    return build_arm()


def test_model_has_the_seven_pr2_joints(arm):
    assert arm.model.nv == 7 and arm.model.nu == 7
    assert arm.joint_names == PR2_RIGHT_ARM == ARM_JOINTS
    # effort limits come from the URDF: 30 Nm proximal, 10 Nm wrist
    np.testing.assert_array_equal(arm.effort_limit, [30, 30, 30, 30, 30, 10, 10])
    np.testing.assert_array_equal(arm.model.actuator_forcerange[:, 1], arm.effort_limit)
    assert arm.model.opt.timestep == pytest.approx(1e-3)
    # machine effects are present
    assert np.all(arm.model.dof_frictionloss > 0)
    assert np.all(arm.model.dof_armature > 0)
    assert np.all(arm.model.dof_damping > 0)
    # the tool site is 18 cm beyond the wrist roll axis (URDF r_gripper_tool_frame)
    d = arm.new_data()
    d.qpos[:] = 0.0
    import mujoco

    mujoco.mj_kinematics(arm.model, d)
    wrist = d.xpos[arm.tool_body]
    assert np.linalg.norm(d.site_xpos[arm.tool_site] - wrist) == pytest.approx(0.18, abs=1e-9)


def test_counterbalance_cancels_most_gravity_of_the_stretched_arm(arm):
    import mujoco

    d = arm.new_data()
    d.qpos[:] = [0.0, 0.3, -0.5, 0.0, 0.0, 0.0, 0.0]
    d.qvel[:] = 0.0
    d.qacc[:] = 0.0
    mujoco.mj_inverse(arm.model, d)
    gravity = d.qfrc_inverse[1]
    cb = arm.counterbalance(d.qpos)[1]
    assert abs(gravity) > 20.0  # more than the motor could hold alone near horizontal
    assert cb == pytest.approx(0.95 * gravity, rel=0.05)
    # bent elbow: the counterbalance no longer matches (configuration-dependent residual)
    d.qpos[3] = -2.0
    mujoco.mj_inverse(arm.model, d)
    assert abs(d.qfrc_inverse[1] - arm.counterbalance(d.qpos)[1]) > 0.1 * abs(gravity)


def test_inverse_dynamics_reproduces_collected_torques(arm, tmp_path):
    ds = collect(arm, 400, episode_s=2.0, seed=3, progress=False)
    assert len(ds) == 400 and ds.X.shape == (400, 21)
    assert len(np.unique(ds.episode)) == 2
    tau = inverse_dynamics(arm, ds.q, ds.qd, ds.qdd)
    np.testing.assert_allclose(tau, ds.tau, atol=1e-8)
    # the nominal model (no friction, perturbed masses) does not
    nom = inverse_dynamics(nominal_arm(arm), ds.q, ds.qd, ds.qdd)
    assert np.max(np.abs(nom - ds.tau)) > 0.5
    # round trip of the data file
    ds.save(tmp_path / "d.npz")
    back = Dataset.load(tmp_path / "d.npz")
    np.testing.assert_array_equal(back.tau, ds.tau)


def test_random_motion_stays_in_joint_ranges(arm):
    q, qd, qdd = random_motion(arm, 3.0, np.random.default_rng(0))
    assert q.shape == (3000, 7)
    assert np.all(q >= arm.q_range[:, 0]) and np.all(q <= arm.q_range[:, 1])
    # derivatives are consistent
    np.testing.assert_allclose(np.gradient(q, 1e-3, axis=0)[5:-5], qd[5:-5], atol=1e-3)


@pytest.mark.parametrize("shape", SHAPES)
def test_ik_reaches_the_trajectory_points(arm, shape):
    traj = make_trajectory(arm, shape, period=2.0, laps=1)
    x = tool_position(arm, traj.q)
    np.testing.assert_allclose(x, traj.x, atol=1e-4)
    assert np.all(traj.q >= arm.q_range[:, 0] - 1e-12)
    assert np.all(traj.q <= arm.q_range[:, 1] + 1e-12)
    # the shape is planar (constant x) and about 0.2 m across
    assert np.ptp(traj.x[:, 0]) == 0.0
    assert 0.15 < np.ptp(traj.x[:, 1]) < 0.3
    # the interpolated joint path still hits the points between knots
    t = np.linspace(0, traj.duration, 37)
    q, qd, _ = traj(t)
    assert np.max(np.abs(qd[[0, -1]])) < 1e-9  # starts and ends at rest


def test_ik_reports_unreachable_targets(arm):
    _, err = ik_position(arm, np.array([[3.0, 0.0, 1.0]]), np.zeros(7), max_iter=20)
    assert err[0] > 1.0


def test_perfect_feedforward_tracks_better_than_pd_alone(arm):
    traj = make_trajectory(arm, "circle", period=2.0, laps=1)
    perfect = InverseDynamicsFeedforward(arm)
    for rate in (100.0, 1000.0):
        ff = run_tracking(arm, traj, LOW_KP, LOW_KD, perfect, rate_hz=rate, settle_s=0.3)
        pd = run_tracking(arm, traj, LOW_KP, LOW_KD, None, rate_hz=rate, settle_s=0.3)
        assert np.linalg.norm(ff.rmse_xyz()) < 0.2 * np.linalg.norm(pd.rmse_xyz())
        assert np.all(ff.ff_share() > 80.0)
        assert np.all(pd.ff_share() == 0.0)
        assert ff.ff_latency_s.size == len(ff.tau_ff) and pd.ff_latency_s.size == 0


def test_push_deflects_compliant_controller_more(arm):
    traj = make_trajectory(arm, "eight", period=2.0, laps=1)
    perfect = InverseDynamicsFeedforward(arm)
    push = Push(force=np.array([-15.0, 0.0, 0.0]), t_start=0.5, duration=0.8)
    out = {}
    for name, g in (("low", 1.0), ("high", 4.0)):
        base = run_tracking(arm, traj, g * LOW_KP, g * LOW_KD, perfect, settle_s=0.3)
        pushed = run_tracking(arm, traj, g * LOW_KP, g * LOW_KD, perfect, settle_s=0.3,
                              push=push)
        assert pushed.push.max() == 1.0
        out[name] = np.linalg.norm(pushed.x - base.x, axis=1).max()
    assert out["low"] > 2.0 * out["high"] > 0.0


def test_bad_inputs_raise(arm):
    traj = make_trajectory(arm, "circle", period=1.0, laps=1)
    with pytest.raises(ValueError, match="divide"):
        run_tracking(arm, traj, LOW_KP, LOW_KD, rate_hz=300.0)
    with pytest.raises(ValueError, match="shape"):
        run_tracking(arm, traj, LOW_KP[:3], LOW_KD)
    with pytest.raises(ValueError, match="unknown shape"):
        make_trajectory(arm, "square")
    with pytest.raises(ValueError):
        inverse_dynamics(arm, np.zeros((2, 7)), np.zeros((2, 7)), np.zeros((3, 7)))
    with pytest.raises(ValueError):
        build_arm(friction=np.ones(3))
    with pytest.raises(ValueError):
        collect(arm, 0)


def test_tiny_pipeline_smoke(tmp_path):
    pytest.importorskip("matplotlib")
    greedygp = pytest.importorskip("greedygp")
    if not hasattr(greedygp, "SparseGPRegressor"):
        pytest.skip("greedygp.SparseGPRegressor not available yet")
    from examples.pr2.run import main

    summary = main(["--tiny", "--out", str(tmp_path), "--no-progress", "--rates", "100", "1000"])
    for name in ("learning.csv", "rmse.csv", "ff_share.csv", "latency.csv", "compliance.csv",
                 "fig4b_ff_share.png", "fig4c_rmse.png", "fig5_paths.png",
                 "fig_compliance.png", "summary.json", "model.ggp"):
        assert (tmp_path / name).stat().st_size > 0, name
    with open(tmp_path / "rmse.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * 2 * 5  # shapes x rates x controllers
    assert all(np.isfinite(float(r["rmse_x_m"])) for r in rows)
    with open(tmp_path / "learning.csv") as f:
        learn = list(csv.DictReader(f))
    # the default learns from the measured signals, beside a truth-trained model
    assert [r["model"] for r in learn] == ["measured"] * 7 + ["truth"] * 7 + ["nominal"] * 7
    assert [r["joint"] for r in learn[:7]] == list(PR2_RIGHT_ARM)
    assert all(np.isfinite(float(r[k])) for r in learn
               for k in ("nmse_vs_measured", "nmse_vs_truth"))
    assert {r["controller"] for r in rows} >= {"gp_low", "gp_truth_low"}
    train = Dataset.load(tmp_path / "data_train.npz")
    assert train.has_measurements and SensingModel.from_json(train.sensing) == SensingModel()
    assert summary["sensing"]["counts_per_motor_rev"] == SensingModel().counts_per_motor_rev
    assert set(summary["latency"]) == {"100.0", "1000.0"}
    assert (tmp_path / "model_truth.ggp").stat().st_size > 0
    json.loads((tmp_path / "summary.json").read_text())


def test_fit_joints_option_fits_only_those_joints(tmp_path):
    pytest.importorskip("greedygp")
    from examples.pr2.run import main

    main(["--tiny", "--out", str(tmp_path), "--no-progress", "--train-on", "measured",
          "--fit-joints", "5", "1"])
    assert sorted(p.name for p in (tmp_path / "joints").glob("*.ggp")) == sorted(
        f"{PR2_RIGHT_ARM[j]}.ggp" for j in (1, 5))
    assert not (tmp_path / "model.ggp").exists() and not (tmp_path / "summary.json").exists()


def test_gp_feedforward_applies_the_output_scale():
    from examples.pr2.learn import GPFeedforward, fit_inverse_dynamics

    class Constant:
        def predict(self, X):
            return np.ones((len(X), 7))

    ff = GPFeedforward(Constant(), None, y_scale=np.arange(1.0, 8.0))
    assert ff.backend == "SparseGPRegressor.predict"
    np.testing.assert_array_equal(ff(np.zeros(7), np.zeros(7), np.zeros(7)), np.arange(1.0, 8.0))
    np.testing.assert_array_equal(ff.predict_batch(np.zeros((2, 21)))[1], np.arange(1.0, 8.0))
    with pytest.raises(ValueError, match="21"):
        fit_inverse_dynamics(np.zeros((5, 20)), np.zeros((5, 7)))
    with pytest.raises(ValueError, match="noise_frac"):
        fit_inverse_dynamics(np.zeros((5, 21)), np.zeros((5, 7)), noise_frac=2.0)


def test_fit_checkpoints_each_joint_and_resumes(tmp_path):
    from examples.pr2.learn import fit_inverse_dynamics

    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 21))
    tau = np.sin(X[:, :7]) + 0.05 * rng.normal(size=(300, 7))
    first = fit_inverse_dynamics(X, tau, n_active=12, n_em_iter=2, progress=False,
                                 checkpoint_dir=tmp_path)
    files = sorted(p.name for p in tmp_path.glob("*.ggp"))
    assert files == sorted(f"{j}.ggp" for j in ARM_JOINTS)
    # a lost joint is refitted, the others are read back unchanged
    (tmp_path / f"{ARM_JOINTS[3]}.ggp").unlink()
    stamps = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.ggp")}
    again = fit_inverse_dynamics(X, tau, n_active=12, n_em_iter=2, progress=False,
                                 checkpoint_dir=tmp_path)
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.ggp")
            if p.name in stamps} == stamps
    np.testing.assert_allclose(again.model.predict(X[:20]), first.model.predict(X[:20]),
                               rtol=1e-12, atol=1e-12)
    # another configuration does not reuse the checkpoints
    other = fit_inverse_dynamics(X, tau, n_active=10, n_em_iter=2, progress=False,
                                 checkpoint_dir=tmp_path)
    assert [len(a) for a in other.model.active_set_] == [10] * 7


def test_checkpoints_with_explicit_length_scales_are_reused_only_with_the_same_ones(tmp_path):
    """Model files keep array parameters: a joint fitted with explicit initial length
    scales is read back with the same ones (no warning about the progress callback),
    and refitted with others."""
    import warnings

    from examples.pr2.learn import fit_inverse_dynamics

    rng = np.random.default_rng(2)
    X = rng.normal(size=(200, 21))
    tau = np.sin(X[:, :7]) + 0.05 * rng.normal(size=(200, 7))
    options = dict(n_active=8, n_em_iter=1, progress=False, checkpoint_dir=tmp_path)
    fit_inverse_dynamics(X, tau, lengthscale=np.full(21, 2.0), **options)
    stamps = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.ggp")}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # ParameterNotStoredWarning included
        fit_inverse_dynamics(X, tau, lengthscale=np.full(21, 2.0), **options)
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.ggp")} == stamps
    fit_inverse_dynamics(X, tau, lengthscale=np.full(21, 3.0), **options)
    assert all(p.stat().st_mtime_ns != stamps[p.name] for p in tmp_path.glob("*.ggp"))


def test_checkpoints_are_not_reused_for_other_data_of_the_same_size(tmp_path):
    """A joint's file was reused whenever the row count and the options matched, so a
    data file collected again (another sensing model) or a robot's logs put in its place
    gave back the models of the old data."""
    from examples.pr2.learn import fit_inverse_dynamics

    rng = np.random.default_rng(3)
    X = rng.normal(size=(200, 21))
    tau = np.sin(X[:, :7]) + 0.05 * rng.normal(size=(200, 7))
    options = dict(n_active=8, n_em_iter=1, progress=False, checkpoint_dir=tmp_path)
    first = fit_inverse_dynamics(X, tau, **options)
    assert len(list(tmp_path.glob("*.ggp.data-sha256"))) == 7
    stamps = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.ggp")}
    fit_inverse_dynamics(X, tau, **options)  # the same data: read back
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.ggp")} == stamps
    tau_other = tau.copy()
    tau_other[:, 2] += 0.3 * np.cos(X[:, 9])  # one joint's torques differ
    other = fit_inverse_dynamics(X, tau_other, **options)
    refitted = [p.stem for p in tmp_path.glob("*.ggp") if p.stat().st_mtime_ns != stamps[p.name]]
    assert refitted == [ARM_JOINTS[2]]
    fresh = fit_inverse_dynamics(X, tau_other, n_active=8, n_em_iter=1, progress=False)
    np.testing.assert_array_equal(other.model.predict(X[:20]), fresh.model.predict(X[:20]))
    assert not np.allclose(other.model.predict(X[:20])[:, 2], first.model.predict(X[:20])[:, 2])
    X_other = X.copy()
    X_other[:, 0] += 1e-9  # other inputs: every joint refitted
    stamps = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.ggp")}
    fit_inverse_dynamics(X_other, tau_other, **options)
    assert all(p.stat().st_mtime_ns != stamps[p.name] for p in tmp_path.glob("*.ggp"))
    # a checkpoint written before the digests existed is still reused on its options
    for p in tmp_path.glob("*.ggp.data-sha256"):
        p.unlink()
    stamps = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.ggp")}
    fit_inverse_dynamics(X, tau, **options)
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.ggp")} == stamps


def test_fit_split_over_processes_equals_one_fit(tmp_path):
    from examples.pr2.learn import fit_inverse_dynamics

    rng = np.random.default_rng(1)
    X = rng.normal(size=(250, 21))
    tau = np.cos(X[:, 7:14]) + 0.05 * rng.normal(size=(250, 7))
    options = dict(n_active=10, n_em_iter=2, progress=False, noise_frac=0.3)
    whole = fit_inverse_dynamics(X, tau, checkpoint_dir=tmp_path / "whole", **options)
    # two "processes" with disjoint joints, then the run that reads them back
    split = tmp_path / "split"
    assert fit_inverse_dynamics(X, tau, checkpoint_dir=split, joints=[4, 0, 2, 6],
                                **options) is None
    assert sorted(p.stem for p in split.glob("*.ggp")) == sorted(ARM_JOINTS[j]
                                                                 for j in (0, 2, 4, 6))
    fit_inverse_dynamics(X, tau, checkpoint_dir=split, joints=[1, 3, 5], **options)
    stamps = {p.name: p.stat().st_mtime_ns for p in split.glob("*.ggp")}
    joined = fit_inverse_dynamics(X, tau, checkpoint_dir=split, **options)
    assert {p.name: p.stat().st_mtime_ns for p in split.glob("*.ggp")} == stamps  # none refitted
    np.testing.assert_array_equal(joined.model.predict(X[:30]), whole.model.predict(X[:30]))
    np.testing.assert_array_equal(joined.y_scale, whole.y_scale)
    for bad in ([], [7], [-1]):
        with pytest.raises(ValueError, match="joints"):
            fit_inverse_dynamics(X, tau, checkpoint_dir=split, joints=bad, **options)
    with pytest.raises(ValueError, match="checkpoint_dir"):
        fit_inverse_dynamics(X, tau, joints=[0], **options)


# ---------------------------------------------------------------- sensing model
def _phase_delay(est: np.ndarray, true: np.ndarray, t: np.ndarray, freq: float) -> float:
    """Delay of ``est`` behind ``true`` (s) at one frequency, from their phases."""
    basis = np.exp(-2j * np.pi * freq * t)
    lag = np.angle(np.sum(true * basis) / np.sum(est * basis))
    return float(lag / (2 * np.pi * freq))


def test_encoder_quantisation_steps_match_the_resolution():
    sm = SensingModel()
    np.testing.assert_allclose(sm.resolution, 2 * np.pi / (4800.0 * PR2_REDUCTION))
    assert np.all((1e-5 < sm.resolution) & (sm.resolution < 5e-5))
    ramp = np.linspace(0.0, 3e-3, 5001)[:, None] * np.ones(7)  # a slow ramp on every joint
    q = sm.quantize(ramp)
    assert np.max(np.abs(q - ramp) / sm.resolution) <= 0.5 + 1e-9
    counts = q / sm.resolution
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
    for j in range(7):
        steps = np.diff(q[:, j])
        np.testing.assert_allclose(steps[steps != 0], sm.resolution[j], rtol=1e-9)


def test_filter_delays_match_the_butterworth_group_delay():
    sm = SensingModel()
    # order 2: sqrt(2) / (2 pi f_c) at low frequency
    for fc in (sm.velocity_cutoff_hz, sm.acceleration_cutoff_hz):
        assert sm.causal_delay_s(fc) == pytest.approx(np.sqrt(2) / (2 * np.pi * fc), rel=0.01)
    f = 0.5
    t = np.arange(8000) * sm.dt
    w = 2 * np.pi * f
    q = np.sin(w * t)[:, None] * np.ones(7)
    qd_true, qdd_true = w * np.cos(w * t), -(w**2) * np.sin(w * t)
    keep = slice(1000, -1000)
    for zero_phase in (False, True):
        qd, qdd = sm.differentiate(q, zero_phase=zero_phase)
        d_v = _phase_delay(qd[keep, 0], qd_true[keep], t[keep], f)
        d_a = _phase_delay(qdd[keep, 0], qdd_true[keep], t[keep], f)
        if zero_phase:
            assert abs(d_v) < 1e-6 and abs(d_a) < 1e-6
        else:  # the filter's delay plus that of the backward differences
            assert d_v == pytest.approx(sm.causal_delay_s(sm.velocity_cutoff_hz) + sm.dt / 2,
                                        rel=0.02)
            assert d_a == pytest.approx(sm.causal_delay_s(sm.acceleration_cutoff_hz) + sm.dt,
                                        rel=0.02)


def test_torque_noise_and_bias_match_their_parameters():
    sm = SensingModel()
    n = 200_000
    err = sm.measure_torque(np.zeros((n, 7)), np.random.default_rng(1))
    np.testing.assert_allclose(err.std(axis=0), sm.torque_noise_std, rtol=0.01)
    assert np.all(np.abs(err.mean(axis=0) - sm.torque_bias) < 5 * sm.torque_noise_std / n**0.5)
    assert np.all(sm.torque_bias != 0)
    quiet = SensingModel(torque_noise_std=np.zeros(7), torque_bias=np.zeros(7))
    np.testing.assert_array_equal(quiet.measure_torque(np.ones((3, 7)), np.random.default_rng()),
                                  np.ones((3, 7)))


def _noise_gain(sm: SensingModel, zero_phase: bool) -> tuple[float, float]:
    """RMS response of (qd, qdd) to white position noise of unit variance."""
    n = 4001
    impulse = np.zeros((n, 7))
    impulse[n // 2] = 1.0
    hv, ha = sm.differentiate(impulse, zero_phase=zero_phase)
    return float(np.sqrt(np.sum(hv[:, 0] ** 2))), float(np.sqrt(np.sum(ha[:, 0] ** 2)))


def test_differentiating_a_known_trajectory_recovers_its_derivatives(arm):
    sm = SensingModel()
    q, qd, qdd = random_motion(arm, 6.0, np.random.default_rng(4))
    qd_est, qdd_est = sm.differentiate(sm.quantize(q))
    keep = slice(250, -250)  # the edges collect() drops
    # the expected error: quantisation noise (variance res^2 / 12) through the
    # difference-and-filter operator; the filters' attenuation below 2 Hz is negligible
    gain_v, gain_a = _noise_gain(sm, zero_phase=True)
    sigma_q = sm.resolution / np.sqrt(12)
    rms_v = np.sqrt(np.mean((qd_est - qd)[keep] ** 2, axis=0))
    rms_a = np.sqrt(np.mean((qdd_est - qdd)[keep] ** 2, axis=0))
    assert np.all(rms_v < 2.0 * gain_v * sigma_q), (rms_v, gain_v * sigma_q)
    assert np.all(rms_a < 2.0 * gain_a * sigma_q), (rms_a, gain_a * sigma_q)
    # and the derivatives are recovered to a small fraction of their size
    assert np.all(rms_v < 0.01 * qd.std(axis=0))
    assert np.all(rms_a < 0.05 * qdd.std(axis=0))
    # without quantisation the error is far smaller (it is the dominant term)
    qd_exact, _ = sm.differentiate(q)
    assert np.all(np.sqrt(np.mean((qd_exact - qd)[keep] ** 2, axis=0)) < 0.1 * rms_v)


def test_collect_keeps_truth_beside_measurements(arm, tmp_path):
    sm = SensingModel()
    ds = collect(arm, 600, episode_s=2.0, seed=5, sensing=sm, progress=False)
    assert ds.has_measurements and len(ds) == 600
    # 2 s episodes less 0.25 s at each end: 150 samples each
    assert np.bincount(ds.episode).tolist() == [150] * 4
    # the truth is still the simulator's exact inverse dynamics
    np.testing.assert_allclose(inverse_dynamics(arm, ds.q, ds.qd, ds.qdd), ds.tau, atol=1e-8)
    assert np.all(np.abs(ds.q_meas - ds.q) <= sm.resolution / 2 + 1e-12)
    err_tau = ds.tau_meas - ds.tau
    tolerance = 5 * sm.torque_noise_std / 600**0.5
    assert np.all(np.abs(err_tau.mean(axis=0) - sm.torque_bias) < tolerance)
    np.testing.assert_allclose(err_tau.std(axis=0), sm.torque_noise_std, rtol=0.15)
    for true, meas in ((ds.qd, ds.qd_meas), (ds.qdd, ds.qdd_meas)):
        rms = np.sqrt(np.mean((meas - true) ** 2, axis=0))
        assert np.all(rms > 0) and np.all(rms < 0.2 * true.std(axis=0))
    np.testing.assert_array_equal(ds.inputs("truth"), ds.X)
    assert ds.inputs("measured").shape == (600, 21)
    ds.save(tmp_path / "m.npz")
    back = Dataset.load(tmp_path / "m.npz")
    np.testing.assert_array_equal(back.tau_meas, ds.tau_meas)
    assert SensingModel.from_json(back.sensing) == sm
    head = back.head(10)
    assert len(head) == 10 and head.qdd_meas.shape == (10, 7) and head.sensing == back.sensing


def test_sensing_bad_inputs_raise(arm):
    with pytest.raises(ValueError, match="reduction"):
        SensingModel(reduction=np.ones(3))
    with pytest.raises(ValueError, match="velocity_cutoff_hz"):
        SensingModel(velocity_cutoff_hz=600.0)
    with pytest.raises(ValueError, match="sample_hz"):
        SensingModel(sample_hz=500.0)
    with pytest.raises(ValueError, match="16 samples"):
        SensingModel().differentiate(np.zeros((5, 7)))
    with pytest.raises(ValueError, match="without a sensing model"):
        collect(arm, 20, episode_s=1.0, progress=False).inputs("measured")
    with pytest.raises(ValueError, match="signals"):
        collect(arm, 20, episode_s=1.0, progress=False).inputs("exact")
    with pytest.raises(ValueError, match="edge_s"):
        collect(arm, 20, episode_s=1.0, sensing=SensingModel(), edge_s=0.5, progress=False)


@pytest.mark.parametrize("options, message", [
    # NaN or inf passed every range check and made the measured signals NaN (or inf)
    ({"counts_per_motor_rev": np.nan}, "counts_per_motor_rev must be finite"),
    ({"counts_per_motor_rev": np.inf}, "counts_per_motor_rev must be finite"),
    ({"reduction": np.full(7, np.nan)}, "reduction must be finite"),
    ({"torque_noise_std": np.full(7, np.nan)}, "torque_noise_std must be finite"),
    ({"torque_bias": np.full(7, np.inf)}, "torque_bias must be finite"),
    # NaN got past the rate check and was reported as a cutoff "in (0, nan) Hz"
    ({"sample_hz": np.nan}, "sample_hz must be finite"),
    # 2.7 ran the filters at order 2 but was recorded as 2.7 in the data files
    ({"filter_order": 2.7}, "filter_order must be a positive integer"),
    ({"filter_order": 0}, "filter_order must be a positive integer"),
    # numpy refused it only when the collection drew the torque noise
    ({"seed": -1}, "seed must be a non-negative integer"),
])
def test_sensing_model_refuses_parameters_it_cannot_use(options, message):
    with pytest.raises(ValueError, match=message):
        SensingModel(**options)


@pytest.mark.parametrize("force", [[np.nan, 0.0, 0.0], [-np.inf, 0.0, 0.0], [1.0, 2.0]])
def test_push_refuses_a_force_that_is_not_three_finite_numbers(force):
    # a NaN force made MuJoCo reset the simulation in the middle of the pushed run
    # (only a warning), so the run looked like a finite deflection of about 0.4 m
    with pytest.raises(ValueError, match="push force"):
        Push(force=np.array(force), t_start=0.5, duration=0.5)
    with pytest.raises(ValueError, match="duration"):
        Push(force=np.array([-15.0, 0.0, 0.0]), t_start=0.5, duration=0.0)


def greedygp_realtime_available() -> bool:
    from greedygp.realtime import is_available

    return is_available()


def _linear_prior(X: np.ndarray) -> np.ndarray:
    return 2.0 * X[:, :7] - X[:, 14:]


@pytest.mark.parametrize("noise_frac", [None, 0.3])
def test_prior_mean_feedforward_adds_the_prior_to_the_residual(tmp_path, noise_frac):
    from examples.pr2.learn import GPFeedforward, fit_inverse_dynamics

    rng = np.random.default_rng(1)
    X = rng.normal(size=(250, 21))
    tau = _linear_prior(X) + np.sin(X[:, 7:14]) + 0.05 * rng.normal(size=(250, 7))
    rep = fit_inverse_dynamics(X, tau, n_active=15, n_em_iter=1, progress=False,
                               noise_frac=noise_frac, prior_mean=_linear_prior,
                               checkpoint_dir=tmp_path / "joints")
    plain = fit_inverse_dynamics(X, tau, n_active=15, n_em_iter=1, progress=False,
                                 noise_frac=noise_frac)
    path = tmp_path / "model.ggp"
    rep.model.save(path)
    scale = np.ones(7) if rep.y_scale is None else rep.y_scale
    expected = rep.model.predict(X[:30]) * scale  # the estimator adds its prior mean itself
    # the semi-parametric model is a different model from the plain one, and closer to tau
    assert not np.allclose(expected, plain.model.predict(X[:30]) * scale)
    err = np.mean((rep.model.predict(X) * scale - tau) ** 2)
    assert err < np.mean((plain.model.predict(X) * scale - tau) ** 2)
    for model_path in (None, path):  # model.predict, and the C predictor where it is built
        ff = GPFeedforward(rep.model, model_path, y_scale=rep.y_scale, prior_mean=_linear_prior)
        if model_path is not None and greedygp_realtime_available():
            assert ff.backend == "greedygp.realtime (C)"
        np.testing.assert_allclose(ff.predict_batch(X[:30]), expected, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ff(X[0, :7], X[0, 7:14], X[0, 14:]), expected[0],
                                   rtol=1e-9, atol=1e-9)
    # the checkpoints hold the residual models and are reused with the same prior mean
    again = fit_inverse_dynamics(X, tau, n_active=15, n_em_iter=1, progress=False,
                                 noise_frac=noise_frac, prior_mean=_linear_prior,
                                 checkpoint_dir=tmp_path / "joints")
    np.testing.assert_allclose(again.model.predict(X[:30]) * scale, expected, rtol=1e-12,
                               atol=1e-12)
    # ... and not by a fit without one
    without = fit_inverse_dynamics(X, tau, n_active=15, n_em_iter=1, progress=False,
                                   noise_frac=noise_frac, checkpoint_dir=tmp_path / "joints")
    np.testing.assert_allclose(without.model.predict(X[:30]), plain.model.predict(X[:30]),
                               rtol=1e-12, atol=1e-12)


def test_collect_cached_reuses_a_file_with_enough_rows_of_the_same_sensing(arm, tmp_path):
    from examples.pr2.collect import collect_cached

    path = tmp_path / "cache.npz"
    first, seconds = collect_cached(arm, path, 300, seed=3, sensing=SensingModel(),
                                    episode_s=3.0)
    assert seconds is not None and len(first) == 300 and path.exists()
    fewer, seconds = collect_cached(arm, path, 200, seed=3, sensing=SensingModel(),
                                    episode_s=3.0)
    assert seconds is None
    np.testing.assert_array_equal(fewer.q, first.q[:200])
    np.testing.assert_array_equal(fewer.targets("measured"), first.targets("measured")[:200])
    other = SensingModel(counts_per_motor_rev=2 * SensingModel().counts_per_motor_rev)
    _, seconds = collect_cached(arm, path, 200, seed=3, sensing=other, episode_s=3.0)
    assert seconds is not None  # another sensing model: collected again


@pytest.mark.parametrize("argv, message", [
    (["--n-active", "0"], "--n-active must be positive"),
    (["--n-train", "0"], "--n-train must be positive"),
    (["--n-test", "0"], "--n-test must be positive"),
    (["--n-em-iter", "-1"], "--n-em-iter"),
    (["--tiny", "--n-active", "2000"], "must not exceed --n-train"),
    (["--optimize-max-samples", "0"], "--optimize-max-samples must be positive"),
    (["--blas-threads", "0"], "--blas-threads must be positive"),
    (["--init-noise-frac", "1.5"], "--init-noise-frac"),
    (["--init-lengthscale", "0"], "--init-lengthscale"),
    (["--fit-joints", "7"], "--fit-joints takes joint indices 0-6"),
    (["--fit-joints", "-1"], "--fit-joints takes joint indices 0-6"),
    (["--rates", "0"], "--rates"),
    (["--rates", "300"], "--rates"),
    # a repeated rate ran every path twice and merged both into one latency row
    (["--rates", "100", "100"], "--rates: each rate once"),
    # NaN / inf made MuJoCo reset the pushed runs (a warning only) and compliance.csv held
    # the numbers of a restarted simulation; 0 gave a stiffness of 0 N/m
    (["--push-force", "nan"], "--push-force must be a positive number"),
    (["--push-force", "inf"], "--push-force must be a positive number"),
    (["--push-force", "0"], "--push-force must be a positive number"),
    (["--push-force", "-15"], "--push-force must be a positive number"),
    # numpy refused it only when the data collection started
    (["--seed", "-1"], "--seed must be non-negative"),
])
def test_run_refuses_bad_options_before_collecting(argv, message, capsys):
    # an explicit 0 used to become the paper's size (517,783 rows, m = 1000), and the
    # others failed only after the data collection (or the fits) with a traceback
    from examples.pr2.run import parse_args

    with pytest.raises(SystemExit):
        parse_args(argv)
    assert message in capsys.readouterr().err


def test_run_options_in_range_are_taken():
    from examples.pr2.run import parse_args

    a = parse_args(["--tiny", "--fit-joints", "0", "6", "--rates", "100", "250", "1000",
                    "--init-noise-frac", "0.1", "--n-em-iter", "0"])
    assert a.fit_joints == [0, 6] and a.rates == [100.0, 250.0, 1000.0]
    assert (a.n_train, a.n_test, a.n_active, a.n_em_iter) == (1000, 300, 30, 0)


def test_run_data_cache_is_kept_per_seed(tmp_path):
    # the cache checks the rows and the sensing model, not the seed: one file per seed,
    # else --seed 1 after a --seed 0 run silently reused the seed-0 motions
    from examples.pr2.run import _data_files

    assert _data_files(tmp_path, 0) == (tmp_path / "data_train.npz",
                                        tmp_path / "data_test.npz")
    seeded = _data_files(tmp_path, 1)
    assert len({*seeded, *_data_files(tmp_path, 0)}) == 4


def test_reuse_model_refuses_another_examples_model_and_reports_the_models_sizes(tmp_path):
    import argparse

    import greedygp
    from examples.pr2.learn import GPFeedforward
    from examples.pr2.run import _learn_model, _learning_table

    rng = np.random.default_rng(0)
    a = argparse.Namespace(reuse_model=True, n_train=999, n_active=77, n_em_iter=9)
    # the CLI demo's kind of model: 6 inputs, 2 outputs
    greedygp.SparseGPRegressor(n_active=5, n_em_iter=0).fit(
        rng.normal(size=(40, 6)), rng.normal(size=(40, 2))).save(tmp_path / "model.ggp")
    with pytest.raises(ValueError, match="not a PR2 arm model"):
        _learn_model(a, None, tmp_path, "measured", "measured", None, False)
    # a PR2 model fitted with other options: learning.csv gives the model's sizes
    X, tau = rng.normal(size=(60, 21)), rng.normal(size=(60, 7))
    greedygp.SparseGPRegressor(n_active=8, n_em_iter=1).fit(X, tau).save(tmp_path / "model.ggp")
    ff, _ = _learn_model(a, None, tmp_path, "measured", "measured", None, False)
    assert isinstance(ff, GPFeedforward)
    test = Dataset(q=X[:, :7], qd=X[:, 7:14], qdd=X[:, 14:], tau=tau,
                   episode=np.zeros(60, dtype=int), q_meas=X[:, :7], qd_meas=X[:, 7:14],
                   qdd_meas=X[:, 14:], tau_meas=tau)
    rows = _learning_table(a, test, {"measured": ff}, {}, nominal_arm(build_arm()), {})
    measured = [r for r in rows if r[0] == "measured"]
    assert [r[2:5] for r in measured] == [[60, 8, 1]] * 7


def test_collect_cached_recollects_over_a_damaged_file(arm, tmp_path, monkeypatch):
    # a run killed while saving left a truncated .npz, and every rerun then failed with
    # zipfile.BadZipFile until the file was deleted by hand
    from examples.pr2 import collect as collect_module

    path = tmp_path / "cache.npz"
    first, _ = collect_module.collect_cached(arm, path, 200, seed=3, sensing=SensingModel(),
                                             episode_s=3.0)
    path.write_bytes(path.read_bytes()[:1000])
    again, seconds = collect_module.collect_cached(arm, path, 200, seed=3,
                                                   sensing=SensingModel(), episode_s=3.0)
    assert seconds is not None
    np.testing.assert_array_equal(again.q, first.q)
    # and a save cut short leaves the previous file whole, and no partial file
    def broken_savez(f, **arrays):
        f.write(b"PK")
        raise KeyboardInterrupt

    monkeypatch.setattr(collect_module.np, "savez", broken_savez)
    with pytest.raises(KeyboardInterrupt):
        again.head(100).save(path)
    monkeypatch.undo()
    assert len(Dataset.load(path)) == 200 and list(tmp_path.iterdir()) == [path]
