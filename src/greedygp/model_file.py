"""Reading and writing greedygp model files (format version 1).

The format is specified in ``docs/model-format.md``: a flat little-endian binary
file with a fixed header, JSON metadata, the input standardisation, one block per
output and a CRC-32 trailer. No pickle is used, so a C program can read it.

Files are written atomically (to a temporary file in the same folder, then
renamed), so a crash never leaves a half-written model behind.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .kernels import Hyperparameters

__all__ = [
    "FORMAT_VERSION",
    "MAGIC",
    "ModelFileError",
    "ModelFileContents",
    "OutputPredictor",
    "read_model",
    "write_model",
]

MAGIC = b"GREEDYGP"
FORMAT_VERSION = 1
KERNEL_SE_ARD = 1
FLAG_VARIANCE = 1
_HEADER = struct.Struct("<8sIIQIIIIQQQ")  # 64 bytes
_TRAILER = struct.Struct("<II")
assert _HEADER.size == 64


class ModelFileError(ValueError):
    """A model file is missing, truncated, corrupted or of an unsupported version."""


@dataclass
class OutputPredictor:
    """What one output needs for prediction (standardised units).

    Attributes
    ----------
    hyperparameters : Hyperparameters
    active_inputs : ndarray of shape (m, d)
        ``X_I``, standardised.
    alpha : ndarray of shape (m,)
        ``a = L^-T L_M^-T b``.
    chol_active : ndarray of shape (m, m) or None
        ``L``, lower triangular.
    chol_m : ndarray of shape (m, m) or None
        ``L_M``, lower triangular.
    y_mean, y_scale : float
        Target standardisation.
    """

    hyperparameters: Hyperparameters
    active_inputs: np.ndarray
    alpha: np.ndarray
    chol_active: np.ndarray | None
    chol_m: np.ndarray | None
    y_mean: float = 0.0
    y_scale: float = 1.0

    @property
    def n_active(self) -> int:
        return int(self.alpha.shape[0])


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

    @property
    def n_features(self) -> int:
        return int(self.x_mean.shape[0])

    @property
    def has_variance(self) -> bool:
        return all(o.chol_active is not None and o.chol_m is not None for o in self.outputs)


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
            body.append(_as_le_f64(_pack_lower(out.chol_active)))
            body.append(_as_le_f64(_pack_lower(out.chol_m)))
    payload = b"".join(body)
    total = _HEADER.size + len(payload) + _TRAILER.size
    header = _HEADER.pack(
        MAGIC,
        FORMAT_VERSION,
        FLAG_VARIANCE if with_variance else 0,
        total,
        KERNEL_SE_ARD,
        d,
        len(contents.outputs),
        0,
        len(metadata),
        0,
        0,
    )
    data = header + payload
    return data + _TRAILER.pack(zlib.crc32(data) & 0xFFFFFFFF, 0)


def write_model(path: str | os.PathLike, contents: ModelFileContents) -> None:
    """Write ``contents`` to ``path`` atomically (temporary file, then rename)."""
    data = encode_model(contents)
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


class _Reader:
    def __init__(self, data: bytes, name: str):
        self.data = data
        self.pos = 0
        self.name = name
        self.end = len(data) - _TRAILER.size

    def take(self, nbytes: int, what: str) -> bytes:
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


def decode_model(data: bytes, name: str = "model file") -> ModelFileContents:
    """Parse and fully validate the bytes of a model file."""
    if len(data) < _HEADER.size + _TRAILER.size:
        raise ModelFileError(f"{name}: only {len(data)} bytes, too short to be a greedygp model")
    (magic, version, flags, total, kernel, d, k, res0, meta_size, res1, res2) = _HEADER.unpack_from(
        data
    )
    if magic != MAGIC:
        raise ModelFileError(f"{name}: not a greedygp model file (bad magic {magic!r})")
    if version != FORMAT_VERSION:
        raise ModelFileError(
            f"{name}: unsupported format version {version} (this greedygp reads version "
            f"{FORMAT_VERSION})"
        )
    if total != len(data):
        raise ModelFileError(
            f"{name}: header says {total} bytes but the file has {len(data)} (truncated or padded)"
        )
    crc, res3 = _TRAILER.unpack_from(data, len(data) - _TRAILER.size)
    if crc != (zlib.crc32(data[: -_TRAILER.size]) & 0xFFFFFFFF):
        raise ModelFileError(f"{name}: checksum mismatch (the file is corrupted)")
    if kernel != KERNEL_SE_ARD:
        raise ModelFileError(f"{name}: unknown kernel id {kernel}")
    if flags & ~FLAG_VARIANCE or res0 or res1 or res2 or res3:
        raise ModelFileError(f"{name}: unknown flags or non-zero reserved fields")
    if d < 1 or k < 1:
        raise ModelFileError(f"{name}: n_features={d}, n_outputs={k}; both must be >= 1")
    reader = _Reader(data, name)
    reader.pos = _HEADER.size
    try:
        metadata = json.loads(reader.take(meta_size, "metadata").decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{name}: metadata is not valid UTF-8 JSON ({exc})") from None
    if any(reader.take((-meta_size) % 8, "metadata padding")):
        raise ModelFileError(f"{name}: non-zero metadata padding bytes")
    x_mean = reader.doubles(d, "x_mean")
    x_scale = reader.doubles(d, "x_scale")
    if np.any(x_scale <= 0):
        raise ModelFileError(f"{name}: x_scale must be positive")
    outputs = []
    for j in range(k):
        (m,) = struct.unpack("<Q", reader.take(8, f"output {j} header"))
        if m < 1 or m > len(data) // 8:
            raise ModelFileError(f"{name}: output {j} has implausible n_active={m}")
        head = reader.doubles(d + 4, f"output {j} header")
        y_mean, y_scale = float(head[0]), float(head[1])
        if y_scale <= 0:
            raise ModelFileError(f"{name}: output {j} has y_scale <= 0")
        hyp = Hyperparameters(head[2 : 2 + d].copy(), float(head[2 + d]), float(head[3 + d]))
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
    if reader.pos != reader.end:
        raise ModelFileError(
            f"{name}: {reader.end - reader.pos} unexpected bytes before the trailer"
        )
    return ModelFileContents(x_mean, x_scale, outputs, metadata)


def read_model(path: str | os.PathLike) -> ModelFileContents:
    """Read and validate a model file; raises :class:`ModelFileError` naming the problem."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ModelFileError(f"{path}: no such model file") from None
    except IsADirectoryError:
        raise ModelFileError(f"{path}: is a directory, not a model file") from None
    except OSError as exc:
        raise ModelFileError(f"{path}: cannot read model file ({exc.strerror})") from None
    return decode_model(data, str(path))
