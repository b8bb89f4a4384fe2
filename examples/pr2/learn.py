"""Learning the PR2 inverse dynamics with greedygp, and the feed-forward wrappers.

One DTC+ME model per joint: :class:`greedygp.SparseGPRegressor` fitted on the
inputs ``[q, qd, qdd]`` (21-D) and the 7 joint torques as independent outputs
(each output has its own hyperparameters and active set; ``fit_time_`` gives
the training time per joint).  In the control loop the model is evaluated by
the C predictor :mod:`greedygp.realtime` when it is built, else by
``model.predict`` on one row.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from .arm import ARM_JOINTS, Pr2Arm, inverse_dynamics


@dataclass
class FitReport:
    """Training summary.

    Attributes
    ----------
    model : greedygp.SparseGPRegressor
    fit_time_s : ndarray, shape (7,)
        Training time per joint, s.
    n_train : int
    y_scale : ndarray, shape (7,), or None
        When set, the model was fitted on ``tau / y_scale`` and its predictions
        must be multiplied by it.
    """

    model: object
    fit_time_s: np.ndarray
    n_train: int
    y_scale: np.ndarray | None = None


class RigidBodyPriorMean:
    """A rigid-body model's inverse dynamics as a prior mean ``X -> tau``.

    The semi-parametric model of Nguyen-Tuong & Peters (2010): the GP learns the
    residual ``tau - f(X)`` of the rigid-body torques ``f``.

    Parameters
    ----------
    arm : Pr2Arm
        The model to invert (the nominal rigid-body model).
    """

    def __init__(self, arm: Pr2Arm) -> None:
        import mujoco

        self.arm = arm
        self._data = mujoco.MjData(arm.model)

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Torques, shape (n, 7), for inputs ``[q, qd, qdd]`` of shape (n, 21)."""
        X = np.asarray(X, dtype=np.float64)
        return inverse_dynamics(self.arm, X[:, :7], X[:, 7:14], X[:, 14:], data=self._data)


class JointPriorMean:
    """One joint's column of a 7-output prior mean, in that joint's output scale.

    Parameters
    ----------
    prior_mean : callable
        ``X (n, 21) -> tau (n, 7)``.
    joint : int
        Column, 0..6.
    scale : float
        The joint's output scale (``FitReport.y_scale``; 1 when unscaled).
    """

    def __init__(self, prior_mean: Callable[[np.ndarray], np.ndarray], joint: int,
                 scale: float = 1.0) -> None:
        self.prior_mean = prior_mean
        self.joint = joint
        self.scale = float(scale)

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """``prior_mean(X)[:, joint] / scale``, shape (n,)."""
        return np.asarray(self.prior_mean(X))[:, self.joint] / self.scale


def _checked_inputs(X: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``X`` (n, 21) and ``tau`` (n, 7) as float64, or a ValueError naming the shape."""
    X = np.asarray(X, dtype=np.float64)
    tau = np.asarray(tau, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 21:
        raise ValueError(f"X must be (n, 21) = [q, qd, qdd], got {X.shape}")
    if tau.shape != (X.shape[0], 7):
        raise ValueError(f"tau must be (n, 7), got {tau.shape}")
    return X, tau


def _output_scale(
    tau: np.ndarray, noise_frac: float | None
) -> tuple[np.ndarray, np.ndarray | None, float | None]:
    """Targets, output scale and initial noise variance for ``noise_frac``.

    With ``noise_frac`` the torques are divided by their standard deviations, so
    that the initial noise variance ``noise_frac`` is that fraction of each joint's
    torque variance; without it the torques and greedygp's default stay.
    """
    if noise_frac is None:
        return tau, None, None
    if not 0 < noise_frac < 1:
        raise ValueError("noise_frac must be in (0, 1)")
    y_scale = tau.std(axis=0)
    return tau / y_scale, y_scale, float(noise_frac)


def _data_digest_path(path: Path) -> Path:
    """The file beside a joint's model file that holds the digest of its training data."""
    return path.with_name(path.name + ".data-sha256")


def _data_digest(inputs: hashlib._Hash, y: np.ndarray) -> str:
    """SHA-256 of the inputs (``inputs``: a hash of ``X`` already) and one joint's targets."""
    h = inputs.copy()
    h.update(np.ascontiguousarray(y, dtype=np.float64).tobytes())
    return h.hexdigest()


def _load_checkpoint(path: Path | None, params: dict, n_rows: int,
                     lengthscale: np.ndarray | None, prior_mean: JointPriorMean | None,
                     digest: str | None = None):
    """The joint's saved model if it was fitted on ``n_rows`` rows with ``params``, else None.

    A saved model is reused only with the same initial length scales (files written
    before greedygp kept array parameters hold none, so theirs count as the default),
    with the same use of a prior mean and, when its data digest is beside it
    (:func:`_data_digest_path`), on the same data: as many rows of other data (a data
    file collected again with another sensing model, a robot's logs put in place of the
    simulated ones) used to give back the model of the old data. Files written before
    the digests existed have none and are reused on the options alone.
    """
    import greedygp

    if path is None or not path.exists():
        return None
    digest_path = _data_digest_path(path)
    if digest is not None and digest_path.exists() and digest_path.read_text().strip() != digest:
        return None
    saved = greedygp.load(path)
    stored = saved.get_params().get("lengthscale")
    if (stored is None) != (lengthscale is None) or (
        lengthscale is not None and not np.array_equal(np.asarray(stored), lengthscale)
    ):
        return None
    if bool(getattr(saved, "_prior_mean_required", False)) != (prior_mean is not None):
        return None
    if saved.n_samples_ != n_rows or any(saved.get_params()[k] != v for k, v in params.items()):
        return None
    if prior_mean is not None:
        saved.prior_mean = prior_mean
    return saved


def _save_checkpoint(model, path: Path, digest: str | None) -> None:
    """Save a joint's model with the digest of its data beside it.

    The old digest goes first: a kill before the new model is in place then leaves
    the old model without a digest (reused on its options alone, as before digests
    existed) rather than the old model under the new data's digest, and a kill after
    it leaves the new model without one.
    """
    digest_path = _data_digest_path(path)
    digest_path.unlink(missing_ok=True)
    path.unlink(missing_ok=True)
    model.save(path)
    if digest is not None:
        tmp = digest_path.with_name(f".{digest_path.name}.{os.getpid()}.tmp")
        tmp.write_text(digest + "\n")
        os.replace(tmp, digest_path)


def _fit_joint(X: np.ndarray, y: np.ndarray, params: dict, joint: str, bar, per_joint: int,
               **estimator_options):
    """Fit one joint's ``SparseGPRegressor``, moving ``bar`` at each EM step."""
    import greedygp

    done = {"n": 0}

    def callback(p) -> None:
        if p.stage in ("m_step", "done"):
            bar.set_postfix_str(f"{joint} m={p.n_active}")
            target = min(p.em_iteration + (p.stage == "done"), per_joint)
            if target > done["n"]:
                bar.update(target - done["n"])
                done["n"] = target

    model = greedygp.SparseGPRegressor(**params, callback=callback, **estimator_options)
    model.fit(X, y)
    # the progress bar's callback is not a model parameter (a saved file cannot hold it)
    model.set_params(callback=None)
    bar.update(per_joint - done["n"])
    model.callback = model.checkpoint = None
    return model


def _fit_joint_resumably(X: np.ndarray, y: np.ndarray, params: dict, joint: str, bar,
                         per_joint: int, log_dir: Path | None, **estimator_options):
    """:func:`_fit_joint` with its M-step evaluations logged in ``log_dir``.

    Returns the model and whether ``log_dir`` holds its log (to remove once the
    model is saved).

    A joint interrupted earlier continues from its evaluation log (and equals the
    uninterrupted fit); a log written for other data or options, or a damaged one,
    is removed and the joint fitted afresh; a log another process is writing (the
    same joint fitted twice at once) is left alone and this fit keeps none.
    """
    from greedygp.checkpoint import CheckpointBusyError, CheckpointError

    if log_dir is None:
        return _fit_joint(X, y, params, joint, bar, per_joint, **estimator_options), False
    try:
        return _fit_joint(X, y, params, joint, bar, per_joint, checkpoint=log_dir,
                          **estimator_options), True
    except CheckpointBusyError as exc:
        print(f"[learn] {joint}: {exc}; fitting without an evaluation log")
        return _fit_joint(X, y, params, joint, bar, per_joint, **estimator_options), False
    except CheckpointError as exc:
        print(f"[learn] {joint}: evaluation log not reused ({exc})")
        shutil.rmtree(log_dir, ignore_errors=True)
        return _fit_joint(X, y, params, joint, bar, per_joint, checkpoint=log_dir,
                          **estimator_options), True


def fit_inverse_dynamics(
    X: np.ndarray,
    tau: np.ndarray,
    *,
    n_active: int = 1000,
    n_em_iter: int = 10,
    batch_size: int = 32,
    optimize_max_samples: int | None = None,
    random_state: int = 0,
    progress: bool = True,
    lengthscale: np.ndarray | None = None,
    noise_frac: float | None = None,
    checkpoint_dir: str | Path | None = None,
    blas_threads: int | None = None,
    prior_mean: Callable[[np.ndarray], np.ndarray] | None = None,
    joints: Sequence[int] | None = None,
) -> FitReport | None:
    """Fit one DTC+ME sparse GP per joint with greedygp's own API.

    Each joint is one single-output :class:`greedygp.SparseGPRegressor` (seeded
    ``random_state + joint``); the seven are joined by
    :func:`greedygp.stack_outputs` into the one 7-output model the controller
    loads. With ``checkpoint_dir`` each joint's model is saved as soon as it is
    fitted (with the SHA-256 of its training data beside it,
    ``<joint name>.ggp.data-sha256``), and a joint whose file is already there, fitted
    on the same data with the same options (initial length scales included), is loaded
    instead of refitted; the joint in progress logs its M-step evaluations in
    ``<joint name>.evaluations/`` (:mod:`greedygp.checkpoint`, removed once the joint's
    file is written), so an interrupted run continues that joint from its last logged
    evaluation and loses only the selections and rebuilds re-run to reach it.

    Parameters
    ----------
    X : ndarray, shape (n, 21)
        ``[q, qd, qdd]``.
    tau : ndarray, shape (n, 7)
        Applied torques.
    n_active : int
        Active-set size ``m`` per joint (paper: 1000).
    n_em_iter : int
        Generalised EM steps (paper: 10).
    batch_size : int
        Points inserted per block (greedygp option; 1 is the paper exactly).
    optimize_max_samples : int, optional
        greedygp option: rows evaluated per M-step (``None``: all rows).
    random_state : int
    progress : bool
        Show a tqdm bar over joints and EM steps.
    lengthscale : ndarray, shape (21,), optional
        Initial SE-ARD length scales in input units (``None``: greedygp's default).
    noise_frac : float, optional
        Initial noise variance as a fraction of each joint's torque variance
        (``None``: greedygp's default, half the variance). The torques are then
        divided by their standard deviations first (``FitReport.y_scale``).
    checkpoint_dir : path, optional
        Folder for the per-joint model files ``<joint name>.ggp`` and the evaluation
        log of the joint in progress.
    blas_threads : int, optional
        Passed to the estimator (``None``: the BLAS default).
    prior_mean : callable, optional
        ``X (n, 21) -> tau (n, 7)``, e.g. :class:`RigidBodyPriorMean`: each joint's
        GP learns the residual ``tau - prior_mean(X)`` of its column and adds it
        back at prediction (``prior_mean=`` of the estimator). The model file
        predicts only the residual; :class:`GPFeedforward` adds the prior mean.
    joints : sequence of int, optional
        Fit only these joints (indices 0-6 into ``ARM_JOINTS``) into
        ``checkpoint_dir`` and return None. Processes given disjoint joints and the
        same ``checkpoint_dir`` share a machine's cores; a later call without
        ``joints`` reads their files back and fits whatever is missing.

    Returns
    -------
    FitReport, or None with ``joints``
    """
    import greedygp

    X, tau = _checked_inputs(X, tau)
    tau, y_scale, noise_var = _output_scale(tau, noise_frac)
    folder = None if checkpoint_dir is None else Path(checkpoint_dir)
    if joints is not None:
        joints = sorted({int(j) for j in joints})
        if folder is None:
            raise ValueError("joints= fits into checkpoint_dir; give checkpoint_dir")
        if not joints or joints[0] < 0 or joints[-1] >= len(ARM_JOINTS):
            raise ValueError(f"joints must be indices 0-{len(ARM_JOINTS) - 1}, got {joints}")
    to_fit = range(len(ARM_JOINTS)) if joints is None else joints
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)

    inputs = hashlib.sha256(np.ascontiguousarray(X).tobytes()) if folder is not None else None
    per_joint = n_em_iter + 1
    bar = tqdm(total=len(to_fit) * per_joint, desc="fit", unit="step", disable=not progress)
    models = []
    for j in to_fit:
        joint = ARM_JOINTS[j]
        params = dict(
            n_active=n_active,
            criterion="me",
            batch_size=batch_size,
            n_em_iter=n_em_iter,
            optimize_max_samples=optimize_max_samples,
            random_state=random_state + j,
            noise_var=noise_var,
        )
        joint_prior = None if prior_mean is None else JointPriorMean(
            prior_mean, j, 1.0 if y_scale is None else y_scale[j])
        path = None if folder is None else folder / f"{joint}.ggp"
        digest = None if inputs is None else _data_digest(inputs, tau[:, j])
        model = _load_checkpoint(path, params, X.shape[0], lengthscale, joint_prior, digest)
        if model is not None:
            bar.update(per_joint)
        else:
            log_dir = None if folder is None else folder / f"{joint}.evaluations"
            model, logged = _fit_joint_resumably(
                X, tau[:, j], params, joint, bar, per_joint, log_dir, lengthscale=lengthscale,
                blas_threads=blas_threads, prior_mean=joint_prior)
            if path is not None:
                _save_checkpoint(model, path, digest)
            if logged and log_dir is not None:
                shutil.rmtree(log_dir, ignore_errors=True)
        models.append(model)
    bar.close()
    if joints is not None:
        return None
    model = greedygp.stack_outputs(models)
    times = np.asarray(model.fit_time_, dtype=np.float64)
    return FitReport(model=model, fit_time_s=times, n_train=X.shape[0], y_scale=y_scale)


class GPFeedforward:
    """The learned model as a feed-forward ``(q_d, qd_d, qdd_d) -> tau_ff``.

    Parameters
    ----------
    model : greedygp.SparseGPRegressor
        Fitted with 7 outputs on ``[q, qd, qdd]``.
    model_path : path, optional
        The model saved with ``model.save``; when given and the C predictor
        :mod:`greedygp.realtime` is available, prediction goes through it.
    y_scale : ndarray, shape (7,), optional
        Output scale (see :class:`FitReport`).
    prior_mean : callable, optional
        ``X (n, 21) -> tau (n, 7)`` in torque units, the prior mean the model was
        fitted with (:func:`fit_inverse_dynamics`). The C predictor returns the
        residual alone, so it is added here; ``model.predict`` includes it already.

    Attributes
    ----------
    backend : str
        ``"greedygp.realtime (C)"`` or ``"SparseGPRegressor.predict"``.
    """

    def __init__(self, model: object, model_path: str | Path | None = None,
                 y_scale: np.ndarray | None = None,
                 prior_mean: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        self.model = model
        self.y_scale = None if y_scale is None else np.asarray(y_scale, dtype=np.float64)
        self.prior_mean = prior_mean
        self._x = np.empty(21)
        self._rt = None
        self.backend = "SparseGPRegressor.predict"
        if model_path is not None:
            try:
                from greedygp.realtime import RealtimePredictor

                # the C library computes the residual's mean; prior_mean(X) is added
                # in predict_batch after the output scale (a file that requires a
                # prior mean and gets none is refused: PriorMeanRequiredError)
                self._rt = RealtimePredictor.load(
                    model_path, prior_mean=None if prior_mean is None else "residual")
                self.backend = "greedygp.realtime (C)"
            except (ImportError, RuntimeError, OSError):
                self._rt = None

    def __call__(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Torques, shape (7,), for one desired state (each shape (7,))."""
        x = self._x
        x[:7], x[7:14], x[14:] = q, qd, qdd
        return self.predict_batch(x[None, :])[0]

    def predict_batch(self, X: np.ndarray) -> np.ndarray:
        """Torques for many inputs ``[q, qd, qdd]`` of shape (n, 21), shape (n, 7)."""
        X = np.asarray(X, dtype=np.float64)
        if self._rt is None:
            out = self.model.predict(X)
            return out if self.y_scale is None else out * self.y_scale
        out = self._rt.predict(X[0]) if len(X) == 1 else self._rt.predict_batch(X)
        out = np.atleast_2d(out)
        if self.y_scale is not None:
            out = out * self.y_scale
        return out if self.prior_mean is None else out + self.prior_mean(X)


def nominal_predict(nominal: Pr2Arm, X: np.ndarray) -> np.ndarray:
    """Rigid-body nominal model's torques for inputs ``[q, qd, qdd]``, shape (n, 7)."""
    X = np.asarray(X, dtype=np.float64)
    return inverse_dynamics(nominal, X[:, :7], X[:, 7:14], X[:, 14:])


def time_per_cycle(ff, X: np.ndarray) -> np.ndarray:
    """Wall time of single-row feed-forward calls, s, one per row of ``X`` (n, 21)."""
    out = np.empty(len(X))
    for i, x in enumerate(X):
        t0 = time.perf_counter()
        ff(x[:7], x[7:14], x[14:])
        out[i] = time.perf_counter() - t0
    return out


__all__ = [
    "FitReport",
    "GPFeedforward",
    "JointPriorMean",
    "RigidBodyPriorMean",
    "fit_inverse_dynamics",
    "nominal_predict",
    "time_per_cycle",
]
