"""Online updates in the C library (``greedygp_rt_online.h``), for Python control loops.

:class:`RealtimeOnlineModel` wraps ``ggrt_online_*``: the exact DTC update with the
active set and hyperparameters fixed, optionally with forgetting (DESIGN §8,
``docs/online.md``). It is the C counterpart of
:meth:`greedygp.SparseGPRegressor.partial_fit` with a fixed active set: the same
posterior in another order of rounding, so the two agree to 1e-10 relative on
well-conditioned models (noisy targets) and, on ill-conditioned ones (little or no
noise), to 1e-10 of the size of the terms the mean sums, ``|y_mean| + y_scale
sum_i |k_i alpha_i|``, not of the mean itself (``docs/online.md``,
``tests/test_online_binding.py``); growth and the buffered M-step exist only in
Python.

Each output keeps ``R = L L_M`` and ``b = R^-1 K_I,X y`` (``L L^T = K_I``,
``L_M L_M^T = sn2 I + V V^T``): a row ``(x, y)`` rotates ``k_I(x)`` into ``R`` by one
sweep of Givens rotations, O(m^2) per output with no allocation, and the predictive
mean is ``(R^-1 k*) . b``. The model file keeps ``L_M`` and ``alpha``, so a saved
model is read by :func:`greedygp.load` and by :class:`~greedygp.realtime.RealtimePredictor`.

Examples
--------
>>> from greedygp.realtime_online import RealtimeOnlineModel
>>> online = RealtimeOnlineModel.from_model(model)          # doctest: +SKIP
>>> mean = online.step(x_measured, tau_measured, x_next)     # doctest: +SKIP
>>> online.save("adapted.ggp")                              # doctest: +SKIP
"""

from __future__ import annotations

import ctypes
import operator
import os
import tempfile
import threading
import weakref
from pathlib import Path
from typing import Any

import numpy as np

from greedygp.model_file import write_atomically
from greedygp.realtime import (
    STATUS_NAMES,
    PriorMean,
    RealtimeError,
    RealtimeUnavailableError,
    _check_n_threads,
    _load_library,
    _make_pool,
    file_bytes,
    input_vector,
    load_with_metadata,
    metadata_of_bytes,
    prior_mean_values,
    real_array,
    resolve_prior_mean,
)

__all__ = ["GGRT_E_BUSY", "RealtimeOnlineModel"]

#: ``ggrt_online_update`` found every spare copy held by a reader (nothing changed).
GGRT_E_BUSY = 20
_STATUS = {**STATUS_NAMES, GGRT_E_BUSY: "GGRT_E_BUSY"}
_ERR_LEN = 1024
_c_size_t = ctypes.c_size_t
_c_void_p = ctypes.c_void_p
_c_double = ctypes.c_double
#: Libraries whose signatures are declared. Weak, not ``id``s: a freed library's id can be
#: reused by the next one loaded (a test loading the hook build once per test), which
#: would then be taken as declared and called without argtypes.
_declared: weakref.WeakSet[ctypes.CDLL] = weakref.WeakSet()
#: Estimators whose file factors are not the DTC state the update needs, and why.
_NOT_DTC = {
    "FITCRegressor": "a FITC model's L_M holds FITC's row weights (L_M = sqrt(sn2) "
    "chol(I + V Lambda^-1 V^T)), which the update would not give the new rows",
    "ExactGPRegressor": "an exact GP's factors are chol(K + sn2 I) / sqrt(2) and "
    "sqrt(2 sn2) I, not chol(K_I) and chol(sn2 I + V V^T)",
}


def _online_library() -> ctypes.CDLL:
    """The C library with the ``ggrt_online_*`` signatures declared (once)."""
    lib = _load_library()
    if lib in _declared:
        return lib
    if not hasattr(lib, "ggrt_online_load_memory"):
        raise RealtimeUnavailableError(
            "this build of the greedygp_rt C library has no online update "
            "(csrc/src/greedygp_rt_online.c): rebuild greedygp (pip install .)"
        )
    P = ctypes.POINTER
    lib.ggrt_online_load_memory.argtypes = [
        ctypes.c_char_p, _c_size_t, _c_double, _c_size_t, P(_c_void_p), ctypes.c_char_p, _c_size_t,
    ]
    lib.ggrt_online_load_memory.restype = ctypes.c_int
    lib.ggrt_online_load_file.argtypes = [
        ctypes.c_char_p, _c_double, _c_size_t, P(_c_void_p), ctypes.c_char_p, _c_size_t,
    ]
    lib.ggrt_online_load_file.restype = ctypes.c_int
    lib.ggrt_online_free.argtypes = [_c_void_p]
    lib.ggrt_online_free.restype = None
    for name in ("n_features", "n_outputs", "workspace_size", "file_size"):
        getattr(lib, f"ggrt_online_{name}").argtypes = [_c_void_p]
        getattr(lib, f"ggrt_online_{name}").restype = _c_size_t
    lib.ggrt_online_n_active.argtypes = [_c_void_p, _c_size_t]
    lib.ggrt_online_n_active.restype = _c_size_t
    # raw addresses (int) for the per-row calls: the cheapest ctypes call path
    rows: list[Any] = [_c_void_p, _c_void_p, _c_void_p]
    lib.ggrt_online_update.argtypes = rows
    lib.ggrt_online_update.restype = ctypes.c_int
    step: list[Any] = [_c_void_p, _c_void_p, _c_void_p, _c_void_p, _c_void_p, _c_void_p]
    lib.ggrt_online_step.argtypes = step
    lib.ggrt_online_step.restype = ctypes.c_int
    predict: list[Any] = [_c_void_p, _c_void_p, _c_void_p, _c_void_p, _c_void_p, _c_size_t]
    lib.ggrt_online_predict.argtypes = predict
    lib.ggrt_online_predict.restype = ctypes.c_int
    if hasattr(lib, "ggrt_online_step_pool"):  # the worker pool (greedygp_rt_pool.h)
        lib.ggrt_online_update_pool.argtypes = [_c_void_p] * 4
        lib.ggrt_online_update_pool.restype = ctypes.c_int
        lib.ggrt_online_step_pool.argtypes = [_c_void_p] * 7
        lib.ggrt_online_step_pool.restype = ctypes.c_int
    lib.ggrt_online_refresh.argtypes = [_c_void_p]
    lib.ggrt_online_refresh.restype = ctypes.c_int
    lib.ggrt_online_save.argtypes = [_c_void_p, ctypes.c_char_p]
    lib.ggrt_online_save.restype = ctypes.c_int
    lib.ggrt_online_save_memory.argtypes = [_c_void_p, _c_void_p, _c_size_t]
    lib.ggrt_online_save_memory.restype = ctypes.c_int
    if hasattr(lib, "ggrt_online_clone"):  # an older build copies through to_bytes
        lib.ggrt_online_clone.argtypes = [_c_void_p, _c_size_t, P(_c_void_p)]
        lib.ggrt_online_clone.restype = ctypes.c_int
    _declared.add(lib)
    return lib


class RealtimeOnlineModel:
    """A model file loaded into the C online update (``ggrt_online``).

    Build with :meth:`load` (a path), :meth:`from_bytes` or :meth:`from_model` (a
    fitted estimator). The model must be a DTC (``SparseGPRegressor``; a FITC or
    exact-GP file is refused with a ``ValueError``) saved with its variance factors
    (the default of ``save``); its kernel may be any of the file format's (SE-ARD,
    Matern-5/2-ARD, Matern-3/2-ARD).

    Prior mean. A model fitted with ``prior_mean=f`` holds the GP of the residual
    ``y - f(x)``, and the C update works on residuals. The loaders refuse such a file
    (:class:`~greedygp.realtime.PriorMeanRequiredError`) unless ``prior_mean=`` says
    what to do, as for :class:`~greedygp.realtime.RealtimePredictor`: ``f`` (then
    :meth:`update` and :meth:`step` take the raw targets and subtract ``f(x)``, and
    every mean includes ``f(x)``, as ``partial_fit`` and ``predict`` of the estimator
    do), or ``"residual"`` (the caller passes ``y - f(x)`` and adds ``f(x)`` to the
    means). Feeding raw targets to a residual model would corrupt it silently.

    Threads. ``readers >= 1`` (the default 1): updates (:meth:`update`,
    :meth:`step`) from one thread at a time (a lock in this object serialises
    them), :meth:`refresh` alongside them, and :meth:`predict`, :meth:`save`,
    :meth:`to_bytes` from up to ``readers`` other threads at the same time, each
    output read from one published state of that output (multiple buffering in C;
    ctypes releases the GIL during the calls). The outputs are published one after
    another, so the outputs of one concurrent :meth:`predict` (or file) may come from
    different rows. ``readers=0``: the exclusive mode, one copy per
    output updated in place (about twice as fast at m = 1000, ``docs/online.md``);
    this object then serialises every call with one lock.

    Worker threads. ``n_threads >= 2`` spreads the outputs of each :meth:`update`
    row and :meth:`step` over a pool of that many threads, the calling one included
    (``ggrt_online_update_pool`` / ``ggrt_online_step_pool``; the pool is started at
    load and stopped by :meth:`close`). The state and the results are bit for bit
    those of ``n_threads=1``; the update, bound by one core's memory bandwidth, gets
    faster on free cores (``docs/online.md``). ``spin=True`` makes the workers spin
    between calls (dedicated cores) instead of sleeping.

    Copies and pickling. ``copy.copy`` and ``copy.deepcopy`` give an independent
    model with the current state bit for bit (``ggrt_online_clone``: the C state
    ``R``, ``b`` and, with forgetting, ``S`` and ``r`` are copied, not re-derived
    from a file, which would round them), with the same ``forgetting``, ``readers``,
    ``n_threads``, ``spin`` and ``prior_mean``: the same updates then give the same
    predictions bit for bit. Updates to one never reach the other; the copy waits
    for a running update or refresh. Pickling raises :class:`TypeError` (send :meth:`to_bytes`
    and call :meth:`from_bytes`).

    Parameters
    ----------
    handle : int
        A ``ggrt_online *``; use the constructors above instead.

    Attributes
    ----------
    n_features : int
    n_outputs : int
    n_active : list of int
        Active-set size per output (fixed).
    forgetting : float
        In (0, 1]; below 1, old rows are down-weighted by ``forgetting`` per row
        and predictions come from the latest :meth:`refresh`.
    readers : int
    n_threads : int
    spin : bool
    prior_mean_required : bool
        The file's ``"prior_mean_required"``.
    prior_mean : callable, "residual" or None
        The loader's ``prior_mean=``.
    """

    def __init__(
        self,
        lib: ctypes.CDLL,
        handle: int,
        forgetting: float,
        readers: int,
        n_threads: int = 1,
        spin: bool = False,
        prior_mean: PriorMean = None,
        metadata: dict | None = None,
        name: str = "model file",
    ):
        self._lib = lib
        self._handle: int | None = handle
        self._pool = None
        metadata = {} if metadata is None else metadata
        try:
            self.prior_mean = resolve_prior_mean(
                prior_mean, metadata, name,
                "update and step then subtract f(x) from the targets and every mean adds it",
            )
        except BaseException:
            lib.ggrt_online_free(handle)
            self._handle = None
            raise
        self.prior_mean_required = metadata.get("prior_mean_required") is True
        self._metadata, self._name = metadata, name
        self.forgetting = float(forgetting)
        self.readers = int(readers)
        self.n_threads = _check_n_threads(n_threads)
        self.spin = bool(spin)
        if self.n_threads > 1 and not hasattr(lib, "ggrt_online_step_pool"):
            lib.ggrt_online_free(handle)
            self._handle = None
            raise RealtimeUnavailableError(
                "this build of the greedygp_rt C library has no pooled online update: "
                "rebuild greedygp (pip install .)"
            )
        try:
            self._pool = _make_pool(lib, self.n_threads, self.spin)
        except BaseException:
            lib.ggrt_online_free(handle)
            self._handle = None
            raise
        self.n_features = int(lib.ggrt_online_n_features(handle))
        self.n_outputs = int(lib.ggrt_online_n_outputs(handle))
        self.n_active = [int(lib.ggrt_online_n_active(handle, j)) for j in range(self.n_outputs)]
        self._work_len = int(lib.ggrt_online_workspace_size(handle))
        self._writer = threading.Lock()
        self._refresher = threading.Lock() if readers else self._writer
        self._reader = self._writer if readers == 0 else None
        self._local = threading.local()
        # the writer's buffers (used under the writer lock only)
        self._mean = np.empty(self.n_outputs)
        self._latent = np.empty(self.n_outputs)

    # ------------------------------------------------------------ construction
    @classmethod
    def from_bytes(
        cls,
        data: bytes,
        forgetting: float = 1.0,
        readers: int = 1,
        n_threads: int = 1,
        spin: bool = False,
        prior_mean: PriorMean = None,
    ) -> RealtimeOnlineModel:
        """Load a model from the bytes of a model file.

        Parameters
        ----------
        data : bytes
            A version-1 model file of a ``SparseGPRegressor`` (or of this class's
            :meth:`save`), saved with the variance factors.
        forgetting : float, default 1.0
            In (0, 1]; 1 is the exact update.
        readers : int, default 1
            Threads that may predict while another updates, in [0, 1000]; 0 is the
            exclusive mode (see the class docstring).
        n_threads : int, default 1
            Threads that share each update and step, the calling one included (see
            the class docstring); 1 starts no thread.
        spin : bool, default False
            The pool's workers spin between calls instead of sleeping.
        prior_mean : callable, "residual" or None, default None
            Required for a model fitted with ``prior_mean=f`` (see the class
            docstring): ``f``, ``X (n, n_features) -> (n, n_outputs)`` in raw units, or
            ``"residual"``. A function is refused for a model fitted without one.

        Returns
        -------
        RealtimeOnlineModel

        Raises
        ------
        RealtimeError
            Malformed or unsupported file, a file without the factors
            (``GGRT_E_NO_VARIANCE``), forgetting or readers out of range.
        PriorMeanRequiredError
            The model was fitted with a prior mean and ``prior_mean`` is None.
        ValueError
            A ``FITCRegressor`` or ``ExactGPRegressor`` file (its metadata's
            ``"estimator"``): their factors are not the DTC state the update needs;
            ``prior_mean`` a function for a model fitted without one.
        RealtimeUnavailableError
            The C library is not built.
        """
        forgetting, readers, n_threads = _check_load_options(forgetting, readers, n_threads)
        lib = _online_library()
        data = file_bytes(data, "RealtimeOnlineModel.load(path)")
        handle = _c_void_p()
        err = ctypes.create_string_buffer(_ERR_LEN)
        rc = lib.ggrt_online_load_memory(
            data, len(data), forgetting, readers, ctypes.byref(handle), err, _ERR_LEN
        )
        if rc != 0:
            raise RealtimeError(rc, _load_message(rc, err))
        value = int(handle.value)  # type: ignore[arg-type]  # not NULL on success
        metadata = metadata_of_bytes(data)
        _refuse_other_estimators(lib, value, metadata, "model file")
        return cls(lib, value, forgetting, readers, n_threads, spin, prior_mean, metadata)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        forgetting: float = 1.0,
        readers: int = 1,
        n_threads: int = 1,
        spin: bool = False,
        prior_mean: PriorMean = None,
    ) -> RealtimeOnlineModel:
        """Load a model file (see :meth:`from_bytes` for the parameters).

        The C loader reads it (``ggrt_online_load_file``): regular files only (a
        directory or a FIFO is refused without blocking), the header checked before
        the body is read; the messages start with the path. The metadata is read from
        the same file (a file replaced while loading is ``GGRT_E_IO``).
        """
        forgetting, readers, n_threads = _check_load_options(forgetting, readers, n_threads)
        lib = _online_library()
        name = os.fspath(path)

        def load() -> int:
            handle = _c_void_p()
            err = ctypes.create_string_buffer(_ERR_LEN)
            rc = lib.ggrt_online_load_file(os.fsencode(name), forgetting, readers,
                                           ctypes.byref(handle), err, _ERR_LEN)
            if rc != 0:
                message = _load_message(rc, err)
                if not message.startswith(f"{name}: "):  # the checks after the file's reading
                    message = f"{name}: {message}"
                raise RealtimeError(rc, message)
            return int(handle.value)  # type: ignore[arg-type]  # not NULL on success

        handles: list[int] = []  # freed below if reading the metadata fails

        def load_kept() -> int:
            handles.append(load())
            return handles[0]

        try:
            value, metadata = load_with_metadata(path, load_kept)
        except BaseException:
            for h in handles:
                lib.ggrt_online_free(h)
            raise
        _refuse_other_estimators(lib, value, metadata, name)
        return cls(lib, value, forgetting, readers, n_threads, spin, prior_mean, metadata, name)

    @classmethod
    def from_model(
        cls,
        model: Any,
        forgetting: float | None = None,
        readers: int = 1,
        n_threads: int = 1,
        spin: bool = False,
        prior_mean: PriorMean = None,
    ) -> RealtimeOnlineModel:
        """Load a fitted estimator (anything with ``save(path)``, e.g.
        :class:`~greedygp.SparseGPRegressor`).

        ``forgetting=None`` takes the estimator's ``forgetting`` parameter when it
        has one, else 1. The estimator's input and target standardisation is kept,
        as ``partial_fit`` keeps it. An estimator fitted with ``prior_mean=f`` needs
        ``prior_mean=`` here too (``model.prior_mean`` or ``"residual"``, see the class
        docstring): it is not taken from the estimator, so that code written for the
        residual never has ``f`` subtracted twice.
        """
        if forgetting is None:
            forgetting = float(getattr(model, "forgetting", 1.0) or 1.0)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "model.ggp"
            model.save(path)
            data = path.read_bytes()
        return cls.from_bytes(data, forgetting, readers, n_threads, spin, prior_mean)

    def close(self) -> None:
        """Stop the worker threads and free the C model. Updates and refreshes are
        waited for (locks); no :meth:`predict` may be running in another thread.
        Closing twice is harmless."""
        # readers=0: the refresher's lock is the writer's (taken once)
        refresher = self._refresher if self._refresher is not self._writer else _NO_LOCK
        with self._writer, refresher:
            pool, self._pool = self._pool, None
            if pool is not None:
                pool.close()
            handle, self._handle = self._handle, None
            if handle:
                self._lib.ggrt_online_free(handle)

    def __del__(self) -> None:
        pool, self._pool = getattr(self, "_pool", None), None
        if pool is not None:
            pool.close()
        handle, self._handle = getattr(self, "_handle", None), None
        if handle:
            self._lib.ggrt_online_free(handle)

    def __enter__(self) -> RealtimeOnlineModel:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __copy__(self) -> RealtimeOnlineModel:
        """An independent model with the current state bit for bit (same options,
        ``prior_mean`` included).

        ``ggrt_online_clone`` copies the C state; a round trip through
        :meth:`to_bytes` solved ``L_M = L^-1 R`` and ``alpha = R^-T b`` and formed
        ``R = L L_M`` and ``b = R^T alpha`` again, which rounded the state (1e-13 at
        once, 3e-9 relative after 6 updates on one model). A library built without
        ``ggrt_online_clone`` falls back to that round trip.
        """
        if not hasattr(self._lib, "ggrt_online_clone"):
            return type(self).from_bytes(self.to_bytes(), self.forgetting, self.readers,
                                         self.n_threads, self.spin, self.prior_mean)
        # no update or refresh while the state is copied (S and r are read as they are)
        refresher = self._refresher if self._refresher is not self._writer else _NO_LOCK
        with self._writer, refresher:
            handle = _c_void_p()
            rc = self._lib.ggrt_online_clone(self._check_open(), self.readers,
                                             ctypes.byref(handle))
        if rc != 0:
            self._raise(rc, "copy")
        value = int(handle.value)  # type: ignore[arg-type]  # not NULL on success
        return type(self)(self._lib, value, self.forgetting, self.readers, self.n_threads,
                          self.spin, self.prior_mean, self._metadata, self._name)

    def __deepcopy__(self, memo: dict) -> RealtimeOnlineModel:
        """As :meth:`__copy__` (the copy never shares C state)."""
        return self.__copy__()

    def __reduce__(self):
        raise TypeError(
            "a RealtimeOnlineModel cannot be pickled: it wraps a C model. Send "
            "model.to_bytes() and call RealtimeOnlineModel.from_bytes() in the receiving "
            "process"
        )

    # ----------------------------------------------------------------- checks
    def _check_open(self) -> int:
        if not self._handle:
            raise ValueError("this RealtimeOnlineModel has been closed")
        return self._handle

    def _raise(self, rc: int, what: str, applied: int = 0) -> None:
        """Raise the :class:`RealtimeError` of status ``rc`` for ``what``.

        ``applied``: rows of the block that were applied before this one.
        """
        name = _STATUS.get(rc, f"status {rc}")
        before = f"; rows 0 to {applied - 1} of the block were applied" if applied else ""
        if what == "refresh":
            busy = "every other output was refreshed, it keeps its previous state"
        elif applied:  # a row is all or nothing (the C update reserves every output first)
            busy = "no output took this row or a later one" + before
        else:
            busy = "no output took the row, the model is unchanged"
        messages = {
            11: f"{what}: a non-finite value (NaN or inf) in the row, or a target whose "
            "standardised value (y - y_mean) / y_scale overflows; "
            + ("this row was not applied" + before if applied else "the model is unchanged"),
            GGRT_E_BUSY: f"{what}: every spare copy of an output is held by a reader (more "
            f"concurrent readers than readers={self.readers}): {busy}",
        }
        if rc == 12:  # GGRT_E_NUMERIC: a broken prediction, never a silent 0 variance
            applied_row = "every output took the row, but " if what == "step" else ""
            messages[12] = (
                f"{what}: {applied_row}the prediction is non-finite or its latent variance "
                "negative beyond round-off (NaN, never 0): the model's numbers are broken "
                "for this input"
            )
        message = messages.get(rc)
        if message is None:
            lib_message = self._lib.ggrt_strerror(rc) if rc < 20 else None
            message = f"{what}: {lib_message.decode() if lib_message else name}"
        raise RealtimeError(rc, message)

    def _vector(self, x: Any, size: int, name: str) -> np.ndarray:
        """(size,), (1, size) or (size, 1) as a contiguous vector (``input_vector``)."""
        return input_vector(x, size, name)

    def _inputs(self, X: Any) -> np.ndarray:
        """``X`` as rows (n, n_features), n >= 1; a ``ValueError`` for any other shape."""
        Xa = real_array(X, "X")
        if Xa.ndim == 1:
            Xa = Xa.reshape(1, -1)
        if Xa.ndim != 2 or Xa.shape[1] != self.n_features:
            raise ValueError(
                f"X must have shape (n, {self.n_features}) or ({self.n_features},), "
                f"got {np.shape(X)}"
            )
        if Xa.shape[0] == 0:
            raise ValueError("X has no rows")
        return Xa

    def _rows(self, X: Any, Y: Any) -> tuple[np.ndarray, np.ndarray]:
        Xa = self._inputs(X)
        Ya = real_array(Y, "Y")
        n, k = Xa.shape[0], self.n_outputs
        # (n, k); (n,) for one output; (k,) for one row
        if Ya.shape == (n, k) or (Ya.ndim == 1 and Ya.size == n * k and (k == 1 or n == 1)):
            Ya = Ya.reshape(n, k)
        else:
            raise ValueError(
                f"Y must have {k} value(s) per row for the {n} row(s) of X, i.e. shape "
                f"({n}, {k}), got shape {np.shape(Y)}"
            )
        if not (np.all(np.isfinite(Xa)) and np.all(np.isfinite(Ya))):
            bad = int(np.flatnonzero(~(np.isfinite(Xa).all(1) & np.isfinite(Ya).all(1)))[0])
            raise RealtimeError(
                11, f"row {bad}: a non-finite value (NaN or inf); no row was applied"
            )
        return np.ascontiguousarray(Xa), np.ascontiguousarray(Ya)

    # ---------------------------------------------------------------- updates
    def update(self, X: Any, Y: Any) -> None:
        """Add rows ``(X, Y)`` in raw units, one C update per row.

        Parameters
        ----------
        X : array-like of shape (n, n_features) or (n_features,)
        Y : array-like of shape (n, n_outputs), (n,) for one output, or (n_outputs,)
            for one row

        Raises
        ------
        ValueError
            Wrong shapes.
        TypeError
            ``X`` or ``Y`` is not real numbers (complex, strings, ``None``,
            booleans) or is a masked array; no row is applied.
        RealtimeError
            A non-finite value (``GGRT_E_INPUT``: checked for every row first, so no
            row is applied) or ``GGRT_E_BUSY`` (more concurrent readers than
            ``readers``). Each row is all or nothing: the rows before the busy one
            were applied (the message says how many), that row and the later ones to
            no output, so ``update(X[i:], Y[i:])`` resumes.
        """
        Xa, Ya = self._rows(X, Y)
        prior = prior_mean_values(self.prior_mean, Xa, self.n_outputs)
        if prior is not None:  # the model is the residual's
            Ya = np.ascontiguousarray(Ya - prior)
        with self._writer:
            handle = self._check_open()
            x0, y0 = Xa.ctypes.data, Ya.ctypes.data
            dx, dy = 8 * self.n_features, 8 * self.n_outputs
            pool = self._pool
            for i in range(Xa.shape[0]):
                if pool is None:
                    rc = self._lib.ggrt_online_update(handle, x0 + i * dx, y0 + i * dy)
                else:
                    rc = self._lib.ggrt_online_update_pool(handle, pool.handle, x0 + i * dx,
                                                           y0 + i * dy)
                if rc != 0:
                    self._raise(rc, f"row {i}", applied=i)

    def step(
        self, x: Any, y: Any, x_predict: Any, variance: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """The control-loop call: add the row ``(x, y)`` and predict at ``x_predict``.

        With forgetting = 1 the prediction uses the updated model (the solve runs
        inside the update's sweep); with forgetting < 1 the latest :meth:`refresh`.

        Parameters
        ----------
        x : array-like of shape (n_features,), (1, n_features) or (n_features, 1)
        y : array-like of shape (n_outputs,), (1, n_outputs) or (n_outputs, 1)
            The measured targets in raw units (with ``prior_mean=f`` the binding
            subtracts ``f(x)``; with ``"residual"`` pass ``y - f(x)``).
        x_predict : array-like of shape (n_features,), (1, n_features) or (n_features, 1)
        variance : bool, default False
            Also return the latent variance (one more triangular solve per output).

        Returns
        -------
        mean : ndarray of shape (n_outputs,)
            ``f(x_predict)`` included with ``prior_mean=f``.
        (mean, latent_var) : when ``variance`` is True

        Raises
        ------
        ValueError
            A wrong size, or another shape of that many values.
        TypeError
            An argument is not real numbers (complex, strings, ``None``, booleans) or
            is a masked array; nothing is applied.
        RealtimeError
            ``GGRT_E_INPUT`` (a non-finite value; nothing applied), ``GGRT_E_NUMERIC``
            (a broken prediction; the message says whether the row was applied) or
            ``GGRT_E_BUSY`` (more concurrent readers than ``readers``; no output took
            the row, nothing was predicted).
        """
        xa = self._vector(x, self.n_features, "x")
        ya = self._vector(y, self.n_outputs, "y")
        xp = self._vector(x_predict, self.n_features, "x_predict")
        rows_in = np.stack([xa, xp])
        prior = None
        if np.isfinite(rows_in).all():  # else GGRT_E_INPUT from C, before f sees a NaN
            prior = prior_mean_values(self.prior_mean, rows_in, self.n_outputs)
        if prior is not None:  # the model is the residual's
            ya = ya - prior[0]
        with self._writer:
            handle = self._check_open()
            rows = (xa.ctypes.data, ya.ctypes.data, xp.ctypes.data, self._mean.ctypes.data,
                    self._latent.ctypes.data if variance else None)
            if self._pool is None:
                rc = self._lib.ggrt_online_step(handle, *rows)
            else:
                rc = self._lib.ggrt_online_step_pool(handle, self._pool.handle, *rows)
            if rc != 0:
                self._raise(rc, "step")
            mean, latent = self._mean.copy(), self._latent.copy()
        if prior is not None:
            mean += prior[1]
        return (mean, latent) if variance else mean

    def refresh(self) -> None:
        """forgetting < 1: refactor every output from its latest rows and publish
        (O(m^3) per output; may run on its own thread while updates go on).
        forgetting = 1: nothing to do.

        Raises
        ------
        RealtimeError
            ``GGRT_E_INVALID`` when the down-weighted system is not numerically
            positive definite (that output keeps its previous state).
        """
        with self._refresher:
            rc = self._lib.ggrt_online_refresh(self._check_open())
            if rc != 0:
                self._raise(rc, "refresh")

    # -------------------------------------------------------------- readers
    def _workspace(self) -> np.ndarray:
        work = getattr(self._local, "work", None)
        if work is None:
            work = self._local.work = np.empty(max(self._work_len, 1))
        return work

    def predict(
        self, x: Any, variance: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Predict every output at one raw input from the latest published state.

        Parameters
        ----------
        x : array-like of shape (n_features,), (1, n_features) or (n_features, 1)
        variance : bool, default False
            Also return the latent variance.

        Returns
        -------
        mean : ndarray of shape (n_outputs,)
            ``f(x)`` included with ``prior_mean=f``.
        (mean, latent_var) : when ``variance`` is True

        Raises
        ------
        ValueError, TypeError
            As :meth:`step`.
        RealtimeError
            ``GGRT_E_INPUT`` (a non-finite value) or ``GGRT_E_NUMERIC`` (a broken
            prediction).
        """
        xa = self._vector(x, self.n_features, "x")
        mean = np.empty(self.n_outputs)
        latent = np.empty(self.n_outputs) if variance else None
        work = self._workspace()
        lock = self._reader or _NO_LOCK
        with lock:
            rc = self._lib.ggrt_online_predict(
                self._check_open(), xa.ctypes.data, mean.ctypes.data,
                latent.ctypes.data if latent is not None else None, work.ctypes.data, work.size,
            )
        if rc != 0:
            self._raise(rc, "predict")
        prior = prior_mean_values(self.prior_mean, xa[None, :], self.n_outputs)
        if prior is not None:
            mean += prior[0]
        return (mean, latent) if latent is not None else mean

    def predict_rows(self, X: Any) -> np.ndarray:
        """:meth:`predict` for every row of ``X`` [n, n_features]: means [n, n_outputs]."""
        Xa = self._inputs(X)
        return np.array([self.predict(x) for x in Xa]).reshape(Xa.shape[0], self.n_outputs)

    def to_bytes(self) -> bytes:
        """The latest published state as a model file (as :meth:`save` writes)."""
        lock = self._reader or _NO_LOCK
        with lock:
            handle = self._check_open()
            buf = ctypes.create_string_buffer(int(self._lib.ggrt_online_file_size(handle)))
            rc = self._lib.ggrt_online_save_memory(handle, buf, len(buf))
        if rc != 0:
            self._raise(rc, "to_bytes")
        return buf.raw

    def save(self, path: str | os.PathLike) -> None:
        """Write the latest published state as a version-1 model file, readable by
        :func:`greedygp.load` and the C predictor.

        The bytes are :meth:`to_bytes`'s, written as every model file of the package
        is (:func:`greedygp.model_file.write_atomically`: complete or untouched).

        Raises
        ------
        OSError
            ``path`` is a folder, its folder is missing or read-only, the disk is full.
        """
        write_atomically(path, self.to_bytes())


def _check_load_options(forgetting: Any, readers: Any, n_threads: Any) -> tuple[float, int, int]:
    """``forgetting`` in (0, 1], ``readers`` an integer in [0, 1000] and ``n_threads``,
    checked (``readers=2.5`` was truncated to 2, and ``0.5`` to 0, the exclusive mode)."""
    if isinstance(forgetting, (bool, str)) or isinstance(readers, (bool, str)):
        raise ValueError(
            f"forgetting must be a number and readers an integer, got {forgetting!r} and "
            f"{readers!r}"
        )
    try:
        index = operator.index(readers)
    except TypeError:
        if not (isinstance(readers, (float, np.floating)) and float(readers).is_integer()):
            raise ValueError(f"readers must be an integer, got {readers!r}") from None
        index = int(readers)
    forgetting, readers = float(forgetting), index
    if not 0.0 < forgetting <= 1.0:
        raise ValueError(f"forgetting must be in (0, 1], got {forgetting}")
    if not 0 <= readers <= 1000:
        raise ValueError(f"readers must be in [0, 1000], got {readers}")
    return forgetting, readers, _check_n_threads(n_threads)


def _refuse_other_estimators(lib: ctypes.CDLL, handle: int, metadata: dict, name: str) -> None:
    """Free ``handle`` and raise ``ValueError`` if the file is a FITC or exact-GP model.

    The C loader does not read the metadata, and every version-1 file has the same
    numeric sections; only a DTC's factors (``SparseGPRegressor``) are the state the
    online update needs (``docs/online.md``). ``metadata`` is the file's; a file
    without readable metadata is not refused.
    """
    estimator = metadata.get("estimator")
    reason = _NOT_DTC.get(estimator) if isinstance(estimator, str) else None
    if reason is None:
        return
    lib.ggrt_online_free(handle)
    raise ValueError(
        f"{name}: a {estimator} model cannot be updated online: the C online update is "
        f"the DTC's (SparseGPRegressor.partial_fit's) and {reason}; fit a "
        "SparseGPRegressor to update a model online, or refit this one on all the rows"
    )


def _load_message(rc: int, err: Any) -> str:
    """The loader's message, plus what to do with a shared-kernel (version 2) file."""
    message = err.value.decode("utf-8", "replace")
    if rc == 5 and "version 2" in message:  # GGRT_E_VERSION
        message += (
            "; it is a multi_output='shared' model, which has no C online update: update it "
            "with SparseGPRegressor.partial_fit, or fit it with multi_output='independent'"
        )
    return message


class _NoLock:
    """A context manager that does nothing (readers need no lock when readers >= 1)."""

    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


_NO_LOCK = _NoLock()
