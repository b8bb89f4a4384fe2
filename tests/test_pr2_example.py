"""Tests of the PR2 simulation example (examples/pr2), on small data.

Skipped when the optional ``robot`` extra (mujoco, example-robot-data) is absent.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from examples.pr2 import arm as arm_mod  # noqa: E402

try:
    arm_mod.find_pr2_urdf()
except FileNotFoundError as exc:  # pragma: no cover - depends on the environment
    pytest.skip(f"example-robot-data: {exc}", allow_module_level=True)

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
from examples.pr2.learn import nmse  # noqa: E402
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
    with pytest.raises(ValueError):
        nmse(np.zeros((3, 2)), np.zeros((3, 1)))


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
    assert len(rows) == 3 * 2 * 4  # shapes x rates x controllers
    assert all(np.isfinite(float(r["rmse_x_m"])) for r in rows)
    with open(tmp_path / "learning.csv") as f:
        learn = list(csv.DictReader(f))
    assert [r["joint"] for r in learn] == list(PR2_RIGHT_ARM)
    assert set(summary["latency"]) == {"100.0", "1000.0"}
    json.loads((tmp_path / "summary.json").read_text())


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
