"""Online updates of a DTC posterior (DESIGN §8): rows in, old rows never needed.

With the active set ``I``, ``L = chol(K_I)`` and the hyperparameters fixed, the DTC
posterior depends on the data only through

=========  =========  ==================================================================
symbol     shape      meaning
=========  =========  ==================================================================
``S``      [m, m]     ``V W V^T``, the (forgetting-weighted) data term of ``M``
``r``      [m]        ``V W y``
``M``      [m, m]     ``sn2 I + S`` (the prior ``sn2 I`` is never down-weighted)
``L_M``    [m, m]     ``chol(M)``, lower
``b``      [m]        ``L_M^-1 r``
``a``      [m]        ``L^-T L_M^-T b``, the prediction vector (eq. 6)
=========  =========  ==================================================================

with ``V = L^-1 K_{I,.}`` and ``W`` the row weights (all 1 without forgetting). A new
row ``(x, y)`` gives ``v = L^-1 k_I(x)``; then ``S <- lambda S + v v^T`` and
``r <- lambda r + v y``.

* ``lambda = 1`` (exact, the default): ``L_M`` and ``b`` are updated together by one
  sweep of Givens rotations per row (``[L_M^T; v^T]`` re-triangularised, the same
  rotations applied to ``[b; y]``), ``O(m^2)`` per row; a block of more than
  :data:`REFACTOR_BLOCK` rows refactors ``M`` instead (``O(t m^2 + m^3)``).
* ``lambda < 1``: ``S`` and ``r`` are kept and ``M = sn2 I + S`` is refactored once per
  call (``O(t m^2 + m^3)``), so only the data terms decay. Scaling ``M`` by lambda
  before a low-rank update would shrink the prior too (covariance wind-up).

Growth (``max_active``) adds a row ``x`` to ``I`` when its error ``|y - mu|`` (the
paper's ME criterion, eq. 10, applied online) and its conditional variance
``p = k(x, x) - ||v||^2`` are both large. The rows seen before are only summarised
through ``S``, which knows them in the old basis alone, so the new basis direction
starts with **no data** behind it: ``S <- [[S, 0], [0, 0]]``, ``r <- [r; 0]``. This is
the projection of the old rows' information onto the old span (as in Csató and
Opper's sparse online GP, where the old posterior is extended by the prior
conditional of the new point); it leaves the predictive mean unchanged at the
moment of insertion, and every later row is used exactly. Once ``max_active`` is
reached, a point is added as before and then the active point with the smallest
score ``eps_i = |a_i| / [K_I^-1]_ii`` is removed (Csató and Opper 2002, "Sparse
on-line Gaussian processes", Neural Computation 14(3), eq. 30 with the mean
term): the change of the predictive mean, in the RKHS norm, caused by deleting
point ``i``. It is chosen because it scores exactly what the controller uses, the
mean, from quantities the state already holds. Removing a point is exact given
``S`` (``K_{I',.} = P L V``, so ``S' = T S T^T`` with ``T = L'^-1 P L``) and costs
``O(m^3)``.

Hyperparameters online (``buffer_size``): a :class:`RowBuffer` keeps the last rows
(standardised) and :func:`buffer_m_step` runs the M-step (eq. 13, L-BFGS-B on the DTC
NLL) on them with the current active inputs fixed. New hyperparameters change ``L``
and ``V``, so ``S`` and ``r`` cannot be carried over: :func:`state_from_rows` rebuilds
them **from the buffer rows alone** (forgetting-weighted by their age). The summary
of the rows older than the buffer is **dropped**, not re-projected: it is a sum of
``v v^T`` under the old kernel, and no linear map of it gives the same rows under
another kernel (the rows themselves are gone). Dropping is the consistent choice:
the posterior is then exactly the batch DTC of the buffer rows under the new
hyperparameters, the rows the M-step was fitted to; with a buffer that holds every
row seen it is the batch refit of all rows.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from ._linalg import jittered_cholesky, solve_lower, solve_upper_from_lower, tolerances
from ._optimize import OptimizerRecord
from .dtc import negative_log_likelihood
from .em import minimize_nll
from .kernels import Hyperparameters
from .predictor import OutputPredictor

__all__ = [
    "ONLINE_LOCK",
    "REFACTOR_BLOCK",
    "GrowthRule",
    "OnlineDTC",
    "RowBuffer",
    "buffer_m_step",
    "check_rows",
    "state_from_rows",
]

#: Serialises what changes an estimator's online state: ``partial_fit`` holds it for
#: its update, an online M-step only for replaying the last few rows and the swap.
#: Module-level (not per model) so that models stay picklable.
ONLINE_LOCK = threading.RLock()

#: Blocks with more rows than this refactor ``M`` (BLAS-3) instead of one Givens sweep
#: per row; both are exact.
REFACTOR_BLOCK = 8


@dataclass(frozen=True)
class GrowthRule:
    """When a new row joins the active set.

    Attributes
    ----------
    max_active : int
        Budget ``m_max``; once reached, the Csató–Opper replacement rule applies.
    error : float
        A row qualifies when ``|y - mu| > error * sqrt(sn2)`` (standardised units).
    variance : float
        ... and when ``p = k(x, x) - ||L^-1 k_I(x)||^2 > variance * sf2``.
    """

    max_active: int
    error: float = 2.0
    variance: float = 0.05

    def __post_init__(self) -> None:
        if self.max_active < 1:
            raise ValueError(f"max_active must be a positive integer, got {self.max_active!r}")
        if not (math.isfinite(self.error) and self.error >= 0):
            raise ValueError(f"growth_error must be a finite number >= 0, got {self.error!r}")
        if not (0.0 <= self.variance < 1.0):
            raise ValueError(f"growth_variance must be in [0, 1), got {self.variance!r}")


def check_rows(Z: np.ndarray, y: np.ndarray, n_features: int) -> None:
    """Raise ``ValueError`` naming the problem unless ``Z`` (t, d) and ``y`` (t,) are usable."""
    if Z.ndim != 2 or Z.shape[1] != n_features:
        raise ValueError(f"expected rows with {n_features} features, got shape {Z.shape}")
    if y.shape != (Z.shape[0],):
        raise ValueError(f"expected {Z.shape[0]} targets, got shape {y.shape}")
    bad = ~np.isfinite(Z).all(axis=1) | ~np.isfinite(y)
    if bad.any():
        raise ValueError(
            f"rows must be finite: {int(bad.sum())} row(s) hold NaN or inf "
            f"(first at index {int(np.flatnonzero(bad)[0])})"
        )


class OnlineDTC:
    """The online DTC state of one output (standardised units).

    Parameters
    ----------
    hyperparameters : Hyperparameters
    active_inputs : ndarray of shape (m, d)
        ``X_I``.
    chol_active : ndarray of shape (m, m)
        ``L``.
    chol_m : ndarray of shape (m, m)
        ``L_M``.
    b : ndarray of shape (m,)
        ``L_M^-1 r``.
    forgetting : float
        ``lambda`` in (0, 1].
    growth : GrowthRule or None
        ``None``: the active set stays fixed.
    """

    def __init__(
        self,
        hyperparameters: Hyperparameters,
        active_inputs: np.ndarray,
        chol_active: np.ndarray,
        chol_m: np.ndarray,
        b: np.ndarray,
        *,
        forgetting: float = 1.0,
        growth: GrowthRule | None = None,
    ):
        if not (0.0 < forgetting <= 1.0):
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}")
        self.hyperparameters = hyperparameters
        self.kernel = hyperparameters.kernel()
        self.noise_var = hyperparameters.noise_var
        self.forgetting = float(forgetting)
        self.growth = growth
        self.active_inputs = np.array(active_inputs, dtype=np.float64)
        self.L = np.tril(np.asarray(chol_active, dtype=np.float64))
        self.L_M = np.tril(np.asarray(chol_m, dtype=np.float64))
        self.b = np.array(b, dtype=np.float64)
        # S = L_M L_M^T - sn2 I and r = L_M b: what the fit's rows contributed
        self.S = self.L_M @ self.L_M.T
        self.S[np.diag_indices_from(self.S)] -= self.noise_var
        self.r = self.L_M @ self.b
        self.tol = tolerances(np.float64)

    @classmethod
    def from_predictor(
        cls,
        predictor: OutputPredictor,
        b: np.ndarray | None = None,
        **options,
    ) -> OnlineDTC:
        """From a fitted output; ``b`` is recovered as ``L_M^T L^T a`` when not given."""
        if predictor.chol_active is None or predictor.chol_m is None:
            raise ValueError(
                "online updates need the Cholesky factors; this model was saved without "
                "them (save(include_variance=False))"
            )
        if b is None:
            b = predictor.chol_m.T @ (predictor.chol_active.T @ predictor.alpha)
        return cls(
            predictor.hyperparameters,
            predictor.active_inputs,
            predictor.chol_active,
            predictor.chol_m,
            b,
            **options,
        )

    # ----------------------------------------------------------------- views
    @property
    def m(self) -> int:
        return int(self.b.shape[0])

    def prediction_vector(self) -> np.ndarray:
        """``a = L^-T L_M^-T b`` [m] (eq. 6)."""
        return solve_upper_from_lower(self.L, solve_upper_from_lower(self.L_M, self.b))

    def predictor(self, y_mean: float, y_scale: float) -> OutputPredictor:
        """An :class:`OutputPredictor` of the current state (arrays copied)."""
        return OutputPredictor(
            hyperparameters=self.hyperparameters,
            active_inputs=self.active_inputs.copy(),
            alpha=self.prediction_vector(),
            chol_active=self.L.copy(),
            chol_m=self.L_M.copy(),
            y_mean=float(y_mean),
            y_scale=float(y_scale),
        )

    def basis(self, Z: np.ndarray) -> np.ndarray:
        """``V_t = L^-1 K_{I,t}`` [m, t] for standardised rows ``Z`` (t, d)."""
        K = self.kernel.evaluate(self.active_inputs, Z)
        return solve_lower(self.L, K)

    # --------------------------------------------------------------- update
    def update(self, Z: np.ndarray, y: np.ndarray) -> None:
        """Add rows ``Z`` (t, d), ``y`` (t,) (standardised, already checked finite).

        All-or-nothing: on an exception the state is left as it was.
        """
        if Z.shape[0] == 0:
            return
        if self.growth is not None:
            snapshot = self._arrays()
            try:
                for row in range(Z.shape[0]):
                    self._update_growing(Z[row], float(y[row]))
            except BaseException:  # Ctrl-C too
                self._restore_arrays(snapshot)
                raise
            return
        V = self.basis(Z)
        if self.forgetting < 1.0 or Z.shape[0] > REFACTOR_BLOCK:
            S, r = self._accumulated(V, y)
            L_M, b = self._factor(S, r)
            self.S, self.r, self.L_M, self.b = S, r, L_M, b
            return
        L_M, b = self.L_M.copy(), self.b.copy()
        for row in range(V.shape[1]):
            givens_update(L_M, b, V[:, row], float(y[row]))
        self.S = self.S + V @ V.T
        self.r = self.r + V @ y
        self.L_M, self.b = L_M, b

    def _accumulated(self, V: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``lambda^t S + V diag(w) V^T`` and ``lambda^t r + V (w y)``, ``w_j = lambda^(t-1-j)``."""
        t = V.shape[1]
        lam = self.forgetting
        weights = lam ** np.arange(t - 1, -1, -1, dtype=np.float64)
        Vw = V * weights
        return lam**t * self.S + Vw @ V.T, lam**t * self.r + Vw @ y

    def _factor(self, S: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``L_M = chol(sn2 I + S)`` and ``b = L_M^-1 r``."""
        M = S.copy()
        M[np.diag_indices_from(M)] += self.noise_var
        L_M, _ = jittered_cholesky(M)
        return L_M, solve_lower(L_M, r)

    def _arrays(self) -> tuple:
        return (self.active_inputs, self.L, self.L_M, self.b, self.S, self.r)

    def _restore_arrays(self, arrays: tuple) -> None:
        self.active_inputs, self.L, self.L_M, self.b, self.S, self.r = arrays

    # --------------------------------------------------------------- growth
    def _update_growing(self, z: np.ndarray, y: float) -> None:
        """One row with the growth rule (arrays replaced, never modified in place)."""
        rule = self.growth
        assert rule is not None
        k = self.kernel.evaluate(self.active_inputs, z[None, :])[:, 0]
        v = solve_lower(self.L, k)
        mu = float(k @ self.prediction_vector())
        p = self.kernel.signal_var - float(v @ v)
        grows = (
            abs(y - mu) > rule.error * math.sqrt(self.noise_var)
            and p > max(rule.variance, self.tol.variance) * self.kernel.signal_var
        )
        if grows:
            self._insert(z, v, p)
            v = np.append(v, math.sqrt(p))  # the new point's own basis value
        lam = self.forgetting
        S = lam * self.S + np.outer(v, v)
        r = lam * self.r + v * y
        if lam < 1.0:
            self.L_M, self.b = self._factor(S, r)
        else:
            L_M, b = self.L_M.copy(), self.b.copy()
            givens_update(L_M, b, v, y)
            self.L_M, self.b = L_M, b
        self.S, self.r = S, r
        if grows and self.m > rule.max_active:
            self._remove(self.replacement_index())

    def _insert(self, z: np.ndarray, v: np.ndarray, p: float) -> None:
        """Append ``z`` to ``I`` with no data behind the new direction (see module doc)."""
        m = self.m
        L = np.zeros((m + 1, m + 1))
        L[:m, :m] = self.L
        L[m, :m] = v
        L[m, m] = math.sqrt(p)
        L_M = np.zeros((m + 1, m + 1))
        L_M[:m, :m] = self.L_M
        L_M[m, m] = math.sqrt(self.noise_var)
        S = np.zeros((m + 1, m + 1))
        S[:m, :m] = self.S
        self.active_inputs = np.vstack([self.active_inputs, z[None, :]])
        self.L, self.L_M, self.S = L, L_M, S
        self.b = np.append(self.b, 0.0)
        self.r = np.append(self.r, 0.0)

    def replacement_scores(self) -> np.ndarray:
        """Csató–Opper scores ``eps_i = |a_i| / [K_I^-1]_ii`` [m]; the smallest goes."""
        L_inv = solve_lower(self.L, np.eye(self.m))
        diag_k_inv = np.einsum("ij,ij->j", L_inv, L_inv)
        return np.abs(self.prediction_vector()) / diag_k_inv

    def replacement_index(self) -> int:
        return int(np.argmin(self.replacement_scores()))

    def _remove(self, index: int) -> None:
        """Delete active point ``index``; exact given ``S`` (module doc), ``O(m^3)``."""
        keep = np.delete(np.arange(self.m), index)
        X_I = self.active_inputs[keep]
        L_new, _ = jittered_cholesky(self.kernel.evaluate(X_I, X_I))
        T = solve_lower(L_new, self.L[keep])  # [m-1, m], T = L'^-1 P L
        S = T @ self.S @ T.T
        S = 0.5 * (S + S.T)
        r = T @ self.r
        L_M, b = self._factor(S, r)
        self.active_inputs, self.L, self.S, self.r, self.L_M, self.b = X_I, L_new, S, r, L_M, b


def givens_update(L_M: np.ndarray, b: np.ndarray, v: np.ndarray, y: float) -> None:
    """In place: ``L_M <- chol(L_M L_M^T + v v^T)`` and ``b <- L_M'^-1 (L_M b + v y)``.

    One sweep of Givens rotations re-triangularises ``[L_M^T; v^T]`` (m + 1, m); the
    same rotations applied to ``[b; y]`` give the new ``b`` (the least-squares form of
    ``M b = r``). ``O(m^2)``.

    Parameters
    ----------
    L_M : ndarray of shape (m, m)
        Lower triangular, overwritten.
    b : ndarray of shape (m,)
        Overwritten.
    v : ndarray of shape (m,)
        Not modified.
    y : float
    """
    w = np.array(v, dtype=np.float64)
    eta = float(y)
    m = w.shape[0]
    for k in range(m):
        lkk = L_M[k, k]
        wk = w[k]
        if wk == 0.0:
            continue
        rho = math.hypot(lkk, wk)
        c, s = lkk / rho, wk / rho
        L_M[k, k] = rho
        if k + 1 < m:
            column = L_M[k + 1 :, k].copy()
            tail = w[k + 1 :]
            L_M[k + 1 :, k] = c * column + s * tail
            w[k + 1 :] = c * tail - s * column
        bk = b[k]
        b[k] = c * bk + s * eta
        eta = c * eta - s * bk


class RowBuffer:
    """A bounded ring buffer of the last rows (standardised inputs and targets).

    Parameters
    ----------
    capacity : int
        Most rows kept.
    n_features, n_outputs : int

    Attributes
    ----------
    total : int
        Rows ever appended (a stamp: :meth:`since` returns the rows after one).
    """

    def __init__(self, capacity: int, n_features: int, n_outputs: int):
        if capacity < 1:
            raise ValueError(f"buffer_size must be a positive integer, got {capacity!r}")
        self.capacity = int(capacity)
        self.Z = np.zeros((self.capacity, n_features))
        self.Y = np.zeros((self.capacity, n_outputs))
        self.total = 0

    def __len__(self) -> int:
        return min(self.total, self.capacity)

    def append(self, Z: np.ndarray, Y: np.ndarray) -> None:
        """Add rows ``Z`` (t, d) and ``Y`` (t, k); the oldest go once full."""
        t = Z.shape[0]
        kept = min(t, self.capacity)  # of a block longer than the buffer, the last rows
        slots = (self.total + t - kept + np.arange(kept)) % self.capacity
        self.Z[slots] = Z[t - kept :]
        self.Y[slots] = Y[t - kept :]
        self.total += t

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the rows held, oldest first: ``Z`` (n, d), ``Y`` (n, k)."""
        return self.since(self.total - len(self))

    def since(self, stamp: int) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the rows appended after ``total`` was ``stamp`` (oldest first).

        Raises ``ValueError`` if some of them have already left the buffer.
        """
        if stamp < self.total - len(self) or stamp > self.total:
            raise ValueError(
                f"rows after {stamp} are no longer all in the buffer "
                f"(it holds rows {self.total - len(self)} to {self.total})"
            )
        slots = np.arange(stamp, self.total) % self.capacity
        return self.Z[slots].copy(), self.Y[slots].copy()


def buffer_m_step(
    Z: np.ndarray,
    y: np.ndarray,
    active_inputs: np.ndarray,
    hyperparameters: Hyperparameters,
    *,
    max_iter: int,
    chunk_size: int = 8192,
    record: OptimizerRecord | None = None,
) -> tuple[Hyperparameters, bool]:
    """The M-step (eq. 13) on buffered rows with the active inputs fixed.

    Bounded L-BFGS-B on the DTC NLL (eq. 4 / corrected eq. 11) of ``Z``, ``y`` with
    the inducing inputs ``active_inputs``, which need not be rows of ``Z``.

    Parameters
    ----------
    Z : ndarray of shape (n, d)
        Standardised inputs.
    y : ndarray of shape (n,)
        Standardised targets.
    active_inputs : ndarray of shape (m, d)
    hyperparameters : Hyperparameters
        Starting point.
    max_iter : int
    chunk_size : int
    record : OptimizerRecord or None
        Counts this run (its status, message, failed evaluations and acceptance), as
        :func:`greedygp.em.m_step` does.

    Returns
    -------
    hyperparameters : Hyperparameters
        The new point, or the old one when no step lowered the NLL.
    accepted : bool
    """
    dummy_active = np.arange(active_inputs.shape[0])

    def nll(theta: np.ndarray, precision: np.dtype) -> tuple[float, np.ndarray]:
        return negative_log_likelihood(
            theta,
            Z,
            y,
            dummy_active,
            chunk_size=chunk_size,
            dtype=precision,
            active_inputs=active_inputs,
            kernel_name=hyperparameters.kernel_name,
        )

    # the same bounds on log hyperparameters, and the same acceptance, as the batch fit
    result, accepted, _ = minimize_nll(
        nll, hyperparameters.to_vector(), np.dtype(np.float64), max_iter=int(max_iter)
    )
    if record is not None:
        record.add(result, accepted)
    if accepted:
        return hyperparameters.with_vector(result.x), True
    return hyperparameters, False


def state_from_rows(
    hyperparameters: Hyperparameters,
    active_inputs: np.ndarray,
    Z: np.ndarray,
    y: np.ndarray,
    *,
    forgetting: float = 1.0,
    growth: GrowthRule | None = None,
) -> OnlineDTC:
    """The online state of the batch DTC on rows ``Z`` (n, d), ``y`` (n,) alone.

    Row ``j`` of ``n`` carries the weight ``lambda^(n-1-j)``, as if the rows had come
    one by one with forgetting; the rows before them contribute nothing (module doc).
    ``active_inputs`` is ``X_I`` (m, d). ``O(n m^2 + m^3)``.
    """
    kernel = hyperparameters.kernel()
    X_I = np.array(active_inputs, dtype=np.float64)
    L, _ = jittered_cholesky(kernel.evaluate(X_I, X_I))
    V = solve_lower(L, kernel.evaluate(X_I, Z))
    weights = forgetting ** np.arange(Z.shape[0] - 1, -1, -1, dtype=np.float64)
    Vw = V * weights
    S = Vw @ V.T
    S = 0.5 * (S + S.T)
    r = Vw @ y
    M = S.copy()
    M[np.diag_indices_from(M)] += hyperparameters.noise_var
    L_M, _ = jittered_cholesky(M)
    b = solve_lower(L_M, r)
    state = OnlineDTC(hyperparameters, X_I, L, L_M, b, forgetting=forgetting, growth=growth)
    state.S, state.r = S, r  # exact, not recovered from L_M
    return state
