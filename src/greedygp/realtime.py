"""Microsecond prediction through the C library ``greedygp_rt`` (``csrc/``).

The C predictor loads a model file written by ``save()`` (format version 1, see
``docs/model-format.md``), validates it completely, and predicts with no allocation
and no system call. This module is its :mod:`ctypes` binding, for Python control
loops and for testing the C code against the Python library.

The shared library is built by the package's normal install (``pip install .`` or
``pip install -e .``) as ``greedygp/_greedygp_rt*.so``. The environment variable
``GREEDYGP_RT_LIBRARY`` may name another build of it (e.g. one made with CMake).
Importing :mod:`greedygp` never fails because the library is missing; using
:class:`RealtimePredictor` then raises :class:`RealtimeUnavailableError`.

Unlike the C library, the binding reads the file's metadata: a model fitted with
``prior_mean=f`` is refused (:class:`PriorMeanRequiredError`) unless the loader is
given ``prior_mean=f`` (the means then include ``f(x)``) or ``prior_mean="residual"``
(the C library's residual mean; the caller adds ``f(x)``). One input ``x`` may have
shape ``(d,)``, ``(1, d)`` or ``(d, 1)``; masked and boolean arrays are refused with
a ``TypeError``, as are complex numbers and strings.

Examples
--------
>>> from greedygp.realtime import RealtimePredictor
>>> rt = RealtimePredictor.load("model.ggp")            # doctest: +SKIP
>>> mean = rt.predict(x)                                 # doctest: +SKIP
>>> mean, latent_var, noisy_var = rt.predict(x, variance=True)  # doctest: +SKIP
>>> rt = RealtimePredictor.load("residual.ggp", prior_mean=f)   # doctest: +SKIP
"""

from __future__ import annotations

import ctypes
import importlib.machinery
import json
import operator
import os
import stat
import struct
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ._inputs import refuse_masked

__all__ = [
    "PriorMeanRequiredError",
    "RealtimeError",
    "RealtimePredictor",
    "RealtimeUnavailableError",
    "SharedRealtimePredictor",
    "header_path",
    "library_path",
]

#: What the loaders' ``prior_mean=`` takes: the function ``f(X) -> Y`` the model was
#: fitted with (the binding adds ``f(x)`` to every mean), ``"residual"`` (the caller
#: adds it), or None (only for a model fitted without a prior mean).
PriorMean = Callable[[np.ndarray], Any] | Literal["residual"] | None

_ENV_VAR = "GREEDYGP_RT_LIBRARY"
_ERR_LEN = 1024
_c_size_t = ctypes.c_size_t
_c_void_p = ctypes.c_void_p

#: Status codes of ``greedygp_rt.h`` by name.
STATUS_NAMES = {
    0: "GGRT_OK",
    1: "GGRT_E_ARGUMENT",
    2: "GGRT_E_IO",
    3: "GGRT_E_NOMEM",
    4: "GGRT_E_NOT_MODEL",
    5: "GGRT_E_VERSION",
    6: "GGRT_E_SIZE",
    7: "GGRT_E_CHECKSUM",
    8: "GGRT_E_INVALID",
    9: "GGRT_E_NO_VARIANCE",
    10: "GGRT_E_WORKSPACE",
    11: "GGRT_E_INPUT",
    12: "GGRT_E_NUMERIC",
    13: "GGRT_E_THREAD",
    20: "GGRT_E_BUSY",
}


class RealtimeUnavailableError(RuntimeError):
    """The C library was not built or cannot be loaded."""


class PriorMeanRequiredError(ValueError):
    """A model fitted with ``prior_mean=f`` was loaded without saying how to handle ``f``.

    Its file holds the GP of the residual ``y - f(x)`` (``"prior_mean_required": true``
    in the metadata, ``docs/model-format.md``); the C library computes the residual's
    mean. Pass ``prior_mean=f`` (the binding adds ``f(x)``) or ``prior_mean="residual"``
    (the caller adds it) to the loader.
    """


class RealtimeError(ValueError):
    """An error returned by the C library.

    Attributes
    ----------
    code : int
        The ``ggrt_status`` code.
    name : str
        Its symbolic name, e.g. ``"GGRT_E_CHECKSUM"``.
    message : str
        The library's message naming the problem.
    """

    def __init__(self, code: int, message: str):
        self.code = int(code)
        self.name = STATUS_NAMES.get(self.code, f"status {self.code}")
        self.message = message
        super().__init__(f"{message} [{self.name}]")


_lib: ctypes.CDLL | None = None
_lib_error: str | None = None


def library_path() -> Path | None:
    """Path of the C shared library that would be loaded, or None if there is none."""
    env = os.environ.get(_ENV_VAR)
    if env:
        return Path(env)
    here = Path(__file__).resolve().parent
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        candidate = here / f"_greedygp_rt{suffix}"
        if candidate.is_file():
            return candidate
    return None


def header_path() -> Path | None:
    """Path of the C header ``greedygp_rt.h`` shipped in the package, or None.

    The installed package carries the header of the C library it was built from
    (``greedygp/include/greedygp_rt.h``), so that a C or C++ controller can be
    compiled against the same API: ``cc -I$(dirname HEADER) ...``.
    """
    candidate = Path(__file__).resolve().parent / "include" / "greedygp_rt.h"
    return candidate if candidate.is_file() else None


def _load_library() -> ctypes.CDLL:
    global _lib, _lib_error
    if _lib is not None:
        return _lib
    if _lib_error is not None:
        raise RealtimeUnavailableError(_lib_error)
    path = library_path()
    if path is None:
        _lib_error = (
            "the greedygp_rt C library is not built (greedygp was installed without a "
            "working C compiler; the pure-Python estimators work without it): reinstall "
            f"greedygp with a C compiler available (pip install .), or set {_ENV_VAR} to a "
            "built libgreedygp_rt"
        )
        raise RealtimeUnavailableError(_lib_error)
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        _lib_error = f"cannot load the greedygp_rt C library {path}: {exc}"
        raise RealtimeUnavailableError(_lib_error) from None
    P = ctypes.POINTER
    lib.ggrt_strerror.argtypes = [ctypes.c_int]
    lib.ggrt_strerror.restype = ctypes.c_char_p
    lib.ggrt_version.argtypes = []
    lib.ggrt_version.restype = ctypes.c_char_p
    lib.ggrt_load_file.argtypes = [ctypes.c_char_p, P(_c_void_p), ctypes.c_char_p, _c_size_t]
    lib.ggrt_load_file.restype = ctypes.c_int
    lib.ggrt_load_memory.argtypes = [
        ctypes.c_char_p, _c_size_t, P(_c_void_p), ctypes.c_char_p, _c_size_t,
    ]
    lib.ggrt_load_memory.restype = ctypes.c_int
    lib.ggrt_load_file_ex.argtypes = [
        ctypes.c_char_p, ctypes.c_uint, P(_c_void_p), ctypes.c_char_p, _c_size_t,
    ]
    lib.ggrt_load_file_ex.restype = ctypes.c_int
    lib.ggrt_load_memory_ex.argtypes = [
        ctypes.c_char_p, _c_size_t, ctypes.c_uint, P(_c_void_p), ctypes.c_char_p, _c_size_t,
    ]
    lib.ggrt_load_memory_ex.restype = ctypes.c_int
    lib.ggrt_variance_method.argtypes = [_c_void_p, _c_size_t]
    lib.ggrt_variance_method.restype = ctypes.c_int
    lib.ggrt_free.argtypes = [_c_void_p]
    lib.ggrt_free.restype = None
    for name in ("ggrt_n_features", "ggrt_n_outputs", "ggrt_workspace_size"):
        getattr(lib, name).argtypes = [_c_void_p]
        getattr(lib, name).restype = _c_size_t
    lib.ggrt_n_active.argtypes = [_c_void_p, _c_size_t]
    lib.ggrt_n_active.restype = _c_size_t
    lib.ggrt_has_variance.argtypes = [_c_void_p]
    lib.ggrt_has_variance.restype = ctypes.c_int
    # raw addresses (int) rather than ctypes pointers: the cheapest call path
    lib.ggrt_predict.argtypes = [_c_void_p] * 6 + [_c_size_t]
    lib.ggrt_predict.restype = ctypes.c_int
    # lists mixing argument types: typeshed's ctypes cannot follow them (hence Any)
    output_args: list[Any] = [_c_void_p, _c_size_t] + [_c_void_p] * 5 + [_c_size_t]
    lib.ggrt_predict_output.argtypes = output_args
    lib.ggrt_predict_output.restype = ctypes.c_int
    batch_args: list[Any] = (
        [_c_void_p, _c_size_t] + [_c_void_p] * 5 + [_c_size_t, P(_c_size_t)]
    )
    lib.ggrt_predict_batch.argtypes = batch_args
    lib.ggrt_predict_batch.restype = ctypes.c_int
    if hasattr(lib, "ggrt_pool_create"):  # greedygp_rt_pool.h
        pool_args: list[Any] = [_c_size_t, ctypes.c_uint, _c_void_p, P(_c_void_p)]
        lib.ggrt_pool_create.argtypes = pool_args
        lib.ggrt_pool_create.restype = ctypes.c_int
        lib.ggrt_pool_free.argtypes = [_c_void_p]
        lib.ggrt_pool_free.restype = None
        lib.ggrt_pool_workspace_size.argtypes = [_c_void_p, _c_void_p]
        lib.ggrt_pool_workspace_size.restype = _c_size_t
        lib.ggrt_predict_pool.argtypes = [_c_void_p] * 7 + [_c_size_t]
        lib.ggrt_predict_pool.restype = ctypes.c_int
    _lib = lib
    return lib


def is_available() -> bool:
    """True when the C library can be loaded."""
    try:
        _load_library()
    except RealtimeUnavailableError:
        return False
    return True


def c_version() -> str:
    """Version string of the loaded C library."""
    return _load_library().ggrt_version().decode()


def _load_flags(solve_variance: bool, compact_variance: bool) -> int:
    """The ``GGRT_LOAD_*`` flags of greedygp_rt.h for the two load options."""
    if solve_variance and compact_variance:
        raise ValueError("solve_variance and compact_variance are exclusive")
    return (1 if solve_variance else 0) | (2 if compact_variance else 0)


#: ``ggrt_pool_create`` flag: workers spin between calls (``greedygp_rt_pool.h``).
_POOL_SPIN = 1
_POOL_MAX_THREADS = 256


class _Pool:
    """Owner of one C worker pool (``ggrt_pool``); stops its threads exactly once.

    Parameters
    ----------
    lib : ctypes.CDLL
    n_threads : int
        Threads, the calling one included (``n_threads - 1`` workers), >= 2.
    spin : bool
        Workers spin between calls (``GGRT_POOL_SPIN``: lowest latency, a core each
        at 100 %) instead of sleeping on a condition variable.
    """

    __slots__ = ("handle", "lib", "n_threads", "spin")

    def __init__(self, lib: ctypes.CDLL, n_threads: int, spin: bool):
        if not hasattr(lib, "ggrt_pool_create"):
            raise RealtimeUnavailableError(
                "this build of the greedygp_rt C library has no worker pool "
                "(csrc/src/ggrt_pool.c): rebuild greedygp (pip install .)"
            )
        self.lib = lib
        self.handle: int | None = None
        self.n_threads = int(n_threads)
        self.spin = bool(spin)
        handle = _c_void_p()
        rc = lib.ggrt_pool_create(self.n_threads, _POOL_SPIN if spin else 0, None,
                                  ctypes.byref(handle))
        if rc != 0:
            raise RealtimeError(rc, f"cannot start a pool of {self.n_threads} threads: "
                                f"{lib.ggrt_strerror(rc).decode()}")
        self.handle = int(handle.value)  # type: ignore[arg-type]  # not NULL on success

    def close(self) -> None:
        handle, self.handle = getattr(self, "handle", None), None
        if handle:
            self.lib.ggrt_pool_free(handle)

    def __del__(self) -> None:
        self.close()

    def __reduce__(self):
        raise TypeError("a C worker pool cannot be pickled")


def real_array(values: Any, name: str) -> np.ndarray:
    """``values`` as a float64 array, refusing what would convert to a wrong number.

    NumPy would drop the imaginary part of complex values (a warning, then a silent
    wrong prediction) and turn ``None`` into NaN; both are refused here, with strings
    and other non-numeric objects. So are masked arrays (``np.asarray`` drops the
    mask, and the values under it would be predicted or learned as if measured) and
    booleans (read as 0 and 1, most likely a mask or a comparison passed by mistake;
    ``values.astype(float)`` says it is meant).

    Parameters
    ----------
    values : array-like
    name : str
        The argument's name, for the message.

    Returns
    -------
    ndarray of float64, the shape of ``values``

    Raises
    ------
    TypeError
        ``values`` is not an array of real numbers (complex, strings, objects,
        booleans) or is a masked array.
    """
    if type(values) is np.ndarray and values.dtype == np.float64:  # the control loop's case
        return values
    refuse_masked(**{name: values})
    array = np.asarray(values)
    if array.dtype.kind == "b":
        raise TypeError(
            f"{name} holds booleans (dtype bool), which would be read as 0 and 1; pass "
            f"{name}.astype(float) if that is meant"
        )
    if array.dtype.kind not in "iuf":
        raise TypeError(
            f"{name} must hold real numbers, got an array of dtype {array.dtype} "
            f"({type(values).__name__})"
        )
    return array.astype(np.float64, copy=False)


def input_vector(values: Any, size: int, name: str) -> np.ndarray:
    """``values`` as a C-contiguous, aligned float64 vector of ``size`` values.

    Accepts shape ``(size,)``, ``(1, size)`` or ``(size, 1)`` (any shape with one axis
    of ``size`` and the others 1); an array of the right size but another shape, e.g.
    ``(2, 7)`` for 14 features, is refused: flattening it guesses an order (``[q, qd]``
    stacked by rows or by columns give different inputs).

    Parameters
    ----------
    values : array-like
    size : int
        Expected number of values.
    name : str
        The argument's name, for the messages.

    Returns
    -------
    ndarray of shape (size,), float64

    Raises
    ------
    ValueError
        Wrong size or an ambiguous shape.
    TypeError
        Not real numbers (see :func:`real_array`).
    """
    array = real_array(values, name)
    if (array.ndim == 1 and array.shape[0] == size and array.flags.c_contiguous
            and array.flags.aligned):
        return array  # the control loop's case
    if array.size != size:
        raise ValueError(f"{name} has {array.size} values, the model has {size} features"
                         if name in ("x", "x_predict") else
                         f"{name} has {array.size} values, the model needs {size}")
    if array.ndim > 1 and max(array.shape) != size:
        raise ValueError(
            f"{name} must have shape ({size},), (1, {size}) or ({size}, 1), got {array.shape}: "
            "flattening it would guess the order of its values"
        )
    return np.require(array.reshape(-1), np.float64, ["C", "A"])


def file_bytes(data: Any, loader: str) -> bytes:
    """``data`` as the bytes of a model file; a ``TypeError`` naming ``loader``'s path
    counterpart for a ``str`` or a path (which ``bytes()`` would refuse obscurely)."""
    if isinstance(data, (str, os.PathLike)):
        raise TypeError(
            f"from_bytes takes the bytes of a model file, got {type(data).__name__}; to read "
            f"a file by its path, call {loader}"
        )
    try:
        return bytes(data)
    except TypeError:
        raise TypeError(
            f"from_bytes takes the bytes of a model file, got {type(data).__name__}"
        ) from None


def output_index(j: Any, n_outputs: int) -> int:
    """``j`` as an output index in ``[0, n_outputs)``: a ``TypeError`` for a float or a
    string, a ``ValueError`` out of range (never a silent truncation of ``1.7`` to 1)."""
    if isinstance(j, bool):
        raise TypeError(f"the output index must be an integer, got {j!r}")
    try:
        index = operator.index(j)
    except TypeError:
        raise TypeError(f"the output index must be an integer, got {j!r}") from None
    if not 0 <= index < n_outputs:
        raise ValueError(f"output index {index} out of range for {n_outputs} outputs")
    return index


def _check_n_threads(n_threads: int) -> int:
    """``n_threads`` as an int in [1, 256], else ValueError."""
    if isinstance(n_threads, bool) or int(n_threads) != n_threads:
        raise ValueError(f"n_threads must be an integer, got {n_threads!r}")
    n = int(n_threads)
    if not 1 <= n <= _POOL_MAX_THREADS:
        raise ValueError(f"n_threads must be in [1, {_POOL_MAX_THREADS}], got {n}")
    return n


def _make_pool(lib: ctypes.CDLL, n_threads: int, spin: bool) -> _Pool | None:
    """A pool of ``n_threads`` (None for 1: the one-thread calls, no thread started)."""
    n = _check_n_threads(n_threads)
    return _Pool(lib, n, spin) if n > 1 else None


_HEADER_SIZE = 64  # the model file's header; metadata_size is its uint64 at offset 40
_RESIDUAL: Literal["residual"] = "residual"


def metadata_of_bytes(data: bytes) -> dict:
    """The JSON metadata of a model file's bytes, ``{}`` when it has none or it is not an
    object (the C loader skips the metadata; call this only on bytes it accepted).

    Parameters
    ----------
    data : bytes
        The file's first bytes: the 64-byte header and at least the metadata.

    Returns
    -------
    dict
    """
    if len(data) < _HEADER_SIZE:
        return {}
    (size,) = struct.unpack_from("<Q", data, 40)
    try:
        metadata = json.loads(bytes(data[_HEADER_SIZE : _HEADER_SIZE + size]))
    except (ValueError, RecursionError):
        return {}
    return metadata if isinstance(metadata, dict) else {}


def _identity(st: os.stat_result) -> tuple[int, int, int, int]:
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def load_with_metadata(path: str | os.PathLike, load: Callable[[], Any]) -> tuple[Any, dict]:
    """Run the C loader ``load()`` on ``path`` and read the metadata of the file it read.

    The file is opened (without blocking) before ``load`` runs and identified by
    device, inode, size and modification time; the metadata is read from that open file
    only if ``path`` still names it afterwards, so a model file replaced while loading
    (an atomic ``save`` of another model) cannot pair one model's numbers with another's
    ``prior_mean_required``.

    Parameters
    ----------
    path : str or path-like
    load : callable
        The C loading, returning what this function returns first; it raises on a
        file it refuses (missing, a FIFO, malformed), whose message then stands.

    Returns
    -------
    (loaded, metadata) : what ``load()`` returned, and the file's metadata (a dict)

    Raises
    ------
    RealtimeError
        ``GGRT_E_IO``: the file was replaced while it was being loaded.
    """
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0)
    try:
        fd: int | None = os.open(os.fspath(path), flags)
    except OSError:
        fd = None  # the C loader reports it
    try:
        before = os.fstat(fd) if fd is not None else None
        if before is not None and not stat.S_ISREG(before.st_mode):
            before = None  # a FIFO or a device: the C loader refuses it
        loaded = load()
        try:
            now = os.stat(os.fspath(path))
        except OSError:
            now = None
        if fd is None or before is None or now is None or _identity(now) != _identity(before):
            raise RealtimeError(
                2, f"{os.fspath(path)}: the file was replaced while it was being loaded; "
                "load it again"
            )
        head = os.pread(fd, _HEADER_SIZE, 0)
        if len(head) == _HEADER_SIZE:  # the C loader checked metadata_size against the file
            head += os.pread(fd, struct.unpack_from("<Q", head, 40)[0], _HEADER_SIZE)
        return loaded, metadata_of_bytes(head)
    finally:
        if fd is not None:
            os.close(fd)


def resolve_prior_mean(prior_mean: Any, metadata: dict, where: str, what: str) -> PriorMean:
    """Check ``prior_mean=`` against the file's ``"prior_mean_required"``.

    Parameters
    ----------
    prior_mean : callable, "residual" or None
        The loader's argument.
    metadata : dict
        The file's metadata.
    where : str
        The file's name (or "model file"), for the messages.
    what : str
        How the caller gets the means, for the messages (e.g. "predict adds f(x) to
        every mean").

    Returns
    -------
    callable, "residual" or None

    Raises
    ------
    PriorMeanRequiredError
        The file requires a prior mean and ``prior_mean`` is None.
    ValueError
        ``prior_mean`` is a callable but the model was fitted without one, or a string
        other than ``"residual"``.
    TypeError
        ``prior_mean`` is neither None, a callable nor a string.
    """
    required = metadata.get("prior_mean_required") is True
    if prior_mean is None:
        if required:
            name = metadata.get("prior_mean_name")
            fitted = f"prior_mean={name}" if isinstance(name, str) else "a prior_mean"
            raise PriorMeanRequiredError(
                f"{where}: this model was fitted with {fitted}: it holds the GP of the "
                "residual y - f(x), and the C library computes the residual's mean, "
                f"without f(x). Pass prior_mean=f ({what}, as greedygp.load(path, "
                "prior_mean=f) does), or prior_mean='residual' to get the residual's mean "
                "and add f(x) yourself; the variances are the same either way"
            )
        return None
    if isinstance(prior_mean, str):
        if prior_mean != _RESIDUAL:
            raise ValueError(
                f"prior_mean must be a callable X -> Y, 'residual' or None, got {prior_mean!r}"
            )
        return _RESIDUAL
    if not callable(prior_mean):
        raise TypeError(
            "prior_mean must be a callable X -> Y, 'residual' or None, got "
            f"{type(prior_mean).__name__}"
        )
    if not required:
        raise ValueError(
            f"{where}: this model was fitted without a prior mean; load it without prior_mean"
        )
    return prior_mean


def prior_mean_values(prior_mean: PriorMean, X: np.ndarray, k: int) -> np.ndarray | None:
    """``prior_mean(X)`` as (n, k) float64 when ``prior_mean`` is a function, else None.

    Parameters
    ----------
    prior_mean : callable, "residual" or None
    X : ndarray of shape (n, n_features)
        Raw inputs.
    k : int
        Number of outputs.

    Returns
    -------
    ndarray of shape (n, k), or None

    Raises
    ------
    ValueError
        The function returned another shape, non-numbers, NaN or infinity.
    """
    if prior_mean is None or isinstance(prior_mean, str):
        return None
    from greedygp._gpr import evaluate_prior_mean

    return evaluate_prior_mean(prior_mean, X, k)


class _LoadedModel:
    """Owner of one C model handle; frees it exactly once, when garbage collected.

    Every :class:`RealtimePredictor` built on the handle (the original and its copies)
    holds a reference to this object, so the handle outlives all of them and is never
    freed twice: Python's reference counting is the C model's reference count. It also
    keeps the file's metadata (the C library does not read it).
    """

    __slots__ = ("handle", "lib", "metadata", "name")

    def __init__(self, lib: ctypes.CDLL, handle: int, metadata: dict | None = None,
                 name: str = "model file"):
        self.lib = lib
        self.handle: int | None = handle
        self.metadata: dict = {} if metadata is None else metadata
        self.name = name

    def __del__(self) -> None:
        handle, self.handle = getattr(self, "handle", None), None
        if handle:
            self.lib.ggrt_free(handle)

    def __reduce__(self):
        raise TypeError("a loaded C model cannot be pickled")


def _with_shared_hint(code: int, message: str) -> str:
    """The loader's message, plus where to go when the file is a shared-kernel model."""
    if code == 5 and "version 2" in message:  # GGRT_E_VERSION on a multi_output="shared" file
        message += (
            "; it is a multi_output='shared' model: load it with "
            "greedygp.realtime.SharedRealtimePredictor (C: ggrt_shared_load_file)"
        )
    return message


class RealtimePredictor:
    """A model file loaded into the C predictor.

    Build with :meth:`load` (a path) or :meth:`from_bytes`. The loaded model is
    read-only on the C side, and each thread that calls an instance gets its own
    variance workspace (allocated at its first call), so threads may share one
    instance without a pool; with ``n_threads > 1`` the pool serves one call at a time
    and a concurrent call raises ``GGRT_E_BUSY``. ``copy.copy(rt)`` gives a predictor
    that shares the C model (reference counted: freed once, when the last sharer is
    closed or collected) and owns its workspace and pool. Pickling raises
    :class:`TypeError` (send the file's bytes and use :meth:`from_bytes`). ``predict``
    returns fresh arrays.

    Prior mean. A model fitted with ``prior_mean=f`` holds the GP of the residual
    ``y - f(x)`` (its file says ``"prior_mean_required": true``); the C library, which
    does not read the metadata, computes the residual's mean. The loaders therefore
    refuse such a file (:class:`PriorMeanRequiredError`) unless ``prior_mean=`` says
    what to do: ``f`` (every mean then includes ``f(x)``, as
    ``greedygp.load(path, prior_mean=f).predict`` does; one Python call of ``f`` per
    predict) or ``"residual"`` (the residual's mean, the caller adds ``f(x)``, as a C
    controller does). The variances are the same either way.

    Attributes
    ----------
    n_features : int
    n_outputs : int
    n_active : list of int
        Active-set size per output.
    has_variance : bool
        Whether the file holds the factors needed for the predictive variance.
    variance_method : list of str
        Per output: ``"factor"`` (one precomputed triangular factor, the default),
        ``"compact"`` (that factor in 6 bytes per entry), ``"solves"`` (two triangular solves
        per call) or ``"none"``.
    n_threads : int
        Threads that share one :meth:`predict` call (1: the calling thread alone).
    spin : bool
        Whether the pool's workers spin between calls.
    prior_mean_required : bool
        The file's ``"prior_mean_required"``: the model was fitted with a prior mean.
    prior_mean_name : str or None
        The file's ``"prior_mean_name"`` (the function's name, for information).
    prior_mean : callable, "residual" or None
        The loader's ``prior_mean=``: a function is added to every mean.

    Examples
    --------
    >>> import numpy as np
    >>> from greedygp import SparseGPRegressor
    >>> from greedygp.realtime import RealtimePredictor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-3, 3, size=(200, 3))
    >>> Y = np.column_stack([np.sin(X[:, 0]), np.cos(X[:, 1])])
    >>> Y += 0.1 * rng.standard_normal(Y.shape)
    >>> SparseGPRegressor(n_active=30, n_em_iter=2).fit(X, Y).save("arm.ggp")
    >>> rt = RealtimePredictor.load("arm.ggp")
    >>> mean, latent_var, noisy_var = rt.predict(X[0], variance=True)
    >>> mean.shape, rt.n_outputs, rt.has_variance
    ((2,), 2, True)
    """

    def __init__(self, model: _LoadedModel, n_threads: int = 1, spin: bool = False,
                 prior_mean: PriorMean = None):
        """Wrap a loaded C model; use :meth:`load` or :meth:`from_bytes` instead."""
        lib, handle = model.lib, model.handle
        self._lib = lib
        self._model: _LoadedModel | None = model
        self._handle: int | None = handle
        self.prior_mean = resolve_prior_mean(prior_mean, model.metadata, model.name,
                                             "predict then adds f(x) to every mean")
        self.prior_mean_required = model.metadata.get("prior_mean_required") is True
        name = model.metadata.get("prior_mean_name")
        self.prior_mean_name: str | None = name if isinstance(name, str) else None
        # this predictor's own pool (copies start their own): one call at a time
        self._pool = _make_pool(lib, n_threads, spin)
        self.n_threads = _check_n_threads(n_threads)
        self.spin = bool(spin)
        self.n_features = int(lib.ggrt_n_features(handle))
        self.n_outputs = int(lib.ggrt_n_outputs(handle))
        self.n_active = [int(lib.ggrt_n_active(handle, j)) for j in range(self.n_outputs)]
        self.has_variance = bool(lib.ggrt_has_variance(handle))
        names = {0: "none", 1: "factor", 2: "solves", 3: "compact"}
        self.variance_method = [
            names.get(int(lib.ggrt_variance_method(handle, j)), "?") for j in range(self.n_outputs)
        ]
        self._work_len = int(lib.ggrt_workspace_size(handle))
        if self._pool is not None:  # one slice per thread of the pool
            self._work_len = int(lib.ggrt_pool_workspace_size(handle, self._pool.handle))
        # this predictor's own workspace (copies never share it), and one per other thread
        # that calls it: two threads sharing self._work overwrote each other's variance
        self._work = np.zeros(max(self._work_len, 1))
        self._owner = threading.get_ident()
        self._local = threading.local()

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        solve_variance: bool = False,
        compact_variance: bool = False,
        n_threads: int = 1,
        spin: bool = False,
        prior_mean: PriorMean = None,
    ) -> RealtimePredictor:
        """Load and validate a model file.

        Parameters
        ----------
        path : str or path-like
        solve_variance : bool, default False
            Compute the variance by two triangular solves per output and call (the
            formula of ``docs/model-format.md`` verbatim) instead of precomputing, at
            load, one triangular factor per output that halves the work per call.
        compact_variance : bool, default False
            Keep that factor in 6 bytes per entry (``GGRT_LOAD_COMPACT_VARIANCE``:
            float32 plus an int16 correction): 3/4 of its memory, for a relative error
            of the variance up to about 1e-5 (3.3e-6 on a fitted SARCOS model, where
            the default 8-byte factor gave 3.0e-8; ``docs/realtime.md``, "Accuracy").
            Exclusive with ``solve_variance``.
        n_threads : int, default 1
            Spread the outputs of each :meth:`predict` call over this many threads,
            the calling one included (``ggrt_predict_pool``: a pool of
            ``n_threads - 1`` worker threads started here and stopped by
            :meth:`close`). The results are bit for bit those of ``n_threads=1``; the
            variance, bound by one core's memory bandwidth, gets faster on free cores
            (``docs/realtime.md``, "Latency"). 1 starts no thread.
        spin : bool, default False
            The pool's workers spin between calls (lowest hand-off latency, a core
            each at 100 %: for dedicated cores) instead of sleeping.
        prior_mean : callable, "residual" or None, default None
            Required for a model fitted with ``prior_mean=f`` (see the class
            docstring): ``f`` itself, ``X (n, n_features) -> (n, n_outputs)`` (or
            ``(n,)`` for one output) in raw units, added to every mean; or
            ``"residual"`` to get the residual's mean. A function is refused for a
            model fitted without one; ``"residual"`` is accepted for any model.

        Returns
        -------
        RealtimePredictor

        Raises
        ------
        RealtimeError
            The file is missing, unreadable, malformed or of another version; the
            message names the problem. ``GGRT_E_THREAD`` when the pool's threads cannot
            be started.
        PriorMeanRequiredError
            The model was fitted with a prior mean and ``prior_mean`` is None.
        RealtimeUnavailableError
            The C library is not built.
        ValueError
            ``n_threads`` not an integer in [1, 256]; ``prior_mean`` a function for a
            model fitted without one, or a string other than ``"residual"``.
        """
        _check_n_threads(n_threads)
        lib = _load_library()
        flags = _load_flags(solve_variance, compact_variance)

        def load() -> int:
            handle = _c_void_p()
            err = ctypes.create_string_buffer(_ERR_LEN)
            rc = lib.ggrt_load_file_ex(os.fsencode(os.fspath(path)), flags,
                                       ctypes.byref(handle), err, _ERR_LEN)
            if rc != 0:
                raise RealtimeError(rc, _with_shared_hint(rc, err.value.decode("utf-8",
                                                                               "replace")))
            return int(handle.value)  # type: ignore[arg-type]  # not NULL on success

        # the handle is owned (and freed when collected) as soon as it exists
        model, metadata = load_with_metadata(
            path, lambda: _LoadedModel(lib, load(), name=os.fspath(path))
        )
        model.metadata = metadata
        return cls(model, n_threads, spin, prior_mean)

    @classmethod
    def from_bytes(
        cls,
        data: bytes,
        solve_variance: bool = False,
        compact_variance: bool = False,
        n_threads: int = 1,
        spin: bool = False,
        prior_mean: PriorMean = None,
    ) -> RealtimePredictor:
        """Load and validate a model from the bytes of a model file (see :meth:`load`,
        ``prior_mean`` included)."""
        _check_n_threads(n_threads)
        lib = _load_library()
        data = file_bytes(data, "RealtimePredictor.load(path)")
        handle = _c_void_p()
        err = ctypes.create_string_buffer(_ERR_LEN)
        rc = lib.ggrt_load_memory_ex(data, len(data), _load_flags(solve_variance, compact_variance),
                                     ctypes.byref(handle), err, _ERR_LEN)
        if rc != 0:
            raise RealtimeError(rc, _with_shared_hint(rc, err.value.decode("utf-8", "replace")))
        loaded = _LoadedModel(lib, int(handle.value),  # type: ignore[arg-type]  # not NULL
                              metadata_of_bytes(data))
        return cls(loaded, n_threads, spin, prior_mean)

    def close(self) -> None:
        """Stop this predictor's worker threads and release its reference to the C model.

        The model itself is freed when the last predictor sharing it (see
        :meth:`__copy__`) is closed or garbage collected. Closing twice is harmless.
        """
        self._handle = None
        self._model = None
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.close()

    def __enter__(self) -> RealtimePredictor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __copy__(self) -> RealtimePredictor:
        """An independent predictor: the read-only C model is shared (reference
        counted), the workspace and the worker pool (same ``n_threads`` and ``spin``)
        are its own, and closing either leaves the other working.
        """
        model = self._model
        if model is None:
            raise ValueError("this RealtimePredictor has been closed")
        return type(self)(model, self.n_threads, self.spin, self.prior_mean)

    def __deepcopy__(self, memo: dict) -> RealtimePredictor:
        """As :meth:`__copy__`: the C model is immutable, so sharing it is a deep copy."""
        return self.__copy__()

    def __reduce__(self):
        raise TypeError(
            "a RealtimePredictor cannot be pickled: it wraps a C model. Send the model file's "
            "bytes instead (Path(path).read_bytes()) and call RealtimePredictor.from_bytes() "
            "in the receiving process"
        )

    def _check_open(self) -> int:
        if not self._handle:
            raise ValueError("this RealtimePredictor has been closed")
        return self._handle

    def _workspace(self) -> np.ndarray:
        """The calling thread's workspace (the creating thread's is ``self._work``)."""
        if threading.get_ident() == self._owner:
            return self._work
        work = getattr(self._local, "work", None)
        if work is None:
            work = self._local.work = np.zeros(max(self._work_len, 1))
        return work

    def _raise(self, rc: int, row: int | None = None) -> None:
        message = self._lib.ggrt_strerror(rc).decode()
        if row is not None:
            message = f"input row {row}: {message}"
        raise RealtimeError(rc, message)

    def predict(
        self, x: np.ndarray, variance: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Predict every output for one raw input vector.

        Parameters
        ----------
        x : array-like of shape (n_features,), (1, n_features) or (n_features, 1)
        variance : bool, default False
            Also return the latent and noisy predictive variances (needs a model
            saved with variance factors).

        Returns
        -------
        mean : ndarray of shape (n_outputs,)
            When ``variance`` is False; ``prior_mean(x)`` included when the predictor
            was loaded with ``prior_mean=f``.
        (mean, latent_var, noisy_var) : tuple of three ndarrays of shape (n_outputs,)
            When ``variance`` is True (the mean as above).

        Raises
        ------
        RealtimeError
            Non-finite input (``GGRT_E_INPUT``), variance requested from a model
            without factors (``GGRT_E_NO_VARIANCE``), or a non-finite result from a
            numerically broken model (``GGRT_E_NUMERIC``; never a silent 0 variance).
        ValueError
            ``x`` has the wrong size, or another shape of ``n_features`` values
            (e.g. ``(2, 7)`` for 14 features: flattening it would guess the order).
        TypeError
            ``x`` is not real numbers (complex, strings, ``None``, booleans) or is a
            masked array.
        """
        handle = self._check_open()
        xa = input_vector(x, self.n_features, "x")
        mean = np.empty(self.n_outputs)
        pool = self._pool
        if not variance:
            if pool is None:
                rc = self._lib.ggrt_predict(handle, xa.ctypes.data, mean.ctypes.data, None,
                                            None, None, 0)
            else:
                rc = self._lib.ggrt_predict_pool(handle, pool.handle, xa.ctypes.data,
                                                 mean.ctypes.data, None, None, None, 0)
            if rc:
                self._raise(rc)
            self._add_prior_mean(mean, xa)
            return mean
        latent = np.empty(self.n_outputs)
        noisy = np.empty(self.n_outputs)
        work = self._workspace()
        if pool is None:
            rc = self._lib.ggrt_predict(handle, xa.ctypes.data, mean.ctypes.data,
                                        latent.ctypes.data, noisy.ctypes.data,
                                        work.ctypes.data, self._work_len)
        else:
            rc = self._lib.ggrt_predict_pool(handle, pool.handle, xa.ctypes.data,
                                             mean.ctypes.data, latent.ctypes.data,
                                             noisy.ctypes.data, work.ctypes.data,
                                             self._work_len)
        if rc:
            self._raise(rc)
        self._add_prior_mean(mean, xa)
        return mean, latent, noisy

    def _add_prior_mean(self, mean: np.ndarray, x: np.ndarray) -> None:
        """``mean`` [(n,) k] += ``prior_mean(x)`` for x [(n,) d] when it is a function."""
        values = prior_mean_values(self.prior_mean, x.reshape(-1, self.n_features),
                                   self.n_outputs)
        if values is not None:
            mean += values.reshape(mean.shape)

    def predict_output(
        self, j: int, x: np.ndarray, variance: bool = False
    ) -> float | tuple[float, float, float]:
        """Predict output ``j`` alone for one raw input (``ggrt_predict_output``).

        Parameters
        ----------
        j : int
            Output index, ``0 <= j < n_outputs``.
        x : array-like of shape (n_features,), (1, n_features) or (n_features, 1)
        variance : bool, default False

        Returns
        -------
        mean : float
            When ``variance`` is False; ``prior_mean(x)[j]`` included when the
            predictor was loaded with ``prior_mean=f``.
        (mean, latent_var, noisy_var) : tuple of float
            When ``variance`` is True.

        Raises
        ------
        RealtimeError, ValueError, TypeError
            As :meth:`predict`; also ``TypeError`` for a ``j`` that is not an
            integer and ``ValueError`` for one out of range.
        """
        handle = self._check_open()
        j = output_index(j, self.n_outputs)
        xa = input_vector(x, self.n_features, "x")
        res = np.empty(3)
        addr = res.ctypes.data
        if variance:
            rc = self._lib.ggrt_predict_output(handle, int(j), xa.ctypes.data, addr, addr + 8,
                                               addr + 16, self._workspace().ctypes.data,
                                               self._work_len)
        else:
            rc = self._lib.ggrt_predict_output(handle, int(j), xa.ctypes.data, addr, None, None,
                                               None, 0)
        if rc:
            self._raise(rc)
        values = prior_mean_values(self.prior_mean, xa[None, :], self.n_outputs)
        if values is not None:
            res[0] += values[0, j]
        return (float(res[0]), float(res[1]), float(res[2])) if variance else float(res[0])

    def predict_batch(
        self, X: np.ndarray, variance: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Predict every output for many raw inputs.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        variance : bool, default False

        Returns
        -------
        mean : ndarray of shape (n_samples, n_outputs)
            When ``variance`` is False; ``prior_mean(X)`` included when the predictor
            was loaded with ``prior_mean=f``.
        (mean, latent_var, noisy_var) : tuple of three such arrays
            When ``variance`` is True.

        Raises
        ------
        RealtimeError
            A row holds a non-finite value or gives a non-finite result (the message
            gives the row; ``GGRT_E_INPUT``, ``GGRT_E_NUMERIC``), or variance requested
            from a model without factors.
        ValueError
            ``X`` has the wrong shape.
        TypeError
            ``X`` is not real numbers (complex, strings, ``None``, booleans) or is a
            masked array.
        """
        handle = self._check_open()
        Xa = real_array(X, "X")
        if Xa.ndim != 2 or Xa.shape[1] != self.n_features:
            raise ValueError(
                f"X has shape {Xa.shape}, expected (n_samples, {self.n_features})"
            )
        Xa = np.require(Xa, np.float64, ["C", "A"])
        n = Xa.shape[0]
        mean = np.empty((n, self.n_outputs))
        failed = _c_size_t(0)
        if variance:
            latent = np.empty((n, self.n_outputs))
            noisy = np.empty((n, self.n_outputs))
            ptrs: tuple[int | None, ...] = (
                latent.ctypes.data, noisy.ctypes.data, self._workspace().ctypes.data,
                self._work_len,
            )
        else:
            ptrs = (None, None, None, 0)
        rc = self._lib.ggrt_predict_batch(handle, n, Xa.ctypes.data, mean.ctypes.data, *ptrs,
                                          ctypes.byref(failed))
        if rc:
            self._raise(rc, int(failed.value) if rc in (11, 12) else None)
        self._add_prior_mean(mean, Xa)
        if variance:
            return mean, latent, noisy
        return mean


def _bind_shared(lib: ctypes.CDLL) -> ctypes.CDLL:
    """Declare the ``greedygp_rt_shared.h`` functions on ``lib`` (once)."""
    if getattr(lib, "_shared_bound", False):
        return lib
    P = ctypes.POINTER
    for name in ("ggrt_shared_load_file", "ggrt_shared_load_memory"):
        first = [ctypes.c_char_p] if name.endswith("file") else [_c_void_p, _c_size_t]
        getattr(lib, name).argtypes = first + [
            ctypes.c_uint, P(_c_void_p), ctypes.c_char_p, _c_size_t
        ]
        getattr(lib, name).restype = ctypes.c_int
    lib.ggrt_shared_free.argtypes = [_c_void_p]
    lib.ggrt_shared_free.restype = None
    for name in ("n_features", "n_outputs", "n_active", "workspace_size"):
        getattr(lib, f"ggrt_shared_{name}").argtypes = [_c_void_p]
        getattr(lib, f"ggrt_shared_{name}").restype = _c_size_t
    lib.ggrt_shared_has_variance.argtypes = [_c_void_p]
    lib.ggrt_shared_has_variance.restype = ctypes.c_int
    lib.ggrt_shared_predict.argtypes = [_c_void_p] * 6 + [_c_size_t]
    lib.ggrt_shared_predict.restype = ctypes.c_int
    if hasattr(lib, "ggrt_shared_predict_pool"):
        lib.ggrt_shared_predict_pool.argtypes = [_c_void_p] * 7 + [_c_size_t]
        lib.ggrt_shared_predict_pool.restype = ctypes.c_int
    setattr(lib, "_shared_bound", True)  # noqa: B010 (a CDLL has no such attribute)
    return lib


class SharedRealtimePredictor:
    """A shared-kernel multi-output model file (format version 2) in ``greedygp_rt_shared``.

    The variance of every output comes from one ``m x m`` product (``G r``) and
    ``O(m)`` per output (``csrc/include/greedygp_rt_shared.h``). Each calling thread
    gets its own workspace, so threads may share one instance (without a pool).

    Parameters
    ----------
    path : str or path-like
        A file saved by ``SparseGPRegressor(multi_output="shared").save``.
    float32 : bool, default False
        Keep ``G`` in float32 (``GGRT_SHARED_LOAD_FLOAT32``): half the memory traffic
        of the variance, relative variance error of order 1e-6.
    n_threads : int, default 1
        Split the variance's product ``G r`` (blocks of 64 rows) over this many
        threads, the calling one included (``ggrt_shared_predict_pool``; a pool
        started here, stopped by :meth:`close`); the results are bit for bit those of
        ``n_threads=1``.
    spin : bool, default False
        The pool's workers spin between calls instead of sleeping.

    prior_mean : callable, "residual" or None, default None
        Required for a model fitted with ``prior_mean=f``, as for
        :meth:`RealtimePredictor.load`: ``f`` (added to every mean) or ``"residual"``.

    Attributes
    ----------
    n_features, n_outputs, n_active : int
    has_variance : bool
    n_threads : int
    prior_mean_required : bool
    prior_mean_name : str or None
    prior_mean : callable, "residual" or None
        As :class:`RealtimePredictor`'s.

    Raises
    ------
    PriorMeanRequiredError
        The model was fitted with a prior mean and ``prior_mean`` is None.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        float32: bool = False,
        n_threads: int = 1,
        spin: bool = False,
        prior_mean: PriorMean = None,
    ):
        self._pool: _Pool | None = None
        self._handle: int | None = None
        self.n_threads = _check_n_threads(n_threads)
        lib = _bind_shared(_load_library())
        self._lib = lib

        def load() -> None:
            handle = _c_void_p()
            err = ctypes.create_string_buffer(_ERR_LEN)
            rc = lib.ggrt_shared_load_file(os.fsencode(os.fspath(path)), 1 if float32 else 0,
                                           ctypes.byref(handle), err, _ERR_LEN)
            if rc:
                # the library's message starts with the path
                raise RealtimeError(rc, err.value.decode(errors="replace"))
            self._handle = handle.value  # owned from here: close() frees it

        try:
            _, metadata = load_with_metadata(path, load)
            self.prior_mean = resolve_prior_mean(prior_mean, metadata, os.fspath(path),
                                                 "predict then adds f(x) to every mean")
        except BaseException:
            self.close()
            raise
        self.prior_mean_required = metadata.get("prior_mean_required") is True
        name = metadata.get("prior_mean_name")
        self.prior_mean_name: str | None = name if isinstance(name, str) else None
        self.n_features = int(lib.ggrt_shared_n_features(self._handle))
        self.n_outputs = int(lib.ggrt_shared_n_outputs(self._handle))
        self.n_active = int(lib.ggrt_shared_n_active(self._handle))
        self.has_variance = bool(lib.ggrt_shared_has_variance(self._handle))
        self._work_len = int(lib.ggrt_shared_workspace_size(self._handle))
        # one workspace per calling thread: even the mean uses it (z and r)
        self._local = threading.local()
        try:
            self._pool = _make_pool(lib, self.n_threads, spin)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop the pool's threads and free the C model (idempotent)."""
        pool, self._pool = getattr(self, "_pool", None), None
        if pool is not None:
            pool.close()
        handle, self._handle = getattr(self, "_handle", None), None
        if handle:
            self._lib.ggrt_shared_free(handle)

    def __del__(self) -> None:
        self.close()

    def __enter__(self) -> SharedRealtimePredictor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __reduce__(self):
        raise TypeError("a loaded C model cannot be pickled")

    def predict(
        self, x: np.ndarray, variance: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Means [k] (and latent and noisy variances [k]) for one raw input ``x``
        of shape (d,), (1, d) or (d, 1); the means include ``prior_mean(x)`` when the
        predictor was loaded with ``prior_mean=f``.

        Raises
        ------
        ValueError
            ``x`` has the wrong size or another shape of ``d`` values, or the
            predictor is closed.
        TypeError
            ``x`` is not real numbers (complex, strings, ``None``, booleans) or is a
            masked array.
        RealtimeError
            Non-finite input (``GGRT_E_INPUT``) or variance asked of a mean-only file.
        """
        if not self._handle:
            raise ValueError("this SharedRealtimePredictor has been closed")
        xa = input_vector(x, self.n_features, "x")  # (d,), (1, d), (d, 1)
        work = getattr(self._local, "work", None)
        if work is None:
            work = self._local.work = np.zeros(max(self._work_len, 1))
        mean = np.empty(self.n_outputs)
        latent = np.empty(self.n_outputs) if variance else None
        noisy = np.empty(self.n_outputs) if variance else None
        outputs = (
            xa.ctypes.data,
            mean.ctypes.data,
            None if latent is None else latent.ctypes.data,
            None if noisy is None else noisy.ctypes.data,
            work.ctypes.data,
            self._work_len,
        )
        if self._pool is None:
            rc = self._lib.ggrt_shared_predict(self._handle, *outputs)
        else:
            rc = self._lib.ggrt_shared_predict_pool(self._handle, self._pool.handle, *outputs)
        if rc:
            raise RealtimeError(rc, self._lib.ggrt_strerror(rc).decode())
        values = prior_mean_values(self.prior_mean, xa[None, :], self.n_outputs)
        if values is not None:
            mean += values[0]
        if latent is not None and noisy is not None:
            return mean, latent, noisy
        return mean
