"""Reading and writing greedygp model files (format version 1).

The format is specified in ``docs/model-format.md``: a flat little-endian binary
file with a fixed header, JSON metadata, the input standardisation, one block per
output and a CRC-32 trailer. No pickle is used, so a C program can read it.

Files are written atomically (to a temporary file in the same folder, then
renamed), so a crash never leaves a half-written model behind; the new file gets
the mode of the file it replaces (or ``0666`` less the umask), and a symbolic link
at the path is written through: its target is replaced and the link kept.

Reading checks the header before anything else, then reads exactly the declared
size; it refuses anything that is not a regular file and files larger than
:data:`MAX_FILE_SIZE`. Prediction depends only on the numeric sections; the JSON
metadata is checked against a schema (:func:`validate_metadata`) so that a bad
value is a :class:`ModelFileError`, never a crash further on. The estimator's
constructor parameters are stored in the metadata, exactly (:func:`encode_parameter`:
arrays with their dtype and shape, random generators with their state); those that
cannot be (a callable) are named there and :func:`greedygp.load` warns about them
(:class:`ParameterNotStoredWarning`).
"""

from __future__ import annotations

import base64
import errno
import json
import math
import os
import secrets
import stat
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .kernels import Hyperparameters, kernel_class, kernel_from_file_id

# re-exported: the arrays a file stores for one output (greedygp.predictor defines them)
from .predictor import OutputPredictor

__all__ = [
    "FORMAT_VERSION",
    "MAGIC",
    "ModelFileError",
    "ModelFileContents",
    "OutputPredictor",
    "MAX_FILE_SIZE",
    "PARAMS_NOT_STORED_KEY",
    "PARAM_VALUES_KEY",
    "ParameterNotStoredWarning",
    "SharedSection",
    "decode_parameter",
    "encode_parameter",
    "is_model_file",
    "read_model",
    "validate_metadata",
    "write_atomically",
    "write_model",
]

MAGIC = b"GREEDYGP"
FORMAT_VERSION = 1
KERNEL_SE_ARD = 1  # the header's kernel field: StationaryARD.file_id of each kernel
KERNEL_MATERN52_ARD = 2
KERNEL_MATERN32_ARD = 3
FLAG_VARIANCE = 1
#: flag bit 1: a shared-kernel multi-output section follows the outputs (version 2 only)
FLAG_SHARED = 2
#: the format version of files with a shared section (docs/model-format.md)
SHARED_FORMAT_VERSION = 2
_HEADER = struct.Struct("<8sIIQIIIIQQQ")  # 64 bytes
_TRAILER = struct.Struct("<II")
assert _HEADER.size == 64
# Largest model file read_model() accepts by default: 16 GiB (m = 10,000 active
# points, 7 outputs with variance factors and d = 21 is 5.6 GB). Pass max_size to
# read larger files.
MAX_FILE_SIZE = 1 << 34
# Deepest JSON nesting accepted in metadata (version 1 writes depth 3).
_MAX_METADATA_DEPTH = 32
_CRC_CHUNK = 1 << 20


class ModelFileError(ValueError):
    """A model file is missing, truncated, corrupted or of an unsupported version."""


class ParameterNotStoredWarning(UserWarning):
    """:func:`greedygp.load` set parameters that the model file could not hold to their defaults.

    A callable (``callback``), an object of no type the file can encode, and so on:
    ``docs/model-format.md`` ("Parameters") lists what is stored.
    """


@dataclass
class ModelFileContents:
    """A whole model file.

    Attributes
    ----------
    x_mean, x_scale : ndarray of shape (d,)
    outputs : list of OutputPredictor, one per output
    metadata : dict
        JSON-serialisable information for ``greedygp info``.
    """

    x_mean: np.ndarray
    x_scale: np.ndarray
    outputs: list[OutputPredictor]
    metadata: dict = field(default_factory=dict)
    shared: SharedSection | None = None

    @property
    def n_features(self) -> int:
        return int(self.x_mean.shape[0])

    @property
    def has_variance(self) -> bool:
        return all(o.chol_active is not None and o.chol_m is not None for o in self.outputs)


@dataclass
class SharedSection:
    """The shared factorisation of a shared-kernel multi-output model (format version 2).

    Every output then has the same active inputs and length scales; see
    :class:`greedygp.multi_output.SharedPredictor` for the formulas.

    Attributes
    ----------
    transform : ndarray of shape (m, m) or None
        ``G = U^T L^-1`` (``None`` in a mean-only file).
    var_weights : ndarray of shape (m, k) or None
        ``sf2_j^2 lam_i / (sn2_j + sf2_j lam_i)``, all ``>= 0``.
    """

    transform: np.ndarray | None
    var_weights: np.ndarray | None


def _check_shared_outputs(outputs: list[OutputPredictor], name: str) -> None:
    """A shared section needs identical active inputs and length scales in every output."""
    first = outputs[0]
    for j, out in enumerate(outputs[1:], start=1):
        if not (
            np.array_equal(out.active_inputs, first.active_inputs)
            and np.array_equal(
                out.hyperparameters.log_lengthscale, first.hyperparameters.log_lengthscale
            )
        ):
            raise ModelFileError(
                f"{name}: output {j} of a shared model has other active inputs or length scales"
            )


def _pack_lower(matrix: np.ndarray) -> np.ndarray:
    rows, cols = np.tril_indices(matrix.shape[0])
    return matrix[rows, cols]


def _unpack_lower(packed: np.ndarray, m: int) -> np.ndarray:
    out = np.zeros((m, m))
    rows, cols = np.tril_indices(m)
    out[rows, cols] = packed
    return out


def _as_le_f64(array: np.ndarray) -> bytes:
    return np.ascontiguousarray(array, dtype="<f8").tobytes()


def encode_model(contents: ModelFileContents) -> bytes:
    """Serialise ``contents`` to the bytes of a version-1 model file."""
    d = contents.n_features
    if d < 1 or not contents.outputs:
        raise ValueError("a model file needs at least one feature and one output")
    with_variance = contents.has_variance
    kernel_names = {out.hyperparameters.kernel_name for out in contents.outputs}
    if len(kernel_names) != 1:
        raise ValueError(
            f"a model file holds one kernel for all outputs, got {sorted(kernel_names)}"
        )
    kernel_id = kernel_class(kernel_names.pop()).file_id
    validate_metadata(contents.metadata, d, len(contents.outputs), "metadata to write")
    metadata = json.dumps(contents.metadata, allow_nan=False).encode("utf-8")
    pad = (-len(metadata)) % 8
    body = [metadata, b"\0" * pad, _as_le_f64(contents.x_mean), _as_le_f64(contents.x_scale)]
    for out in contents.outputs:
        m = out.n_active
        if out.active_inputs.shape != (m, d):
            raise ValueError(
                f"active_inputs has shape {out.active_inputs.shape}, expected {(m, d)}"
            )
        hyp = out.hyperparameters
        body.append(struct.pack("<Q", m))
        body.append(
            _as_le_f64(
                np.concatenate(
                    [
                        [out.y_mean, out.y_scale],
                        hyp.log_lengthscale,
                        [hyp.log_signal_var, hyp.log_noise_var],
                    ]
                )
            )
        )
        body.append(_as_le_f64(out.active_inputs))
        body.append(_as_le_f64(out.alpha))
        if with_variance:
            assert out.chol_active is not None and out.chol_m is not None  # has_variance
            body.append(_as_le_f64(_pack_lower(out.chol_active)))
            body.append(_as_le_f64(_pack_lower(out.chol_m)))
    shared = contents.shared
    if shared is not None:
        _check_shared_outputs(contents.outputs, "model to write")
        if with_variance:
            m, k = contents.outputs[0].n_active, len(contents.outputs)
            if shared.transform is None or shared.var_weights is None:
                raise ValueError("the shared section lacks the variance arrays of this model")
            if shared.transform.shape != (m, m) or shared.var_weights.shape != (m, k):
                raise ValueError(
                    f"shared section shapes {shared.transform.shape}, "
                    f"{shared.var_weights.shape}; expected {(m, m)}, {(m, k)}"
                )
            body.append(_as_le_f64(shared.transform))
            body.append(_as_le_f64(shared.var_weights.T))  # [k][m]
    payload = b"".join(body)
    total = _HEADER.size + len(payload) + _TRAILER.size
    header = _HEADER.pack(
        MAGIC,
        FORMAT_VERSION if shared is None else SHARED_FORMAT_VERSION,
        (FLAG_VARIANCE if with_variance else 0) | (0 if shared is None else FLAG_SHARED),
        total,
        kernel_id,
        d,
        len(contents.outputs),
        0,
        len(metadata),
        0,
        0,
    )
    data = header + payload
    return data + _TRAILER.pack(_crc32(memoryview(data)), 0)


def _crc32(view: memoryview) -> int:
    """CRC-32 of ``view`` computed in 1 MiB slices (no copy of the buffer)."""
    crc = 0
    for start in range(0, len(view), _CRC_CHUNK):
        crc = zlib.crc32(view[start : start + _CRC_CHUNK], crc)
    return crc & 0xFFFFFFFF


# ------------------------------------------------------------------- metadata
def _depth(value: object, limit: int) -> int:
    """Nesting depth of a JSON value, counting no deeper than ``limit + 1``."""
    stack = [(value, 1)]
    deepest = 0
    while stack:
        item, level = stack.pop()
        deepest = max(deepest, level)
        if deepest > limit:
            return deepest
        if isinstance(item, dict):
            stack.extend((v, level + 1) for v in item.values())
        elif isinstance(item, list):
            stack.extend((v, level + 1) for v in item)
    return deepest


def _is_number(value: object) -> bool:
    return (
        isinstance(value, (int, float))
        and not isinstance(value, bool)
        and math.isfinite(float(value))
    )


def _is_index(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


_SCALAR_TYPES = (str, int, float, bool, type(None))


# ----------------------------------------------------------------- parameters
#: metadata key: the constructor parameters that ``"params"`` cannot hold exactly,
#: each encoded by :func:`encode_parameter` (docs/model-format.md, "Parameters")
PARAM_VALUES_KEY = "param_values"
#: metadata key: the parameters the file does not hold, name -> the value's type name
PARAMS_NOT_STORED_KEY = "params_not_stored"
#: dtype kinds an encoded array or NumPy scalar may have: booleans, integers, reals,
#: complex numbers, timedeltas, datetimes, byte and unicode strings (no objects)
_ARRAY_KINDS = frozenset("biufcmMSU")
#: containers (lists, tuples, dicts) nested deeper than this are not stored; each
#: adds two or three JSON levels, which keeps an encoded value within _MAX_METADATA_DEPTH
_MAX_PARAMETER_DEPTH = 8
#: the bit generators of numpy.random whose state a file can hold
_BIT_GENERATORS = ("MT19937", "PCG64", "PCG64DXSM", "Philox", "SFC64")


def _is_plain_json(value: object) -> bool:
    """True for exactly a ``str``, ``int``, ``bool``, None or finite ``float``: JSON's own."""
    if isinstance(value, float) and type(value) is float:
        return math.isfinite(value)
    return type(value) in (str, int, bool, type(None))


def _array_dtype(dtype: np.dtype) -> str:
    if dtype.kind not in _ARRAY_KINDS or dtype.fields is not None or dtype.itemsize == 0:
        raise TypeError(f"an array of dtype {dtype} cannot be stored")
    return dtype.str


def encode_parameter(value: Any, _depth: int = 0) -> Any:
    """A constructor parameter's value as JSON that :func:`decode_parameter` inverts exactly.

    Parameters
    ----------
    value : object
        ``str``, ``int``, ``bool``, None and finite ``float`` (exactly these types)
        encode as themselves; a non-finite ``float``, a NumPy scalar or array (any
        shape; booleans, integers, reals, complex numbers, datetimes and strings,
        with its dtype and byte order), a ``list``, ``tuple`` or ``dict`` with string
        keys of such values, a ``numpy.random.RandomState`` or ``Generator`` of one of
        NumPy's bit generators (its state) as an object with a ``"type"`` key.

    Returns
    -------
    object
        JSON-serialisable (``json.dumps(..., allow_nan=False)`` accepts it).

    Raises
    ------
    TypeError
        Any other value (a callable, a path, an object array, ...): it cannot be stored.
    """
    if _is_plain_json(value):
        return value
    if type(value) is float:  # inf, -inf or nan
        return {"type": "float", "hex": value.hex()}
    if _depth >= _MAX_PARAMETER_DEPTH and (
        type(value) in (list, tuple, dict, np.random.RandomState, np.random.Generator)
    ):
        raise TypeError(f"containers nested more than {_MAX_PARAMETER_DEPTH} deep")
    if isinstance(value, np.ndarray) and type(value) is np.ndarray:
        return {
            "type": "ndarray",
            "dtype": _array_dtype(value.dtype),
            "shape": [int(n) for n in value.shape],
            "data": base64.b64encode(np.ascontiguousarray(value).tobytes()).decode("ascii"),
        }
    if isinstance(value, np.generic):
        raw = np.asarray(value)
        return {
            "type": "scalar",
            "dtype": _array_dtype(raw.dtype),
            "data": base64.b64encode(raw.tobytes()).decode("ascii"),
        }
    if type(value) in (list, tuple):
        return {
            "type": type(value).__name__,
            "items": [encode_parameter(item, _depth + 1) for item in value],
        }
    if type(value) is dict:
        if not all(type(key) is str for key in value):
            raise TypeError("a dict with keys that are not strings cannot be stored")
        return {
            "type": "dict",
            "items": [[key, encode_parameter(item, _depth + 1)] for key, item in value.items()],
        }
    if type(value) is np.random.RandomState:
        state = value.get_state(legacy=False)
        if state["bit_generator"] not in _BIT_GENERATORS:
            raise TypeError(f"a RandomState of bit generator {state['bit_generator']}")
        return {"type": "random_state", "state": encode_parameter(state, _depth + 1)}
    if type(value) is np.random.Generator:
        bit_generator = value.bit_generator
        name = type(bit_generator).__name__
        if name not in _BIT_GENERATORS or type(bit_generator) is not getattr(np.random, name):
            raise TypeError(f"a Generator of bit generator {name}")
        return {"type": "generator", "state": encode_parameter(bit_generator.state, _depth + 1)}
    raise TypeError(f"a value of type {type(value).__qualname__} cannot be stored")


def _decode_bytes(encoded: dict, dtype: np.dtype, count: int) -> np.ndarray:
    data = encoded.get("data")
    if not isinstance(data, str):
        raise ValueError("'data' must be a base64 string")
    raw = base64.b64decode(data.encode("ascii"), validate=True)
    if len(raw) != count * dtype.itemsize:
        raise ValueError(
            f"'data' holds {len(raw)} bytes, {count} values of {dtype} need "
            f"{count * dtype.itemsize}"
        )
    return np.frombuffer(raw, dtype=dtype).copy()


def _decode_dtype(encoded: dict) -> np.dtype:
    text = encoded.get("dtype")
    if not isinstance(text, str):
        raise ValueError("'dtype' must be a string")
    dtype = np.dtype(text)
    _array_dtype(dtype)
    return dtype


def decode_parameter(encoded: Any, _depth: int = 0) -> Any:
    """The value that :func:`encode_parameter` encoded as ``encoded``.

    Parameters
    ----------
    encoded : object
        Parsed JSON.

    Returns
    -------
    object
        Equal to the encoded value, of its type; arrays with their dtype and shape.

    Raises
    ------
    ValueError
        ``encoded`` is not an encoding :func:`encode_parameter` writes (the message
        says what does not fit).
    """
    if not isinstance(encoded, dict):
        if not _is_plain_json(encoded):
            raise ValueError(f"{encoded!r:.40} is not an encoded value")
        return encoded
    kind = encoded.get("type")
    if _depth >= _MAX_PARAMETER_DEPTH and kind in (
        "list", "tuple", "dict", "random_state", "generator"
    ):
        raise ValueError(f"containers nested more than {_MAX_PARAMETER_DEPTH} deep")
    try:
        if kind == "float":
            text = encoded.get("hex")
            if not isinstance(text, str):
                raise ValueError("'hex' must be a string")
            return float.fromhex(text)
        if kind == "ndarray":
            dtype = _decode_dtype(encoded)
            shape = encoded.get("shape")
            if not isinstance(shape, list) or not all(_is_index(n) for n in shape):
                raise ValueError("'shape' must be a list of non-negative integers")
            if len(shape) > 32:
                raise ValueError("'shape' has more than 32 dimensions")
            return _decode_bytes(encoded, dtype, math.prod(shape)).reshape(shape)
        if kind == "scalar":
            dtype = _decode_dtype(encoded)
            return _decode_bytes(encoded, dtype, 1)[0]
        if kind in ("list", "tuple"):
            items = encoded.get("items")
            if not isinstance(items, list):
                raise ValueError("'items' must be a list")
            values = [decode_parameter(item, _depth + 1) for item in items]
            return values if kind == "list" else tuple(values)
        if kind == "dict":
            items = encoded.get("items")
            if not isinstance(items, list) or not all(
                isinstance(pair, list) and len(pair) == 2 and isinstance(pair[0], str)
                for pair in items
            ):
                raise ValueError("'items' must be a list of [string, value] pairs")
            return {key: decode_parameter(item, _depth + 1) for key, item in items}
        if kind in ("random_state", "generator"):
            state = decode_parameter(encoded.get("state"), _depth + 1)
            if not isinstance(state, dict) or state.get("bit_generator") not in _BIT_GENERATORS:
                raise ValueError(
                    f"'state' must be the state of one of {', '.join(_BIT_GENERATORS)}"
                )
            bit_generator = getattr(np.random, state["bit_generator"])()
            if kind == "random_state":
                random_state = np.random.RandomState(bit_generator)
                random_state.set_state(state)
                return random_state
            bit_generator.state = state
            return np.random.Generator(bit_generator)
    except (TypeError, KeyError, IndexError, OverflowError, AttributeError) as exc:
        raise ValueError(f"{kind}: {exc}") from None
    raise ValueError(f"unknown encoded type {kind!r}")


def validate_metadata(metadata: object, n_features: int, n_outputs: int, name: str) -> dict:
    """Check metadata against the version-1 schema (``docs/model-format.md``).

    Every key is optional and unknown keys are allowed; a known key must have
    its documented type. Prediction never reads the metadata, so this only keeps
    ``greedygp info``, :func:`greedygp.load` and the estimators' fit attributes
    from meeting a value of the wrong shape.

    Parameters
    ----------
    metadata : object
        The parsed JSON.
    n_features, n_outputs : int
        ``d`` and ``k`` from the header (lengths of the name lists and ``outputs``).
    name : str
        File name for messages.

    Returns
    -------
    dict
        ``metadata`` itself.

    Raises
    ------
    ModelFileError
        Naming the first key that does not fit the schema.
    """

    def fail(what: str) -> ModelFileError:
        return ModelFileError(f"{name}: metadata {what}")

    if not isinstance(metadata, dict):
        raise fail(f"must be a JSON object, not {type(metadata).__name__}")
    if _depth(metadata, _MAX_METADATA_DEPTH) > _MAX_METADATA_DEPTH:
        raise fail(f"is nested more than {_MAX_METADATA_DEPTH} levels deep")
    for key in ("library", "library_version", "created", "estimator"):
        if key in metadata and not isinstance(metadata[key], str):
            raise fail(f"{key!r} must be a string")
    params = metadata.get("params", {})
    if not isinstance(params, dict) or not all(
        isinstance(v, _SCALAR_TYPES) for v in params.values()
    ):
        raise fail("'params' must be an object of numbers, strings, booleans and nulls")
    values = metadata.get(PARAM_VALUES_KEY, {})
    if not isinstance(values, dict):
        raise fail(f"{PARAM_VALUES_KEY!r} must be an object")
    for key, encoded in values.items():
        try:
            decode_parameter(encoded)
        except ValueError as exc:
            raise fail(f"{PARAM_VALUES_KEY}.{key}: {exc}") from None
    not_stored = metadata.get(PARAMS_NOT_STORED_KEY, {})
    if not isinstance(not_stored, dict) or not all(
        isinstance(v, str) for v in not_stored.values()
    ):
        raise fail(f"{PARAMS_NOT_STORED_KEY!r} must be an object of strings")
    for key in ("n_samples", "n_samples_seen"):
        if key in metadata and not _is_index(metadata[key]):
            raise fail(f"{key!r} must be a non-negative integer")
    if "y_2d" in metadata and not isinstance(metadata["y_2d"], bool):
        raise fail("'y_2d' must be true or false")
    # set by an estimator fitted with prior_mean=: the file holds the GP of the residual
    if "prior_mean_required" in metadata and not isinstance(metadata["prior_mean_required"], bool):
        raise fail("'prior_mean_required' must be true or false")
    if metadata.get("prior_mean_name") is not None and not isinstance(
        metadata["prior_mean_name"], str
    ):
        raise fail("'prior_mean_name' must be a string or null")
    for key, length in (("feature_names", n_features), ("target_names", n_outputs)):
        names = metadata.get(key, [])
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise fail(f"{key!r} must be a list of strings")
        if names and len(names) != length:
            raise fail(f"{key!r} has {len(names)} names for {length} columns")
        if len(set(names)) != len(names):
            raise fail(f"{key!r} repeats a name")
    outputs = metadata.get("outputs", [])
    if not isinstance(outputs, list) or not all(isinstance(o, dict) for o in outputs):
        raise fail("'outputs' must be a list of objects")
    if outputs and len(outputs) != n_outputs:
        raise fail(f"'outputs' has {len(outputs)} entries for {n_outputs} outputs")
    for j, out in enumerate(outputs):
        active = out.get("active_set", [])
        if not isinstance(active, list) or not all(_is_index(i) for i in active):
            raise fail(f"outputs[{j}].active_set must be a list of non-negative integers")
        trace = out.get("nll_trace", [])
        if not isinstance(trace, list) or not all(_is_number(v) for v in trace):
            raise fail(f"outputs[{j}].nll_trace must be a list of finite numbers")
        for key in ("negative_log_likelihood", "log_marginal_likelihood", "fit_time"):
            if out.get(key) is not None and not _is_number(out[key]):
                raise fail(f"outputs[{j}].{key} must be a finite number or null")
        # the optimiser's outcome (the estimators' optimizer_status_ and companions)
        for key in ("n_iter", "n_failed_evaluations", "n_optimizer_runs", "n_accepted_runs"):
            if out.get(key) is not None and not _is_index(out[key]):
                raise fail(f"outputs[{j}].{key} must be a non-negative integer or null")
        status = out.get("optimizer_status")
        if status is not None and not (_is_index(status) or status == -1):
            raise fail(f"outputs[{j}].optimizer_status must be an integer >= -1 or null")
        message = out.get("optimizer_message")
        if message is not None and not isinstance(message, str):
            raise fail(f"outputs[{j}].optimizer_message must be a string or null")
    return metadata


# -------------------------------------------------------------------- writing
def _stale_temporary_files(directory: Path, name: str) -> list[Path]:
    """Temporary files of ``name`` left by writers on this machine that no longer run.

    Their names are ``.NAME.PID-TOKEN.tmp``; a process killed with SIGKILL (or
    a power cut) cannot remove its own, so the next write does.
    """
    stale = []
    prefix = f".{name}."
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return []
    for entry in entries:
        if not (entry.name.startswith(prefix) and entry.name.endswith(".tmp")):
            continue
        pid_text = entry.name[len(prefix) : -len(".tmp")].split("-", 1)[0]
        if not pid_text.isdigit() or int(pid_text) == os.getpid():
            continue
        try:
            os.kill(int(pid_text), 0)
        except ProcessLookupError:
            stale.append(Path(entry.path))
        except (PermissionError, OverflowError, OSError):
            pass  # alive under another user, or not a PID we can ask about
    return stale


def write_model(path: str | os.PathLike, contents: ModelFileContents) -> None:
    """Write ``contents`` to ``path`` atomically (see :func:`write_atomically`).

    Raises
    ------
    OSError
        If the folder is missing or not writable, the disk is full, and so on;
        nothing is left behind and an existing file is unchanged.
    """
    write_atomically(path, encode_model(contents))


def write_atomically(path: str | os.PathLike, data: bytes) -> None:
    """Replace the file at ``path`` by ``data`` so that it is complete or untouched.

    The bytes go to a temporary file in the target's folder, are flushed to
    disk, and the temporary file is renamed over the target. The file's mode is
    the replaced file's, or ``0666`` less the umask for a new file. If ``path``
    is a symbolic link, the file it points to is replaced and the link stays
    (write-through); a dangling link creates its target. Temporary files left by
    killed writers of the same path (``.NAME.PID-TOKEN.tmp`` whose PID no longer
    runs on this machine) are removed.

    Raises
    ------
    OSError
        If the folder is missing or not writable, the disk is full, ``path`` is a
        folder, a pipe or a device (``FileExistsError``: it is not replaced), and so
        on; the temporary file is removed and an existing file is unchanged.
    """
    target = Path(os.path.realpath(path))
    if target.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a directory, not a file to write", str(path))
    if target.exists() and not target.is_file():
        # the rename would put a regular file in place of a pipe or of /dev/null
        raise FileExistsError(
            errno.EEXIST, "exists and is not a regular file (a pipe or a device); refusing to "
            "replace it", str(path)
        )
    directory = target.parent
    if not directory.is_dir():
        raise FileNotFoundError(errno.ENOENT, "the folder does not exist", str(directory))
    for leftover in _stale_temporary_files(directory, target.name):
        try:
            leftover.unlink()
        except OSError:
            pass
    try:
        mode = stat.S_IMODE(os.stat(target).st_mode)
    except FileNotFoundError:
        mode = None
    tmp = directory / f".{target.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp"
    # 0o666 here lets the kernel apply the umask, as for any new file
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as handle:
            if mode is not None:
                os.fchmod(handle.fileno(), mode)
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_directory(directory)  # make the rename itself durable


def fsync_directory(directory: str | os.PathLike) -> None:
    """Flush ``directory``'s entries to disk (a new or renamed name in it), where possible.

    A folder that cannot be opened or flushed (not every platform or file system
    allows it) is left as it is.
    """
    try:
        dir_fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


def is_model_file(path: str | os.PathLike) -> bool:
    """True if ``path`` is a regular file that starts with the model-file magic."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):
            return False
        with open(path, "rb") as handle:
            return handle.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


# -------------------------------------------------------------------- reading
class _Reader:
    def __init__(self, data: memoryview, name: str):
        self.data = data
        self.pos = 0
        self.name = name
        self.end = len(data) - _TRAILER.size

    def take(self, nbytes: int, what: str) -> memoryview:
        if nbytes < 0 or self.pos + nbytes > self.end:
            raise ModelFileError(f"{self.name}: file ends inside {what} (truncated or corrupted)")
        chunk = self.data[self.pos : self.pos + nbytes]
        self.pos += nbytes
        return chunk

    def doubles(self, count: int, what: str) -> np.ndarray:
        values = np.frombuffer(self.take(8 * count, what), dtype="<f8").astype(np.float64)
        if not np.all(np.isfinite(values)):
            raise ModelFileError(f"{self.name}: non-finite value in {what}")
        return values


def _check_header(header: bytes | memoryview, name: str) -> tuple:
    """Unpack and check the fixed header; returns its fields."""
    fields = _HEADER.unpack_from(header)
    magic, version, total = fields[0], fields[1], fields[3]
    if magic != MAGIC:
        raise ModelFileError(f"{name}: not a greedygp model file (bad magic {magic!r})")
    if version not in (FORMAT_VERSION, SHARED_FORMAT_VERSION):
        raise ModelFileError(
            f"{name}: unsupported format version {version} (this greedygp reads version "
            f"{FORMAT_VERSION} and {SHARED_FORMAT_VERSION})"
        )
    if total < _HEADER.size + _TRAILER.size:
        raise ModelFileError(f"{name}: header declares only {total} bytes (corrupted)")
    return fields


def decode_model(
    data: bytes | bytearray | memoryview, name: str = "model file"
) -> ModelFileContents:
    """Parse and fully validate the bytes of a model file (no copy of ``data``)."""
    view = memoryview(data).cast("B")
    if len(view) < _HEADER.size + _TRAILER.size:
        raise ModelFileError(f"{name}: only {len(view)} bytes, too short to be a greedygp model")
    (magic, version, flags, total, kernel, d, k, res0, meta_size, res1, res2) = _check_header(
        view, name
    )
    if total != len(view):
        raise ModelFileError(
            f"{name}: header says {total} bytes but the file has {len(view)} (truncated or padded)"
        )
    crc, res3 = _TRAILER.unpack_from(view, len(view) - _TRAILER.size)
    if crc != _crc32(view[: -_TRAILER.size]):
        raise ModelFileError(f"{name}: checksum mismatch (the file is corrupted)")
    try:
        kernel_name = kernel_from_file_id(kernel).name
    except ValueError:
        raise ModelFileError(f"{name}: unknown kernel id {kernel}") from None
    if bool(flags & FLAG_SHARED) != (version == SHARED_FORMAT_VERSION):
        needs = "needs" if version == SHARED_FORMAT_VERSION else "cannot have"
        raise ModelFileError(
            f"{name}: format version {version} {needs} the shared-section flag (bit 1), "
            f"but the flags are {flags} (corrupted, or written by another program)"
        )
    if flags & ~(FLAG_VARIANCE | FLAG_SHARED) or res0 or res1 or res2 or res3:
        raise ModelFileError(f"{name}: unknown flags or non-zero reserved fields")
    if d < 1 or k < 1:
        raise ModelFileError(f"{name}: n_features={d}, n_outputs={k}; both must be >= 1")
    reader = _Reader(view, name)
    reader.pos = _HEADER.size
    try:
        metadata = json.loads(str(reader.take(meta_size, "metadata"), "utf-8"))
    except ValueError as exc:  # bad UTF-8, bad JSON, a number too long to convert
        raise ModelFileError(f"{name}: metadata is not valid UTF-8 JSON ({exc})") from None
    except RecursionError:
        raise ModelFileError(f"{name}: metadata is nested too deeply") from None
    validate_metadata(metadata, d, k, name)
    if any(reader.take((-meta_size) % 8, "metadata padding")):
        raise ModelFileError(f"{name}: non-zero metadata padding bytes")
    x_mean = reader.doubles(d, "x_mean")
    x_scale = reader.doubles(d, "x_scale")
    if np.any(x_scale <= 0):
        raise ModelFileError(f"{name}: x_scale must be positive")
    outputs = []
    for j in range(k):
        (m,) = struct.unpack("<Q", reader.take(8, f"output {j} header"))
        if m < 1 or m > len(view) // 8:
            raise ModelFileError(f"{name}: output {j} has implausible n_active={m}")
        head = reader.doubles(d + 4, f"output {j} header")
        y_mean, y_scale = float(head[0]), float(head[1])
        if y_scale <= 0:
            raise ModelFileError(f"{name}: output {j} has y_scale <= 0")
        hyp = Hyperparameters(
            head[2 : 2 + d].copy(), float(head[2 + d]), float(head[3 + d]), kernel_name
        )
        with np.errstate(over="ignore", under="ignore"):
            natural = np.exp(head[2 : 4 + d])
        # ell may be +inf (the feature is ignored); ell = 0, sf2 or sn2 = 0 or inf cannot predict
        if not (np.all(natural[:d] > 0) and np.all(np.isfinite(natural[d:]) & (natural[d:] > 0))):
            raise ModelFileError(
                f"{name}: output {j} has hyperparameters whose exponentials overflow or vanish"
            )
        active = reader.doubles(m * d, f"output {j} active_inputs").reshape(m, d)
        alpha = reader.doubles(m, f"output {j} alpha")
        chol_active = chol_m = None
        if flags & FLAG_VARIANCE:
            tri = m * (m + 1) // 2
            chol_active = _unpack_lower(reader.doubles(tri, f"output {j} chol_active"), m)
            chol_m = _unpack_lower(reader.doubles(tri, f"output {j} chol_m"), m)
            if np.any(np.diag(chol_active) <= 0) or np.any(np.diag(chol_m) <= 0):
                raise ModelFileError(f"{name}: output {j} has a Cholesky factor with diagonal <= 0")
        outputs.append(OutputPredictor(hyp, active, alpha, chol_active, chol_m, y_mean, y_scale))
    shared = None
    if flags & FLAG_SHARED:
        _check_shared_outputs(outputs, name)
        shared = SharedSection(None, None)
        if flags & FLAG_VARIANCE:
            m = outputs[0].n_active
            shared.transform = reader.doubles(m * m, "shared transform").reshape(m, m)
            shared.var_weights = reader.doubles(k * m, "shared var_weights").reshape(k, m).T.copy()
            if np.any(shared.var_weights < 0):
                raise ModelFileError(f"{name}: negative shared variance weight")
    if reader.pos != reader.end:
        raise ModelFileError(
            f"{name}: {reader.end - reader.pos} unexpected bytes before the trailer"
        )
    return ModelFileContents(x_mean, x_scale, outputs, metadata, shared)


def read_model(
    path: str | os.PathLike, *, max_size: int = MAX_FILE_SIZE
) -> ModelFileContents:
    """Read and validate a model file; raises :class:`ModelFileError` naming the problem.

    The 64-byte header is read and checked first; then exactly the size it
    declares, which must equal the file's size and be at most ``max_size``.
    FIFOs, devices, sockets and directories are refused without reading them.

    Parameters
    ----------
    path : str or path-like
    max_size : int
        Largest file accepted, in bytes (default :data:`MAX_FILE_SIZE`, 16 GiB).
    """
    path = Path(path)
    name = str(path)
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise ModelFileError(f"{name}: no such model file") from None
    except IsADirectoryError:
        raise ModelFileError(f"{name}: is a directory, not a model file") from None
    except OSError as exc:
        raise ModelFileError(f"{name}: cannot open model file ({exc.strerror})") from None
    try:
        info = os.fstat(fd)
        if stat.S_ISDIR(info.st_mode):
            raise ModelFileError(f"{name}: is a directory, not a model file")
        if not stat.S_ISREG(info.st_mode):
            raise ModelFileError(f"{name}: not a regular file (a FIFO, device or socket)")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        with os.fdopen(fd, "rb", buffering=0) as handle:
            fd = -1  # the file object owns it now
            header = _read_exactly(handle, _HEADER.size)
            if len(header) < _HEADER.size:
                raise ModelFileError(
                    f"{name}: only {len(header)} bytes, too short to be a greedygp model"
                )
            total = _check_header(header, name)[3]
            if total > max_size:
                raise ModelFileError(
                    f"{name}: header declares {total} bytes, more than the limit of {max_size} "
                    "(pass max_size to read larger files)"
                )
            if total != info.st_size:
                raise ModelFileError(
                    f"{name}: header says {total} bytes but the file has {info.st_size} "
                    "(truncated or padded)"
                )
            data = bytearray(total)
            data[: _HEADER.size] = header
            got = _HEADER.size + _read_into(handle, memoryview(data)[_HEADER.size :])
            if got != total or handle.read(1):
                raise ModelFileError(f"{name}: the file changed size while it was read")
    except OSError as exc:
        raise ModelFileError(f"{name}: cannot read model file ({exc.strerror})") from None
    finally:
        if fd >= 0:
            os.close(fd)
    return decode_model(data, name)


def _read_exactly(handle, nbytes: int) -> bytes:
    """Up to ``nbytes`` from ``handle``, fewer only at end of file."""
    buffer = bytearray(nbytes)
    got = _read_into(handle, memoryview(buffer))
    return bytes(buffer[:got])


def _read_into(handle, view: memoryview) -> int:
    """Fill ``view`` from ``handle`` until it is full or the file ends; bytes read."""
    got = 0
    while got < len(view):
        count = handle.readinto(view[got:])
        if not count:
            break
        got += count
    return got
