"""The simulated PR2 right arm: MuJoCo model built at run time from the URDF.

The URDF is the one shipped in the PyPI package ``example-robot-data``
(``robots/pr2_description/urdf/pr2.urdf`` under its data prefix); it is located
through the package's installed-file records, never copied into this repository.

What the builder does to the URDF before MuJoCo compiles it:

* every joint except the seven right-arm joints is made ``fixed`` (torso at its
  URDF zero height, head, left arm, base and the gripper fingers), and MuJoCo's
  ``fusestatic`` merges the fixed bodies, so the compiled tree has 7 DoF;
* all ``<visual>`` and ``<collision>`` elements are stripped: the mesh
  references (``package://...``) do not resolve here and are not needed, since
  the dynamics come from the URDF ``<inertial>`` blocks alone.  No contacts are
  simulated;
* a ``tool`` site is added to ``r_wrist_roll_link`` at the pose of the URDF's
  ``r_gripper_tool_frame`` (composed from the fixed gripper joints);
* one torque (``motor``) actuator per joint, clamped to the URDF effort limits
  (30 Nm for the five proximal joints, 10 Nm for the wrist).

Effects given to the simulated machine, so that a learned model has something
a rigid-body model misses (all documented in ``examples/pr2/README.md``):

* viscous joint damping: the URDF ``<dynamics damping>`` values
  (10, 10, 0.1, 1, 0.1, 0.1, 0.1 Nm s/rad);
* Coulomb friction: MuJoCo ``frictionloss`` (:data:`COULOMB_FRICTION`);
* armature (reflected rotor inertia): :data:`ARMATURE`;
* gravity with a counterbalance.  The real PR2 has a spring counterbalance at
  the shoulder.  We model it as a passive torque on the shoulder-lift and
  upper-arm-roll joints that is a smooth function of those two angles only,
  fitted to cancel :data:`COUNTERBALANCE_GAIN` (95 %) of the gravity torque of
  the *stretched* arm (elbow and wrist at zero).  When the elbow or wrist bend
  the arm's centre of mass moves and the counterbalance is off, so the residual
  is configuration dependent; the elbow and wrist joints are not
  counterbalanced.  The spring geometry of the real mechanism is not modelled.
"""

from __future__ import annotations

import importlib.metadata
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

ARM_JOINTS: tuple[str, ...] = (
    "r_shoulder_pan_joint",
    "r_shoulder_lift_joint",
    "r_upper_arm_roll_joint",
    "r_elbow_flex_joint",
    "r_forearm_roll_joint",
    "r_wrist_flex_joint",
    "r_wrist_roll_joint",
)
"""The seven right-arm joints, proximal to distal."""
JOINT_SHORT: tuple[str, ...] = tuple(
    j.removeprefix("r_").removesuffix("_joint") for j in ARM_JOINTS
)
"""Their short names for tables and plots (``shoulder_pan``, ...)."""

TOOL_LINK = "r_gripper_tool_frame"
WRIST_LINK = "r_wrist_roll_link"

COULOMB_FRICTION = np.array([1.5, 1.5, 0.8, 0.8, 0.4, 0.3, 0.3])
"""Coulomb friction per joint, Nm (MuJoCo ``frictionloss``)."""

ARMATURE = np.array([0.10, 0.10, 0.05, 0.05, 0.02, 0.01, 0.01])
"""Reflected rotor inertia per joint, kg m^2 (MuJoCo ``armature``)."""

COUNTERBALANCE_GAIN = 0.95
"""Fraction of the stretched arm's gravity torque the counterbalance cancels."""

SIM_DT = 1e-3
"""Physics time step, s (1 kHz)."""

#: Joint ranges used for the continuous (unlimited) joints, rad.
CONTINUOUS_RANGE = (-np.pi, np.pi)


def find_pr2_urdf() -> Path:
    """Locate ``pr2.urdf`` inside the installed ``example-robot-data`` package.

    Returns
    -------
    Path
        Absolute path of ``robots/pr2_description/urdf/pr2.urdf``.

    Raises
    ------
    FileNotFoundError
        If the package is not installed or does not ship the PR2 description.
    """
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as exc:
        raise FileNotFoundError(
            "example-robot-data is not installed: pip install 'greedygp[robot]'"
        ) from exc
    suffix = "robots/pr2_description/urdf/pr2.urdf"
    for f in dist.files or ():
        if str(f).replace("\\", "/").endswith(suffix):
            path = Path(dist.locate_file(f)).resolve()
            if path.is_file():
                return path
    raise FileNotFoundError(f"example-robot-data {dist.version} does not ship {suffix}")


def _origin_matrix(elem: ET.Element | None) -> np.ndarray:
    """4x4 homogeneous transform of a URDF ``<origin xyz rpy>`` element."""
    T = np.eye(4)
    if elem is None:
        return T
    xyz = np.array([float(v) for v in elem.get("xyz", "0 0 0").split()])
    r, p, y = (float(v) for v in elem.get("rpy", "0 0 0").split())
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    # URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll)
    T[:3, :3] = np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )
    T[:3, 3] = xyz
    return T


def _fixed_chain_transform(root: ET.Element, parent: str, child: str) -> np.ndarray:
    """Transform from link ``parent`` to link ``child`` through fixed joints."""
    by_child = {j.find("child").get("link"): j for j in root.findall("joint")}
    T = np.eye(4)
    link = child
    while link != parent:
        joint = by_child.get(link)
        if joint is None:
            raise ValueError(f"{child} is not below {parent} in the URDF")
        if joint.get("type") != "fixed":
            raise ValueError(f"joint {joint.get('name')} between {parent} and {child} moves")
        T = _origin_matrix(joint.find("origin")) @ T
        link = joint.find("parent").get("link")
    return T


def _prepared_urdf(path: Path) -> tuple[str, dict[str, float], np.ndarray]:
    """URDF text ready for MuJoCo, the arm's effort limits and the tool pose."""
    root = ET.parse(path).getroot()
    tool_T = _fixed_chain_transform(root, WRIST_LINK, TOOL_LINK)
    for link in root.findall("link"):
        for tag in ("visual", "collision"):
            for e in link.findall(tag):
                link.remove(e)
    efforts: dict[str, float] = {}
    for j in root.findall("joint"):
        name = j.get("name")
        if name in ARM_JOINTS:
            lim = j.find("limit")
            if lim is None or lim.get("effort") is None:
                raise ValueError(f"URDF joint {name} has no effort limit")
            efforts[name] = float(lim.get("effort"))
        else:
            j.set("type", "fixed")
            for tag in ("limit", "dynamics", "mimic", "safety_controller", "calibration"):
                for e in j.findall(tag):
                    j.remove(e)
    missing = set(ARM_JOINTS) - set(efforts)
    if missing:
        raise ValueError(f"URDF lacks arm joints {sorted(missing)}")
    for tag in ("gazebo", "transmission"):
        for e in root.findall(tag):
            root.remove(e)
    ext = ET.SubElement(root, "mujoco")
    ET.SubElement(
        ext,
        "compiler",
        {"discardvisual": "true", "fusestatic": "true", "balanceinertia": "true"},
    )
    return ET.tostring(root, encoding="unicode"), efforts, tool_T


@dataclass
class Pr2Arm:
    """A compiled PR2 right-arm model and what the examples need to know about it.

    Attributes
    ----------
    model : mujoco.MjModel
        7-DoF model, time step :data:`SIM_DT`, one motor actuator per joint.
    joint_names : tuple of str, length 7
        :data:`ARM_JOINTS`.
    effort_limit : ndarray, shape (7,)
        URDF effort limits, Nm.
    q_range : ndarray, shape (7, 2)
        Joint ranges, rad (continuous joints: :data:`CONTINUOUS_RANGE`).
    tool_site : int
        Id of the ``tool`` site (the URDF ``r_gripper_tool_frame``).
    tool_body : int
        Id of the body carrying the tool site (for external pushes).
    cb_coef : ndarray, shape (2, 9)
        Counterbalance coefficients (see :meth:`counterbalance`).
    """

    model: mujoco.MjModel
    joint_names: tuple[str, ...]
    effort_limit: np.ndarray
    q_range: np.ndarray
    tool_site: int
    tool_body: int
    cb_coef: np.ndarray = field(default_factory=lambda: np.zeros((2, 9)))

    @property
    def nv(self) -> int:
        """Number of joints (7)."""
        return int(self.model.nv)

    def counterbalance(self, q: np.ndarray) -> np.ndarray:
        """Passive counterbalance torque.

        Parameters
        ----------
        q : ndarray, shape (7,) or (n, 7)
            Joint angles, rad.

        Returns
        -------
        ndarray, same shape as ``q``
            Torque on each joint, Nm; non-zero on shoulder lift and upper-arm
            roll only.
        """
        q = np.asarray(q, dtype=np.float64)
        out = np.zeros_like(q)
        feats = _cb_features(q[..., 1], q[..., 2])
        out[..., 1:3] = feats @ self.cb_coef.T
        return out

    def new_data(self) -> mujoco.MjData:
        """A fresh ``MjData`` for :attr:`model`."""
        return mujoco.MjData(self.model)


def _cb_features(lift: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Trigonometric basis of the counterbalance, shape (..., 9)."""
    cl, sl, cr, sr = np.cos(lift), np.sin(lift), np.cos(roll), np.sin(roll)
    one = np.ones_like(cl)
    return np.stack([one, cl, sl, cr, sr, cl * cr, cl * sr, sl * cr, sl * sr], axis=-1)


def _fit_counterbalance(model: mujoco.MjModel, gain: float) -> np.ndarray:
    """Least-squares counterbalance cancelling ``gain`` x stretched-arm gravity."""
    data = mujoco.MjData(model)
    lifts = np.linspace(model.jnt_range[1, 0], model.jnt_range[1, 1], 25)
    rolls = np.linspace(model.jnt_range[2, 0], model.jnt_range[2, 1], 25)
    L, R = np.meshgrid(lifts, rolls, indexing="ij")
    G = np.empty((L.size, 2))
    for i, (lift, roll) in enumerate(zip(L.ravel(), R.ravel(), strict=True)):
        data.qpos[:] = 0.0
        data.qpos[1], data.qpos[2] = lift, roll
        data.qvel[:] = 0.0
        data.qacc[:] = 0.0
        mujoco.mj_inverse(model, data)
        G[i] = data.qfrc_inverse[1:3]  # torque holding the arm = gravity torque
    feats = _cb_features(L.ravel(), R.ravel())
    coef, *_ = np.linalg.lstsq(feats, gain * G, rcond=None)
    return coef.T


def build_arm(
    *,
    friction: np.ndarray | None = None,
    armature: np.ndarray | None = None,
    damping_scale: float = 1.0,
    counterbalance_gain: float = COUNTERBALANCE_GAIN,
    mass_scale: np.ndarray | None = None,
    urdf_path: str | Path | None = None,
) -> Pr2Arm:
    """Build the simulated PR2 right arm.

    Parameters
    ----------
    friction : ndarray, shape (7,), optional
        Coulomb friction, Nm; default :data:`COULOMB_FRICTION`.
    armature : ndarray, shape (7,), optional
        Rotor inertia, kg m^2; default :data:`ARMATURE`.
    damping_scale : float
        Multiplier on the URDF viscous damping (0 removes it).
    counterbalance_gain : float
        Fraction of the stretched arm's gravity the counterbalance cancels.
    mass_scale : ndarray, shape (7,), optional
        Multiplier on each moving link's mass and inertia (for nominal models).
    urdf_path : path, optional
        Override the URDF location (default: :func:`find_pr2_urdf`).

    Returns
    -------
    Pr2Arm
    """
    path = Path(urdf_path) if urdf_path is not None else find_pr2_urdf()
    text, efforts, tool_T = _prepared_urdf(path)
    spec = mujoco.MjSpec.from_string(text)
    spec.option.timestep = SIM_DT
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.modelname = "pr2_right_arm"

    friction = COULOMB_FRICTION if friction is None else np.asarray(friction, float)
    armature = ARMATURE if armature is None else np.asarray(armature, float)
    for arr, name in ((friction, "friction"), (armature, "armature")):
        if arr.shape != (7,) or np.any(arr < 0):
            raise ValueError(f"{name} must be 7 non-negative numbers, got {arr}")
    if damping_scale < 0:
        raise ValueError("damping_scale must be >= 0")

    for i, jname in enumerate(ARM_JOINTS):
        joint = spec.joint(jname)
        joint.frictionloss = float(friction[i])
        joint.armature = float(armature[i])
        joint.damping = float(joint.damping) * damping_scale
        act = spec.add_actuator()
        act.name = jname.replace("_joint", "_motor")
        act.target = jname
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        lim = efforts[jname]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [-lim, lim]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-lim, lim]
        act.gear[0] = 1.0

    wrist = spec.body(WRIST_LINK)
    site = wrist.add_site()
    site.name = "tool"
    site.pos = tool_T[:3, 3]
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, tool_T[:3, :3].ravel())
    site.quat = quat

    if mass_scale is not None:
        mass_scale = np.asarray(mass_scale, float)
        if mass_scale.shape != (7,) or np.any(mass_scale <= 0):
            raise ValueError("mass_scale must be 7 positive numbers")
    model = spec.compile()
    if mass_scale is not None:
        for i, jname in enumerate(ARM_JOINTS):
            b = model.jnt_bodyid[model.joint(jname).id]
            model.body_mass[b] *= mass_scale[i]
            model.body_inertia[b] *= mass_scale[i]

    names = tuple(model.joint(i).name for i in range(model.njnt))
    if names != ARM_JOINTS or model.nv != 7:
        raise RuntimeError(f"unexpected compiled joints {names}")
    q_range = model.jnt_range.copy()
    for i in range(7):
        if not model.jnt_limited[i]:
            q_range[i] = CONTINUOUS_RANGE
    site_id = model.site("tool").id
    arm = Pr2Arm(
        model=model,
        joint_names=names,
        effort_limit=np.array([efforts[j] for j in ARM_JOINTS]),
        q_range=q_range,
        tool_site=site_id,
        tool_body=int(model.site_bodyid[site_id]),
    )
    arm.cb_coef = _fit_counterbalance(model, counterbalance_gain)
    return arm


def nominal_arm(arm: Pr2Arm, rel_mass_error: float = 0.1, seed: int = 7) -> Pr2Arm:
    """The nominal rigid-body model a user would have identified.

    Link masses and inertias are perturbed by independent factors
    ``1 + rel_mass_error * u``, ``u ~ U(-1, 1)``; viscous damping, Coulomb
    friction and armature are absent; the counterbalance is the same design
    (fitted on the perturbed model, so its residual is also slightly off).

    Parameters
    ----------
    arm : Pr2Arm
        The true simulated arm (only used for its URDF location).
    rel_mass_error : float
        Relative mass/inertia error bound.
    seed : int
        Seed of the perturbation.

    Returns
    -------
    Pr2Arm
    """
    del arm
    rng = np.random.default_rng(seed)
    scale = 1.0 + rel_mass_error * rng.uniform(-1.0, 1.0, size=7)
    return build_arm(
        friction=np.zeros(7), armature=np.zeros(7), damping_scale=0.0, mass_scale=scale
    )


def inverse_dynamics(
    arm: Pr2Arm, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, data: mujoco.MjData | None = None
) -> np.ndarray:
    """Actuator torques that produce ``qdd`` at ``(q, qd)`` on ``arm``.

    Uses ``mj_inverse`` (which includes damping, friction constraints,
    armature and joint limits of the model) and removes the passive
    counterbalance torque, so the result is what the motors must apply.

    Parameters
    ----------
    arm : Pr2Arm
    q, qd, qdd : ndarray, shape (n, 7) or (7,)
    data : mujoco.MjData, optional
        Scratch data to reuse.

    Returns
    -------
    ndarray, same shape as ``q``
        Torques, Nm (not clipped to the effort limits).
    """
    q, qd, qdd = (np.asarray(a, dtype=np.float64) for a in (q, qd, qdd))
    single = q.ndim == 1
    q, qd, qdd = (np.atleast_2d(a) for a in (q, qd, qdd))
    if not (q.shape == qd.shape == qdd.shape) or q.shape[1] != 7:
        raise ValueError(f"q, qd, qdd must all be (n, 7); got {q.shape}, {qd.shape}, {qdd.shape}")
    data = mujoco.MjData(arm.model) if data is None else data
    out = np.empty_like(q)
    for i in range(q.shape[0]):
        data.qpos[:] = q[i]
        data.qvel[:] = qd[i]
        data.qacc[:] = qdd[i]
        mujoco.mj_inverse(arm.model, data)
        out[i] = data.qfrc_inverse
    out -= arm.counterbalance(q)
    return out[0] if single else out


def tool_position(arm: Pr2Arm, q: np.ndarray, data: mujoco.MjData | None = None) -> np.ndarray:
    """Forward kinematics of the tool site.

    Parameters
    ----------
    q : ndarray, shape (7,) or (n, 7)

    Returns
    -------
    ndarray, shape (3,) or (n, 3)
        Tool position in the world (base) frame, m.
    """
    q = np.asarray(q, dtype=np.float64)
    single = q.ndim == 1
    q = np.atleast_2d(q)
    data = mujoco.MjData(arm.model) if data is None else data
    out = np.empty((q.shape[0], 3))
    for i in range(q.shape[0]):
        data.qpos[:] = q[i]
        mujoco.mj_kinematics(arm.model, data)
        out[i] = data.site_xpos[arm.tool_site]
    return out[0] if single else out


__all__ = [
    "ARM_JOINTS",
    "ARMATURE",
    "COULOMB_FRICTION",
    "COUNTERBALANCE_GAIN",
    "SIM_DT",
    "Pr2Arm",
    "build_arm",
    "find_pr2_urdf",
    "inverse_dynamics",
    "nominal_arm",
    "tool_position",
]
