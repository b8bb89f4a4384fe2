"""The C predictor (``csrc/``, through ``greedygp.realtime``) against the Python library.

Random models are built directly as :class:`ModelFileContents` (random active inputs,
random ``alpha``, Cholesky factors of real SE-ARD kernel matrices) and compared with a
NumPy implementation of the prediction formulas of ``docs/model-format.md``; a model
fitted by :class:`greedygp.SparseGPRegressor` is compared with its ``predict``.
"""

from __future__ import annotations

import copy
import struct
import zlib
from dataclasses import replace

import numpy as np
import pytest

from greedygp.kernels import Hyperparameters
from greedygp.model_file import (
    ModelFileContents,
    ModelFileError,
    OutputPredictor,
    decode_model,
    encode_model,
    read_model,
    write_model,
)
from greedygp.realtime import RealtimeError, RealtimePredictor, is_available

pytestmark = pytest.mark.skipif(
    not is_available(), reason="greedygp_rt C library not built (pip install . with a C compiler)"
)

RTOL = 1e-12
EPS = float(np.finfo(np.float64).eps)
# GGRT_LOAD_COMPACT_VARIANCE: relative error of a variance (the issue-11 target), and
# absolute error relative to the prior y_scale^2 (sf2 + sn2). float32 alone fails both
# on these models (up to 1e-4 relative, 3e-7 absolute), and float32 with an 8-bit
# correction fails on the fitted model of test_against_estimator (5e-4 relative).
COMPACT_RTOL, COMPACT_ATOL = 1e-5, 1e-9


def _assert_compact_variance(got: np.ndarray, ref: np.ndarray, vscale: np.ndarray) -> None:
    np.testing.assert_array_less(np.abs(got - ref), COMPACT_RTOL * ref + 1e-300)
    np.testing.assert_array_less(np.abs(got - ref), COMPACT_ATOL * vscale)


def _kernel(Z1: np.ndarray, Z2: np.ndarray, hyp: Hyperparameters) -> np.ndarray:
    """SE-ARD by explicit differences, exactly as written in docs/model-format.md."""
    diff = (Z1[:, None, :] - Z2[None, :, :]) / np.exp(hyp.log_lengthscale)
    return np.exp(hyp.log_signal_var) * np.exp(-0.5 * np.sum(diff**2, axis=-1))


def random_model(
    rng: np.random.Generator, d: int, k: int, m: int | list[int], variance: bool = True
) -> ModelFileContents:
    """A random but well-formed model: real kernel Cholesky factors, random alpha."""
    ms = [m] * k if isinstance(m, int) else list(m)
    outputs = []
    for j in range(k):
        mj = ms[j]
        hyp = Hyperparameters(
            rng.normal(0.3, 0.3, size=d), float(rng.normal(0, 0.5)), float(rng.uniform(-5, -1))
        )
        active = rng.normal(size=(mj, d))
        alpha = rng.normal(size=mj)
        chol_active = chol_m = None
        if variance:
            K = _kernel(active, active, hyp) + 1e-6 * np.exp(hyp.log_signal_var) * np.eye(mj)
            chol_active = np.linalg.cholesky(K)
            V = rng.normal(size=(mj, 3 * mj)) * 0.3
            chol_m = np.linalg.cholesky(np.exp(hyp.log_noise_var) * np.eye(mj) + V @ V.T)
        outputs.append(
            OutputPredictor(
                hyp, active, alpha, chol_active, chol_m,
                y_mean=float(rng.normal()), y_scale=float(rng.uniform(0.5, 3.0)),
            )
        )
    return ModelFileContents(
        x_mean=rng.normal(size=d), x_scale=rng.uniform(0.5, 2.0, size=d), outputs=outputs,
        metadata={"library": "greedygp", "test": True},
    )


def reference_predict(contents: ModelFileContents, X: np.ndarray):
    """NumPy implementation of docs/model-format.md "Prediction": mean, latent, noisy."""
    Z = (X - contents.x_mean) / contents.x_scale
    means, latents, noisys = [], [], []
    for out in contents.outputs:
        hyp = out.hyperparameters
        Ks = _kernel(Z, out.active_inputs, hyp)  # (n, m)
        means.append(out.y_mean + out.y_scale * Ks @ out.alpha)
        if out.chol_active is not None:
            from scipy.linalg import solve_triangular

            W = solve_triangular(out.chol_active, Ks.T, lower=True)
            U = solve_triangular(out.chol_m, W, lower=True)
            sf2, sn2 = np.exp(hyp.log_signal_var), np.exp(hyp.log_noise_var)
            lat = out.y_scale**2 * np.maximum(
                sf2 - np.sum(W**2, axis=0) + sn2 * np.sum(U**2, axis=0), 0.0
            )
            latents.append(lat)
            noisys.append(lat + out.y_scale**2 * sn2)
    mean = np.stack(means, axis=1)
    if latents:
        return mean, np.stack(latents, axis=1), np.stack(noisys, axis=1)
    return mean, None, None


def _mean_scale(contents: ModelFileContents, X: np.ndarray) -> np.ndarray:
    """|y_mean| + y_scale * sum_i |k_i alpha_i|: the size of the terms the mean sums.

    The relative tolerance applies to this (the condition of the sum); it equals |mean|
    up to cancellation between the terms.
    """
    Z = (X - contents.x_mean) / contents.x_scale
    cols = []
    for out in contents.outputs:
        Ks = _kernel(Z, out.active_inputs, out.hyperparameters)
        cols.append(abs(out.y_mean) + out.y_scale * np.abs(Ks) @ np.abs(out.alpha))
    return np.stack(cols, axis=1)


def _var_scale(contents: ModelFileContents) -> np.ndarray:
    """y_scale^2 * (sf2 + sn2) per output: the size of the terms of the variance."""
    return np.array([
        o.y_scale**2 * (np.exp(o.hyperparameters.log_signal_var)
                        + np.exp(o.hyperparameters.log_noise_var))
        for o in contents.outputs
    ])


def _var_tolerance(contents: ModelFileContents) -> np.ndarray:
    """Per output, the bound docs/realtime.md states for a variance (not the compact one).

    ``y_scale^2 (sf2 + sn2) max(1e-12, 2 eps cond(L))``, ``cond(L)`` the 2-norm condition
    number of the stored ``chol_active``: the variance subtracts from ``sf2`` a quadratic
    form in the kernel vector whose terms grow like ``cond(L)``, so the rounding of the
    double kernel values (C and Python alike) moves it by up to about ``eps cond(L)`` of
    the prior (at most 0.46 of that, C against Python, on the fitted models with
    cond(L) >= 2250 of benchmarks/bench_c_variance_accuracy.py). The bound is
    1e-12 where ``cond(L)`` <= 2250: every random model of :func:`random_model`.
    """
    return _var_scale(contents) * np.array([
        max(RTOL, 2 * EPS * float(np.linalg.cond(o.chol_active))) for o in contents.outputs
    ])


def _inputs(rng: np.random.Generator, contents: ModelFileContents, n: int) -> np.ndarray:
    """Raw inputs near and between the active points (some far away)."""
    d = contents.n_features
    z = rng.normal(size=(n, d)) * rng.choice([0.3, 1.0, 3.0], size=(n, 1))
    near = min(n // 4, contents.outputs[0].n_active)
    z[:near] = contents.outputs[0].active_inputs[:near] + 1e-3 * z[:near]
    return contents.x_mean + contents.x_scale * z


@pytest.mark.parametrize(
    ("d", "k", "m"),
    [(1, 1, 1), (3, 2, 7), (21, 7, 50), (5, 3, [1, 9, 300]), (21, 2, 257), (70, 1, 40)],
)
@pytest.mark.parametrize("variance_mode", ["factor", "solves", "compact"])
def test_matches_reference(tmp_path, d, k, m, variance_mode):
    rng = np.random.default_rng(zlib.crc32(repr((d, k, m)).encode()))
    contents = random_model(rng, d, k, m)
    path = tmp_path / "model.ggp"
    write_model(path, contents)
    X = _inputs(rng, contents, 40)
    ref_mean, ref_lat, ref_noisy = reference_predict(contents, X)

    with RealtimePredictor.load(path, solve_variance=variance_mode == "solves",
                                compact_variance=variance_mode == "compact") as rt:
        assert rt.n_features == d and rt.n_outputs == k and rt.has_variance
        assert rt.variance_method == [variance_mode] * k
        assert rt.n_active == ([m] * k if isinstance(m, int) else m)
        mean_b, lat_b, noisy_b = rt.predict_batch(X, variance=True)
        scale = _mean_scale(contents, X)
        vscale = _var_scale(contents)
        np.testing.assert_array_less(np.abs(mean_b - ref_mean), RTOL * scale)
        vscale = np.broadcast_to(vscale, lat_b.shape)
        if variance_mode == "compact":
            _assert_compact_variance(lat_b, ref_lat, vscale)
            _assert_compact_variance(noisy_b, ref_noisy, vscale)
        else:
            vtol = np.broadcast_to(_var_tolerance(contents), lat_b.shape)
            np.testing.assert_array_less(np.abs(lat_b - ref_lat), vtol)
            np.testing.assert_array_less(np.abs(noisy_b - ref_noisy), vtol)
        # and to 1e-12 relative to itself wherever the sum cancels by less than 100x
        ok = np.abs(ref_mean) >= 1e-2 * scale
        assert ok.mean() > 0.3
        np.testing.assert_allclose(mean_b[ok], ref_mean[ok], rtol=RTOL, atol=0)
        for i in range(len(X)):
            mean = rt.predict(X[i])
            np.testing.assert_array_equal(mean, mean_b[i])
            m1, l1, n1 = rt.predict(X[i], variance=True)
            np.testing.assert_array_equal(m1, mean_b[i])
            np.testing.assert_array_equal(l1, lat_b[i])
            np.testing.assert_array_equal(n1, noisy_b[i])
        np.testing.assert_array_equal(rt.predict_batch(X), mean_b)
        for j in range(k):
            assert rt.predict_output(j, X[0]) == mean_b[0, j]
            assert rt.predict_output(j, X[1], variance=True) == (
                mean_b[1, j], lat_b[1, j], noisy_b[1, j])
        with pytest.raises(ValueError, match="out of range"):
            rt.predict_output(k, X[0])


def test_from_bytes_and_mean_only_model(tmp_path):
    rng = np.random.default_rng(3)
    contents = random_model(rng, 4, 2, 30, variance=False)
    rt = RealtimePredictor.from_bytes(encode_model(contents))
    assert not rt.has_variance and rt.variance_method == ["none", "none"]
    X = _inputs(rng, contents, 10)
    ref_mean, _, _ = reference_predict(contents, X)
    np.testing.assert_array_less(np.abs(rt.predict_batch(X) - ref_mean),
                                 RTOL * _mean_scale(contents, X))
    with pytest.raises(RealtimeError, match="no variance") as info:
        rt.predict(X[0], variance=True)
    assert info.value.name == "GGRT_E_NO_VARIANCE"


def test_bad_inputs_raise():
    rng = np.random.default_rng(4)
    contents = random_model(rng, 3, 1, 5)
    rt = RealtimePredictor.from_bytes(encode_model(contents))
    with pytest.raises(ValueError, match="3 features"):
        rt.predict(np.zeros(4))
    with pytest.raises(RealtimeError, match="non-finite") as info:
        rt.predict(np.array([0.0, np.nan, 0.0]))
    assert info.value.name == "GGRT_E_INPUT"
    X = np.zeros((5, 3))
    X[3, 2] = np.inf
    with pytest.raises(RealtimeError, match="row 3"):
        rt.predict_batch(X)
    with pytest.raises(ValueError, match="shape"):
        rt.predict_batch(np.zeros((2, 2)))
    assert rt.predict_batch(np.zeros((0, 3))).shape == (0, 1)
    rt.close()
    with pytest.raises(ValueError, match="closed"):
        rt.predict(np.zeros(3))


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(RealtimeError, match="cannot open") as info:
        RealtimePredictor.load(tmp_path / "nope.ggp")
    assert info.value.name == "GGRT_E_IO"
    with pytest.raises(RealtimeError, match="not a regular file") as info:
        RealtimePredictor.load(tmp_path)
    assert info.value.name == "GGRT_E_IO"


# ------------------------------------------- the file loader reads the header first

_LOAD_SCRIPT = r"""
import resource, sys, time
from greedygp.realtime import RealtimeError, RealtimePredictor
for path in sys.argv[1:]:
    start = time.perf_counter()
    try:
        RealtimePredictor.load(path)
        result = "loaded"
    except RealtimeError as exc:
        result = f"{exc.name} {exc.message}"
    print(f"{time.perf_counter() - start:.3f}", result, flush=True)
# peak RSS of this process image: VmHWM (ru_maxrss also counts the forked parent's)
try:
    status = open("/proc/self/status").read().split("VmHWM:")[1]
    print(int(status.split()[0]))
except (OSError, IndexError):
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def _load_in_child(*paths) -> tuple[list[tuple[float, str]], float]:
    """Load each path in one child process (a hang or crash fails the test, not pytest).

    Returns ([(seconds, "NAME message") per path], peak resident set of the child in MB).
    """
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", _LOAD_SCRIPT, *map(str, paths)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    results = [(float(line.split(" ", 1)[0]), line.split(" ", 1)[1]) for line in lines[:-1]]
    return results, int(lines[-1]) / 1024


@pytest.mark.skipif(not hasattr(__import__("os"), "mkfifo"), reason="no FIFOs on this OS")
def test_fifo_is_refused_without_blocking(tmp_path):
    import os

    fifo = tmp_path / "model.ggp"
    os.mkfifo(fifo)
    [(_, result)], _ = _load_in_child(fifo)  # the old loader blocked here until the timeout
    assert result.startswith("GGRT_E_IO") and "not a regular file" in result


@pytest.mark.skipif(not __import__("os").path.exists("/dev/zero"), reason="no /dev/zero")
def test_device_is_refused():
    with pytest.raises(RealtimeError, match="not a regular file") as info:
        RealtimePredictor.load("/dev/zero")
    assert info.value.name == "GGRT_E_IO"


def _sparse_file(path, size: int, header: bytes) -> None:
    with open(path, "wb") as f:
        f.write(header)
        f.truncate(size)


def _header(total: int, magic: bytes = b"GREEDYGP", version: int = 1) -> bytes:
    return magic + struct.pack("<IIQIIII", version, 1, total, 1, 1, 1, 0) + bytes(24)


def test_large_files_are_refused_from_their_header_without_reading_them(tmp_path):
    """300 MB of garbage, and a file over GGRT_MAX_FILE_SIZE (4 GiB): refused unread.

    The old loader read the whole file into memory before looking at its header.
    """
    size = 300 * 2**20
    cases = [
        (size, b"\x7fELF" + bytes(60), "GGRT_E_NOT_MODEL"),
        (size, _header(size, version=2), "GGRT_E_VERSION"),
        (size, _header(size + 8), "GGRT_E_SIZE"),  # the declared size is not the file's
        (2**32 + 72, _header(2**32 + 72), "GGRT_E_SIZE"),  # over the 4 GiB limit
    ]
    paths = []
    for i, (file_size, header, _) in enumerate(cases):
        paths.append(tmp_path / f"big{i}.ggp")
        try:
            _sparse_file(paths[-1], file_size, header)
        except OSError as exc:
            pytest.skip(f"cannot create a sparse {file_size}-byte file here: {exc}")
    results, maxrss_mb = _load_in_child(*paths)
    for (_, _, expected), (seconds, result) in zip(cases, results, strict=True):
        assert result.startswith(expected), (expected, result)
        assert seconds < 2, (result, seconds)
    assert "over the loader's limit" in results[-1][1]
    assert maxrss_mb < 250, maxrss_mb  # Python and numpy; the files are 300 MB and 4 GiB
    # a consistent header is read in full, and then the checksum fails
    path = tmp_path / "crc.ggp"
    _sparse_file(path, 2**20, _header(2**20))
    with pytest.raises(RealtimeError) as info:
        RealtimePredictor.load(path)
    assert info.value.name == "GGRT_E_CHECKSUM"


def test_short_files_name_the_problem(tmp_path):
    path = tmp_path / "short.ggp"
    for data, expected in ((b"", "GGRT_E_SIZE"), (b"GREEDYGP", "GGRT_E_SIZE"),
                           (b"hello", "GGRT_E_SIZE"), (b"not a model, really", "GGRT_E_NOT_MODEL"),
                           (_header(72)[:64] + bytes(8), "GGRT_E_CHECKSUM")):
        path.write_bytes(data)
        with pytest.raises(RealtimeError) as info:
            RealtimePredictor.load(path)
        assert info.value.name == expected, (data, info.value)
    # the whole corpus gives the same code through the file loader as from memory
    for what, data, _ in malformed_corpus(0)[::7]:
        path.write_bytes(data)
        with pytest.raises(RealtimeError) as from_file:
            RealtimePredictor.load(path)
        with pytest.raises(RealtimeError) as from_memory:
            RealtimePredictor.from_bytes(data)
        assert from_file.value.name == from_memory.value.name, what


# --------------------------------------------------------------- malformed files


def _refresh(data: bytearray) -> bytes:
    """Recompute total_size and CRC so that a deliberate edit reaches deeper checks."""
    struct.pack_into("<Q", data, 16, len(data))
    struct.pack_into("<I", data, len(data) - 8, zlib.crc32(bytes(data[:-8])) & 0xFFFFFFFF)
    return bytes(data)


def _offsets(contents: ModelFileContents, data: bytes) -> dict[str, int]:
    """Byte offsets of a few fields of the first output (for targeted corruption)."""
    meta = struct.unpack_from("<Q", data, 40)[0]
    d = contents.n_features
    x_mean = 64 + meta + (-meta) % 8
    out0 = x_mean + 16 * d
    m = contents.outputs[0].n_active
    head = out0 + 8
    active = head + 8 * (d + 4)
    alpha = active + 8 * m * d
    chol = alpha + 8 * m
    return {"x_mean": x_mean, "x_scale": x_mean + 8 * d, "m": out0, "y_scale": head + 8,
            "log_ell": head + 16, "active": active, "alpha": alpha, "chol": chol,
            "chol_m": chol + 8 * (m * (m + 1) // 2)}


def malformed_corpus(seed: int = 0) -> list[tuple[str, bytes, str | None]]:
    """(description, bytes, expected error name or None) of malformed model files.

    Every entry must be rejected by both the Python reader and the C library.
    """
    rng = np.random.default_rng(seed)
    contents = random_model(rng, 3, 2, 6)
    good = encode_model(contents)
    off = _offsets(contents, good)
    corpus: list[tuple[str, bytes, str | None]] = []
    # truncations at every interesting length, and padding
    for cut in sorted({0, 1, 8, 63, 64, 71, 72, len(good) // 2, len(good) - 9, len(good) - 8,
                       len(good) - 1, *rng.integers(1, len(good), size=20).tolist()}):
        corpus.append((f"truncated to {cut}", good[:cut], None))
    corpus.append(("padded", good + b"\0" * 8, "GGRT_E_SIZE"))
    # bit flips anywhere (the CRC catches them; flips in the header fields may be caught
    # earlier by magic, version or size)
    for pos in [*range(0, 64, 3), *rng.integers(64, len(good), size=60).tolist()]:
        flipped = bytearray(good)
        flipped[pos] ^= 1 << int(rng.integers(8))
        corpus.append((f"bit flip at byte {pos}", bytes(flipped), None))
    corpus.append(("crc wrong", good[:-8] + struct.pack("<I", 0) + good[-4:], "GGRT_E_CHECKSUM"))

    def edited(name, offset, fmt, value, expected):
        data = bytearray(good)
        struct.pack_into(fmt, data, offset, value)
        corpus.append((name, _refresh(data), expected))

    corpus.append(("bad magic", _refresh(bytearray(b"GREEDYGQ" + good[8:])), "GGRT_E_NOT_MODEL"))
    for v in (0, 2, 3, 0xFFFFFFFF):
        edited(f"version {v}", 8, "<I", v, "GGRT_E_VERSION")
    edited("unknown flag bit", 12, "<I", 3, "GGRT_E_INVALID")
    edited("kernel 4", 24, "<I", 4, "GGRT_E_INVALID")  # 1-3: SE, Matern-5/2, Matern-3/2
    edited("d = 0", 28, "<I", 0, "GGRT_E_INVALID")
    edited("d too large", 28, "<I", 0xFFFFFFFF, "GGRT_E_SIZE")
    edited("k = 0", 32, "<I", 0, "GGRT_E_INVALID")
    edited("k = 3 (one block missing)", 32, "<I", 3, "GGRT_E_SIZE")
    edited("k = 1 (trailing bytes)", 32, "<I", 1, "GGRT_E_SIZE")
    edited("reserved0", 36, "<I", 1, "GGRT_E_INVALID")
    edited("metadata size huge", 40, "<Q", 2**64 - 1, "GGRT_E_SIZE")
    edited("metadata size past end", 40, "<Q", len(good), "GGRT_E_SIZE")
    edited("reserved1", 48, "<Q", 1, "GGRT_E_INVALID")
    edited("reserved2", 56, "<Q", 1, "GGRT_E_INVALID")
    edited("reserved3", len(good) - 4, "<I", 1, "GGRT_E_INVALID")
    edited("flags without variance", 12, "<I", 0, "GGRT_E_SIZE")
    edited("n_active = 0", off["m"], "<Q", 0, "GGRT_E_INVALID")
    edited("n_active huge", off["m"], "<Q", 2**64 - 1, "GGRT_E_SIZE")
    edited("n_active 2^61", off["m"], "<Q", 2**61, "GGRT_E_SIZE")
    edited("n_active 2^32 + 6", off["m"], "<Q", 2**32 + 6, "GGRT_E_SIZE")
    edited("n_active + 1", off["m"], "<Q", 7, None)
    edited("n_active - 1", off["m"], "<Q", 5, None)
    for field in ("x_mean", "x_scale", "y_scale", "log_ell", "active", "alpha", "chol",
                  "chol_m"):
        for bad in (np.nan, np.inf, -np.inf):
            edited(f"{field} = {bad}", off[field], "<d", bad, "GGRT_E_INVALID")
    edited("x_scale = 0", off["x_scale"], "<d", 0.0, "GGRT_E_INVALID")
    edited("x_scale < 0", off["x_scale"], "<d", -1.0, "GGRT_E_INVALID")
    edited("y_scale = 0", off["y_scale"], "<d", 0.0, "GGRT_E_INVALID")
    edited("y_scale < 0", off["y_scale"], "<d", -2.0, "GGRT_E_INVALID")
    edited("chol diagonal 0", off["chol"], "<d", 0.0, "GGRT_E_INVALID")
    edited("chol_m diagonal < 0", off["chol_m"], "<d", -1.0, "GGRT_E_INVALID")
    corpus.append(("empty", b"", "GGRT_E_SIZE"))
    corpus.append(("text", b"hello, this is not a model at all" * 3, "GGRT_E_NOT_MODEL"))
    return corpus


def test_good_file_loads():
    rng = np.random.default_rng(0)
    contents = random_model(rng, 3, 2, 6)
    RealtimePredictor.from_bytes(encode_model(contents)).close()


@pytest.mark.parametrize("seed", [0, 1])
def test_malformed_corpus_rejected(seed):
    corpus = malformed_corpus(seed)
    assert len(corpus) > 150
    for what, data, expected in corpus:
        with pytest.raises(RealtimeError) as info:
            RealtimePredictor.from_bytes(data)
        assert info.value.message.startswith("model: "), what
        if expected is not None:
            assert info.value.name == expected, (what, info.value)
        with pytest.raises(ModelFileError):  # the Python reader agrees
            decode_model(data)


def test_c_rejects_exactly_when_python_does_on_random_corruption():
    """Random multi-byte corruption with a fixed-up CRC: C and Python agree."""
    rng = np.random.default_rng(7)
    contents = random_model(rng, 2, 2, 4)
    good = bytearray(encode_model(contents))
    meta_end = 64 + struct.unpack_from("<Q", good, 40)[0]
    for _ in range(300):
        data = bytearray(good)
        for _ in range(int(rng.integers(1, 4))):
            pos = int(rng.integers(meta_end, len(data) - 8)) if rng.random() < 0.8 else int(
                rng.integers(0, 64))
            data[pos] = int(rng.integers(256))
        data = bytearray(_refresh(data)) if rng.random() < 0.5 else data
        try:
            decode_model(bytes(data))
            python_ok = True
        except (ModelFileError, ValueError, OverflowError, MemoryError):
            python_ok = False
        try:
            RealtimePredictor.from_bytes(bytes(data)).close()
            c_ok, c_message = True, ""
        except RealtimeError as exc:
            c_ok, c_message = False, exc.message
        if python_ok and not c_ok:
            # documented extra C checks: values whose pre-scaling overflows, and
            # non-zero bytes in the metadata padding
            assert "out of range" in c_message or "padding" in c_message, c_message
        else:
            assert c_ok == python_ok, bytes(data[:64]).hex()


def test_against_estimator(tmp_path):
    """C predictions equal SparseGPRegressor.predict of a fitted, saved model."""
    greedygp = pytest.importorskip("greedygp")
    if not hasattr(greedygp, "SparseGPRegressor") or not hasattr(greedygp, "load"):
        pytest.skip("greedygp.SparseGPRegressor / greedygp.load not available yet")
    rng = np.random.default_rng(11)
    X = rng.uniform(-2, 2, size=(300, 3)) * [1.0, 5.0, 0.2] + [0.0, 10.0, -1.0]
    Y = np.stack([np.sin(X[:, 0]) + 0.1 * X[:, 1], np.cos(X[:, 2] * 4) * X[:, 0]], axis=1)
    Y += 0.05 * rng.normal(size=Y.shape)
    est = greedygp.SparseGPRegressor(n_active=40).fit(X, Y)
    path = tmp_path / "fitted.ggp"
    est.save(path)
    Xt = rng.uniform(-2.5, 2.5, size=(50, 3)) * [1.0, 5.0, 0.2] + [0.0, 10.0, -1.0]
    mean_py, std_py = est.predict(Xt, return_std=True)
    _, noisy_std_py = est.predict(Xt, return_std=True, include_noise=True)
    mean_py, std_py, noisy_std_py = (
        np.asarray(a).reshape(len(Xt), -1) for a in (mean_py, std_py, noisy_std_py)
    )
    loaded_mean = np.asarray(greedygp.load(path).predict(Xt)).reshape(len(Xt), -1)
    np.testing.assert_array_equal(loaded_mean, mean_py)
    contents = read_model(path)
    for mode in ("factor", "solves", "compact"):
        with RealtimePredictor.load(path, solve_variance=mode == "solves",
                                    compact_variance=mode == "compact") as rt:
            assert rt.variance_method == [mode] * 2
            mean_c, latent_c, noisy_c = rt.predict_batch(Xt, variance=True)
        np.testing.assert_array_less(np.abs(mean_c - mean_py), RTOL * _mean_scale(contents, Xt))
        vscale = np.broadcast_to(_var_scale(contents), latent_c.shape)
        if mode == "compact":
            _assert_compact_variance(latent_c, std_py**2, vscale)
            _assert_compact_variance(noisy_c, noisy_std_py**2, vscale)
        else:
            vtol = np.broadcast_to(_var_tolerance(contents), latent_c.shape)
            np.testing.assert_array_less(np.abs(latent_c - std_py**2), vtol)
            np.testing.assert_array_less(np.abs(noisy_c - noisy_std_py**2), vtol)


# ------------------------------------------------------------- copies and pickling

_COPY_SCRIPT = r"""
import copy, gc, sys
import numpy as np
from greedygp.realtime import RealtimePredictor
rt = RealtimePredictor.from_bytes(open(sys.argv[1], "rb").read())
x = np.linspace(-1.0, 1.0, rt.n_features)
expect = rt.predict(x, variance=True)
shallow, deep = copy.copy(rt), copy.deepcopy(rt)
assert shallow._work is not rt._work and deep._work is not rt._work
rt.close()
rt.close()
for c in (shallow, deep):
    for a, b in zip(c.predict(x, variance=True), expect):
        assert np.array_equal(a, b)
del rt
gc.collect()
shallow.close()
for a, b in zip(deep.predict(x, variance=True), expect):
    assert np.array_equal(a, b)
third = copy.copy(deep)
del deep
gc.collect()
for a, b in zip(third.predict(x, variance=True), expect):
    assert np.array_equal(a, b)
del shallow, third
gc.collect()
print("copies ok")
"""


def test_copies_are_independent_and_the_handle_is_freed_once(tmp_path):
    """copy/deepcopy share the C model safely; a crash in the child fails the test."""
    import subprocess
    import sys

    path = tmp_path / "model.ggp"
    write_model(path, random_model(np.random.default_rng(21), 4, 2, 30))
    done = subprocess.run([sys.executable, "-c", _COPY_SCRIPT, str(path)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, (done.returncode, done.stderr[-2000:])
    assert "copies ok" in done.stdout


def test_copies_predict_concurrently_with_their_own_workspace():
    import copy
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(22)
    rt = RealtimePredictor.from_bytes(encode_model(random_model(rng, 5, 3, 60)))
    X = rng.normal(size=(200, 5))
    expect = rt.predict_batch(X, variance=True)

    def run(pred: RealtimePredictor) -> list[np.ndarray]:
        rows = [pred.predict(x, variance=True) for x in X]
        return [np.stack([r[i] for r in rows]) for i in range(3)]

    copies = [copy.copy(rt) for _ in range(4)]
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(run, copies))
    for got in results:
        for a, b in zip(got, expect, strict=True):
            np.testing.assert_array_equal(a, b)


def test_pickle_raises_a_clear_type_error():
    import pickle

    rt = RealtimePredictor.from_bytes(encode_model(random_model(np.random.default_rng(23),
                                                                2, 1, 5)))
    with pytest.raises(TypeError, match="cannot be pickled.*from_bytes"):
        pickle.dumps(rt)
    rt.close()
    with pytest.raises(ValueError, match="closed"):
        __import__("copy").copy(rt)


# ------------------------------------------------ non-finite and negative variances


def _one_point_model(chol_active: float, chol_m: float = 1e4) -> ModelFileContents:
    """m = 1, d = 1, sf2 = 2: at the active point, latent = sf2 - sf2^2 / L^2 + tiny."""
    hyp = Hyperparameters(np.zeros(1), float(np.log(2.0)), float(np.log(1e-2)))
    out = OutputPredictor(hyp, np.zeros((1, 1)), np.ones(1), np.array([[chol_active]]),
                          np.array([[chol_m]]), y_mean=0.0, y_scale=1.0)
    return ModelFileContents(x_mean=np.zeros(1), x_scale=np.ones(1), outputs=[out],
                             metadata={"library": "greedygp", "test": True})


@pytest.mark.parametrize("solve_variance", [False, True])
def test_round_off_below_zero_is_clamped_but_a_real_negative_is_an_error(solve_variance):
    """Latent variance -eps*sf2: 0 within GGRT_VARIANCE_RTOL (1e-6), else GGRT_E_NUMERIC."""
    sf2 = 2.0
    for eps, ok in ((1e-9, True), (5e-7, True), (1e-4, False), (0.5, False)):
        data = encode_model(_one_point_model(np.sqrt(sf2 * (1 - eps))))
        with RealtimePredictor.from_bytes(data, solve_variance=solve_variance) as rt:
            if ok:
                mean, lat, noisy = rt.predict(np.zeros(1), variance=True)
                assert lat[0] == 0.0 and noisy[0] == pytest.approx(1e-2), eps
            else:
                with pytest.raises(RealtimeError, match="non-finite or negative") as info:
                    rt.predict(np.zeros(1), variance=True)
                assert info.value.name == "GGRT_E_NUMERIC", eps
                # the mean alone is still fine
                assert rt.predict(np.zeros(1))[0] == pytest.approx(sf2)
    # a positive variance is not touched: L^2 = 2 sf2 gives sf2 / 2 (+ a 1e-8 term)
    with RealtimePredictor.from_bytes(encode_model(_one_point_model(2.0))) as rt:
        assert rt.predict(np.zeros(1), variance=True)[1][0] == pytest.approx(1.0, rel=1e-7)


@pytest.mark.parametrize("solve_variance", [False, True])
@pytest.mark.parametrize("value", [1e300, -1e300, 1e200])
def test_huge_cholesky_entry_gives_an_error_not_a_zero_variance(value, solve_variance):
    """A valid file (finite entries, right CRC) whose variance overflows: never 0 + OK."""
    rng = np.random.default_rng(5)
    contents = random_model(rng, 3, 2, 6)
    good = encode_model(contents)
    data = bytearray(good)
    struct.pack_into("<d", data, _offsets(contents, good)["chol"] + 8, value)  # L[1, 0]
    data = _refresh(data)
    decode_model(data)  # a well-formed file for the Python reader as well
    X = _inputs(rng, contents, 6)
    with RealtimePredictor.from_bytes(data, solve_variance=solve_variance) as rt:
        with pytest.raises(RealtimeError) as info:
            rt.predict(X[0], variance=True)
        assert info.value.name == "GGRT_E_NUMERIC"
        with pytest.raises(RealtimeError, match="row 0") as info:
            rt.predict_batch(X, variance=True)
        assert info.value.name == "GGRT_E_NUMERIC"
        # the raw C call writes NaN for output 0 and valid numbers for output 1
        res = np.full(6, -1.0)
        addr = res.ctypes.data
        rc = rt._lib.ggrt_predict(rt._handle, np.ascontiguousarray(X[0]).ctypes.data, addr,
                                  addr + 16, addr + 32, rt._work.ctypes.data, rt._work_len)
        assert rc == 12
        assert np.isnan(res[2]) and np.isnan(res[4])  # latent and noisy of output 0
        assert np.isfinite(res[[0, 1, 3, 5]]).all() and res[3] >= 0
        # the mean does not involve the factor
        np.testing.assert_allclose(rt.predict(X[0]), res[:2])


@pytest.mark.parametrize("kernel", ["matern52", "matern32"])
def test_matern_models_predict_the_prior_far_from_the_data(tmp_path, kernel):
    """An input ~1e154 length scales away overflows r^2 to inf: k is 0, not inf * 0 = NaN.

    The C Matern profiles computed (1 + s + s^2 / 3) exp(-s) at s = inf: the
    predictor and the shared-kernel predictor returned GGRT_E_NUMERIC for a valid
    model and a finite input (the SE kernel gives the prior there).
    """
    from greedygp import SparseGPRegressor
    from greedygp.realtime import SharedRealtimePredictor

    rng = np.random.default_rng(3)
    contents = random_model(rng, 3, 2, 7)
    contents.outputs = [
        OutputPredictor(replace(o.hyperparameters, kernel_name=kernel), o.active_inputs,
                        o.alpha, o.chol_active, o.chol_m, o.y_mean, o.y_scale)
        for o in contents.outputs
    ]
    path = tmp_path / "matern.ggp"
    write_model(path, contents)
    prior_mean = np.array([o.y_mean for o in contents.outputs])
    prior_var = np.array([o.y_scale**2 * np.exp(o.hyperparameters.log_signal_var)
                          for o in contents.outputs])
    noise = np.array([o.y_scale**2 * np.exp(o.hyperparameters.log_noise_var)
                      for o in contents.outputs])
    far = [np.array([v, 0.0, -v]) for v in (1e160, 1e200, 1e300, 1.7e308)]
    for flags in ({}, {"solve_variance": True}, {"compact_variance": True}):
        with RealtimePredictor.load(path, **flags) as rt:
            for x in far:
                mean, latent, noisy = rt.predict(x, variance=True)
                np.testing.assert_array_equal(mean, prior_mean)
                np.testing.assert_allclose(latent, prior_var, rtol=1e-12)
                np.testing.assert_allclose(noisy, prior_var + noise, rtol=1e-12)
    X = rng.normal(size=(120, 3))
    Y = np.column_stack([np.sin(X[:, 0]), np.cos(X[:, 1])]) + 0.05 * rng.normal(size=(120, 2))
    shared = SparseGPRegressor(n_active=15, n_em_iter=0, kernel=kernel, multi_output="shared",
                               random_state=0).fit(X, Y)
    shared.save(tmp_path / "shared.ggp")
    hyp = shared.hyperparameters_
    with SharedRealtimePredictor(tmp_path / "shared.ggp") as rt:
        for x in far:
            mean, latent, noisy = rt.predict(x, variance=True)
            np.testing.assert_allclose(mean, shared._y_mean, rtol=1e-12)
            np.testing.assert_allclose(latent, [h["signal_var"] for h in hyp], rtol=1e-12)
            assert np.all(np.isfinite(noisy))


def test_c_version_comes_from_the_header_macros():
    import re
    from pathlib import Path

    from greedygp.realtime import c_version, header_path

    header = Path(__file__).resolve().parents[1] / "csrc" / "include" / "greedygp_rt.h"
    if not header.is_file():
        header = header_path()
    if header is None:
        pytest.skip("no greedygp_rt.h (neither the source tree nor the installed package)")
    text = header.read_text()
    parts = [re.search(rf"#define GGRT_VERSION_{p} (\d+)", text).group(1)
             for p in ("MAJOR", "MINOR", "PATCH")]
    assert c_version() == ".".join(parts)


def test_compact_variance_flag_errors():
    data = encode_model(random_model(np.random.default_rng(24), 2, 1, 5))
    with pytest.raises(ValueError, match="exclusive"):
        RealtimePredictor.from_bytes(data, solve_variance=True, compact_variance=True)
    with RealtimePredictor.from_bytes(data, compact_variance=True) as rt:
        assert rt.variance_method == ["compact"]
    # a mean-only file: the flag changes nothing
    data = encode_model(random_model(np.random.default_rng(24), 2, 1, 5, variance=False))
    with RealtimePredictor.from_bytes(data, compact_variance=True) as rt:
        assert rt.variance_method == ["none"]


def test_fuzz_found_noisy_variance_overflow_is_an_error():
    """Found by CI's fuzz campaign (seed 2026349): a file whose latent variance is finite
    (1.37e308) but whose noisy variance ``latent + sn2`` overflows to inf. It used to come
    back as inf with GGRT_OK; now both variances are NaN with GGRT_E_NUMERIC."""
    from pathlib import Path

    data = (Path(__file__).parent / "data" / "fuzz_noisy_variance_overflow.ggp").read_bytes()
    with RealtimePredictor.from_bytes(data) as rt:
        x = np.array([(i % 7) - 3.0 for i in range(rt.n_features)])
        with pytest.raises(RealtimeError) as info:
            rt.predict(x, variance=True)
        assert info.value.name == "GGRT_E_NUMERIC"
        res = np.full(3 * rt.n_outputs, -1.0)
        addr = res.ctypes.data
        k = rt.n_outputs
        rc = rt._lib.ggrt_predict(rt._handle, np.ascontiguousarray(x).ctypes.data, addr,
                                  addr + 8 * k, addr + 16 * k, rt._work.ctypes.data,
                                  rt._work_len)
        assert rc == 12
        latent, noisy = res[k : 2 * k], res[2 * k :]
        assert np.array_equal(np.isnan(latent), np.isnan(noisy)) and np.isnan(latent).any()
        assert np.all(np.isfinite(noisy[~np.isnan(noisy)]))


# ----------------------------------------------------------------- worker pool
def _bitwise_equal(a, b) -> bool:
    return all(np.array_equal(np.asarray(u).view(np.uint64), np.asarray(v).view(np.uint64))
               for u, v in zip(a, b, strict=True))


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5, 6, 7])
def test_pooled_predictions_equal_one_thread_bit_for_bit(tmp_path, k):
    """n_threads 1..4 (more threads than outputs too), both hand-offs, m from 1 to 200."""
    rng = np.random.default_rng(100 + k)
    ms = [1, 7, 64, 200, 3, 130, 33][:k]
    contents = random_model(rng, 4, k, ms)
    path = tmp_path / "model.ggp"
    write_model(path, contents)
    X = _inputs(rng, contents, 6)
    with RealtimePredictor.load(path) as one:
        expected = [one.predict(x, variance=True) for x in X]
        expected_mean = [one.predict(x) for x in X]
    for n_threads in (1, 2, 3, 4):
        for spin in (False, True):
            with RealtimePredictor.load(path, n_threads=n_threads, spin=spin) as rt:
                assert (rt.n_threads, rt.spin) == (n_threads, spin)
                for x, want, want_mean in zip(X, expected, expected_mean, strict=True):
                    assert _bitwise_equal(rt.predict(x, variance=True), want)
                    assert _bitwise_equal([rt.predict(x)], [want_mean])


def test_pool_arguments_errors_and_copies(tmp_path):
    rng = np.random.default_rng(7)
    contents = random_model(rng, 3, 3, [5, 9, 2])
    path = tmp_path / "model.ggp"
    write_model(path, contents)
    for bad in (0, 257, 1.5, True):
        with pytest.raises(ValueError, match="n_threads"):
            RealtimePredictor.load(path, n_threads=bad)
    rt = RealtimePredictor.from_bytes(path.read_bytes(), n_threads=3)
    twin = copy.copy(rt)  # its own pool and workspace
    assert twin.n_threads == 3 and twin._pool is not rt._pool
    x = _inputs(rng, contents, 1)[0]
    assert _bitwise_equal(rt.predict(x, variance=True), twin.predict(x, variance=True))
    with pytest.raises(RealtimeError, match="GGRT_E_INPUT"):
        rt.predict(np.array([0.0, np.nan, 1.0]), variance=True)
    rt.close()
    rt.close()
    assert twin.predict(x).shape == (3,)  # closing one leaves the other working
    twin.close()


def test_pooled_predictions_from_threads_sharing_the_model(tmp_path):
    """Two Python threads, each with its own pooled copy of one C model."""
    import threading

    rng = np.random.default_rng(8)
    contents = random_model(rng, 5, 4, 40)
    path = tmp_path / "model.ggp"
    write_model(path, contents)
    X = _inputs(rng, contents, 50)
    with RealtimePredictor.load(path) as one:
        expected = [one.predict(x, variance=True) for x in X]
    base = RealtimePredictor.load(path, n_threads=2)
    bad = []

    def run(rt) -> None:
        for _ in range(3):
            for x, want in zip(X, expected, strict=True):
                if not _bitwise_equal(rt.predict(x, variance=True), want):
                    bad.append(1)

    workers = [threading.Thread(target=run, args=(copy.copy(base),)) for _ in range(2)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    base.close()
    assert not bad


def test_pooled_shared_predictor_equals_one_thread_bit_for_bit(tmp_path):
    from greedygp import SparseGPRegressor
    from greedygp.realtime import SharedRealtimePredictor

    rng = np.random.default_rng(9)
    X = rng.normal(size=(400, 3))
    Y = np.column_stack([np.sin(X @ rng.normal(size=3)) + 0.2 * j for j in range(3)])
    model = SparseGPRegressor(n_active=150, n_em_iter=0, batch_size=32, multi_output="shared",
                              random_state=0).fit(X, Y + 0.05 * rng.normal(size=Y.shape))
    path = tmp_path / "shared.ggp"
    model.save(path)
    Xs = X[:8] + 0.1
    for float32 in (False, True):
        one = SharedRealtimePredictor(path, float32=float32)
        expected = [one.predict(x, variance=True) for x in Xs]
        one.close()
        for n_threads in (2, 3, 4):
            for spin in (False, True):
                rt = SharedRealtimePredictor(path, float32=float32, n_threads=n_threads,
                                             spin=spin)
                assert rt.n_threads == n_threads
                for x, want in zip(Xs, expected, strict=True):
                    assert _bitwise_equal(rt.predict(x, variance=True), want)
                rt.close()
                rt.close()


@pytest.mark.slow
def test_pooled_predictions_at_m_1000_equal_one_thread(tmp_path):
    rng = np.random.default_rng(10)
    contents = random_model(rng, 21, 7, 1000)
    path = tmp_path / "model.ggp"
    write_model(path, contents)
    X = _inputs(rng, contents, 4)
    with RealtimePredictor.load(path) as one, RealtimePredictor.load(path, n_threads=2) as two:
        for x in X:
            assert _bitwise_equal(two.predict(x, variance=True), one.predict(x, variance=True))


def test_shared_model_whose_raw_variance_overflows_is_refused(tmp_path):
    """A version-2 file with y_scale = 1e160 (finite; y_scale^2 = inf): the shared
    predictor returned latent = inf * latent (inf, or NaN where latent is 0) with GGRT_OK.
    Its loader now refuses it as ggrt_load_* does (GGRT_E_INVALID)."""
    from greedygp import SparseGPRegressor
    from greedygp.realtime import SharedRealtimePredictor

    rng = np.random.default_rng(3)
    X = rng.normal(size=(60, 2))
    Y = np.column_stack([np.sin(X[:, 0]), np.cos(X[:, 1])])
    SparseGPRegressor(n_active=8, n_em_iter=0, multi_output="shared",
                      random_state=0).fit(X, Y).save(tmp_path / "shared.ggp")
    good = (tmp_path / "shared.ggp").read_bytes()
    data = bytearray(good)
    struct.pack_into("<d", data, _offsets(read_model(tmp_path / "shared.ggp"), good)["y_scale"],
                     1e160)
    (tmp_path / "huge.ggp").write_bytes(_refresh(data))
    with pytest.raises(RealtimeError, match="overflows") as info:
        SharedRealtimePredictor(tmp_path / "huge.ggp")
    assert info.value.name == "GGRT_E_INVALID"
    with SharedRealtimePredictor(tmp_path / "shared.ggp") as rt:
        assert np.isfinite(np.concatenate(rt.predict(X[0], variance=True))).all()


# ------------------------------------------------------------------ prior mean
def _trends(X):
    """A prior mean of two outputs, f(X) (n, 2), in raw units."""
    return np.column_stack([4.0 * X[:, 0] - 2.0 * X[:, 1] + 10.0, np.sin(X[:, 2])])


def _prior_mean_files(tmp_path, multi_output: str = "independent"):
    from greedygp import SparseGPRegressor

    rng = np.random.default_rng(11)
    X = rng.normal(size=(120, 3))
    Y = _trends(X) + np.column_stack([np.sin(X[:, 1]), np.cos(X[:, 0])])
    Y += 0.05 * rng.normal(size=Y.shape)
    kw = dict(n_active=15, n_em_iter=1, random_state=0, multi_output=multi_output)
    with_prior = SparseGPRegressor(prior_mean=_trends, **kw).fit(X, Y)
    plain = SparseGPRegressor(**kw).fit(X, Y)
    with_prior.save(tmp_path / "prior.ggp")
    plain.save(tmp_path / "plain.ggp")
    return with_prior, tmp_path / "prior.ggp", tmp_path / "plain.ggp", rng.normal(size=(9, 3))


def test_a_prior_mean_model_is_refused_unless_the_caller_says_what_to_do(tmp_path):
    """A file with "prior_mean_required": true: RealtimePredictor returned the residual's
    mean (without f(x)) silently. Now PriorMeanRequiredError at load, naming f and both
    ways out; prior_mean=f adds f(x) (= greedygp.load(path, prior_mean=f).predict), and
    prior_mean='residual' is the C library's residual, on purpose."""
    from greedygp.realtime import PriorMeanRequiredError

    est, path, plain, X = _prior_mean_files(tmp_path)
    for load in (lambda **kw: RealtimePredictor.load(path, **kw),
                 lambda **kw: RealtimePredictor.from_bytes(path.read_bytes(), **kw)):
        with pytest.raises(PriorMeanRequiredError, match="prior_mean=.*_trends") as info:
            load()
        assert "prior_mean='residual'" in str(info.value) and "without f(x)" in str(info.value)
        with pytest.raises(ValueError, match="'residual' or None, got 'resid'"):
            load(prior_mean="resid")
        with pytest.raises(TypeError, match="got int"):
            load(prior_mean=3)
    want, std = est.predict(X, return_std=True)
    scale = np.abs(want).max()
    for n_threads in (1, 2):
        with RealtimePredictor.load(path, prior_mean=_trends, n_threads=n_threads) as rt:
            assert rt.prior_mean_required and rt.prior_mean is _trends
            assert rt.prior_mean_name is not None and rt.prior_mean_name.endswith("_trends")
            np.testing.assert_allclose(rt.predict_batch(X), want, rtol=0, atol=1e-10 * scale)
            mean, latent, _ = rt.predict(X[0], variance=True)
            np.testing.assert_allclose(mean, want[0], rtol=0, atol=1e-10 * scale)
            np.testing.assert_allclose(np.sqrt(latent), std[0], rtol=1e-8)
            np.testing.assert_allclose(rt.predict(X[1]), want[1], rtol=0, atol=1e-10 * scale)
            assert rt.predict_output(1, X[2]) == pytest.approx(want[2, 1], abs=1e-10 * scale)
            twin = copy.copy(rt)
            assert twin.prior_mean is _trends
            np.testing.assert_array_equal(twin.predict(X[3]), rt.predict(X[3]))
            twin.close()
        with RealtimePredictor.load(path, prior_mean="residual", n_threads=n_threads) as rt:
            assert rt.prior_mean == "residual" and rt.prior_mean_required
            np.testing.assert_allclose(rt.predict_batch(X) + _trends(X), want, rtol=0,
                                       atol=1e-10 * scale)
            np.testing.assert_allclose(rt.predict(X[0], variance=True)[1], latent, rtol=1e-12)
    # a model fitted without a prior mean: nothing required, and f is refused
    with RealtimePredictor.load(plain) as rt:
        assert not rt.prior_mean_required and rt.prior_mean is None
        assert rt.prior_mean_name is None
    with pytest.raises(ValueError, match="fitted without a prior mean"):
        RealtimePredictor.load(plain, prior_mean=_trends)
    with RealtimePredictor.load(plain, prior_mean="residual") as rt:
        assert rt.prior_mean == "residual"


def test_a_prior_mean_function_that_returns_a_wrong_shape_is_an_error(tmp_path):
    _, path, _, X = _prior_mean_files(tmp_path)
    with RealtimePredictor.load(path, prior_mean=lambda X: X[:, 0]) as rt:
        with pytest.raises(ValueError, match="shape"):
            rt.predict(X[0])
    with RealtimePredictor.load(path, prior_mean=lambda X: np.full((len(X), 2), np.nan)) as rt:
        with pytest.raises(ValueError, match="NaN"):
            rt.predict_batch(X)


def test_a_shared_prior_mean_model_is_refused_unless_the_caller_says_what_to_do(tmp_path):
    from greedygp.realtime import PriorMeanRequiredError, SharedRealtimePredictor

    est, path, _, X = _prior_mean_files(tmp_path, multi_output="shared")
    with pytest.raises(PriorMeanRequiredError, match="prior_mean='residual'"):
        SharedRealtimePredictor(path)
    want = est.predict(X)
    with SharedRealtimePredictor(path, prior_mean=_trends) as rt:
        assert rt.prior_mean_required
        got = np.array([rt.predict(x) for x in X])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.abs(want).max())
    with SharedRealtimePredictor(path, prior_mean="residual") as rt:
        got = np.array([rt.predict(x) for x in X])
        np.testing.assert_allclose(got + _trends(X), want, rtol=0,
                                   atol=1e-10 * np.abs(want).max())


def test_a_file_replaced_while_loading_is_refused(tmp_path, monkeypatch):
    """The metadata is read from the file the C loader read: a save() of another model
    between the two reads is GGRT_E_IO, not one file's numbers with the other's flag."""
    import greedygp.realtime as realtime

    _, path, plain, _ = _prior_mean_files(tmp_path)
    original = realtime.load_with_metadata

    def replacing(p, load):
        def load_then_replace():
            loaded = load()
            plain.replace(p)  # an atomic save of another model over the path
            return loaded

        return original(p, load_then_replace)

    monkeypatch.setattr(realtime, "load_with_metadata", replacing)
    with pytest.raises(RealtimeError, match="replaced while it was being loaded") as info:
        RealtimePredictor.load(path, prior_mean="residual")
    assert info.value.name == "GGRT_E_IO"


# ------------------------------------------------------- accuracy of the factor
def _long_double_latent(contents: ModelFileContents, X: np.ndarray) -> np.ndarray:
    """The latent variance of docs/model-format.md for a Matern-5/2 or SE file, by explicit
    differences and forward substitution in long double (80-bit on x86), raw units: the
    reference of benchmarks/bench_c_variance_accuracy.py, one implementation for both."""
    from benchmark_scripts import load_benchmark

    reference = load_benchmark("bench_c_variance_accuracy").long_double_reference
    return reference(contents, X)["latent"]


def test_precomputed_factor_is_accurate_on_an_ill_conditioned_fitc_matern_model():
    """tests/data/fitc_matern52_ill_conditioned.ggp: FITCRegressor(kernel="matern52",
    n_active=20, n_steps=200, random_state=1) fitted on 200 rows, d = 2, targets of scale
    1e3; cond(L) = 4.3e4, cond(L_M) = 3.8e4. The loader formed T = R^T L^-1 with an
    explicit L^-1, and the default variance was 4.2e-13 of the prior from the long-double
    reference (the solves: 9e-15). T by back substitution: 3.6e-14; the exact T rounded
    to double, the limit of any precomputed double factor, is 1.9e-14 here. 1e-13 of the
    prior holds the default path to within a few times that limit."""
    from pathlib import Path

    path = Path(__file__).parent / "data" / "fitc_matern52_ill_conditioned.ggp"
    contents = read_model(path)
    out = contents.outputs[0]
    rng = np.random.default_rng(0)
    X = np.vstack([rng.normal(size=(200, 2)) * 1.5,
                   contents.x_mean + contents.x_scale * out.active_inputs])
    ref = _long_double_latent(contents, X)
    vscale = out.y_scale**2 * (out.hyperparameters.signal_var + out.hyperparameters.noise_var)
    for solve_variance in (False, True):
        with RealtimePredictor.load(path, solve_variance=solve_variance) as rt:
            assert rt.variance_method == ["solves" if solve_variance else "factor"]
            latent = rt.predict_batch(X, variance=True)[1][:, 0]
        err = float(np.max(np.abs(latent - ref))) / vscale
        assert err < 1e-13, (solve_variance, err)


def test_the_variance_bound_is_keyed_by_conditioning_on_an_ill_conditioned_fitted_model():
    """tests/data/dtc_se_ill_conditioned.ggp: SparseGPRegressor(n_active=28, n_em_iter=2,
    m_step_iter=10, random_state=17, lengthscale=1.967) on 400 rows of 10 sin(x), x in
    [-3, 3], noise 1e-3 (18 active points usable); sn2 at its lower bound 1e-7 of the
    standardised variance, cond(L) = 1.9e6. A legitimate, nearly noise-free model on
    which the 1e-12-of-the-prior tolerance cannot hold for any double implementation:
    measured (x86-64) against the long-double reference at these 218 inputs, Python's
    variance is 1.0e-10 of the prior off, the C factor path 7.8e-11, the solves 7.9e-11,
    and C and Python 1.5e-10 apart; the bound 2 eps cond(L) is 8.6e-10. The kernel
    vector's rounding, not the factor, is the limit (docs/realtime.md, Accuracy)."""
    from pathlib import Path

    greedygp = pytest.importorskip("greedygp")
    path = Path(__file__).parent / "data" / "dtc_se_ill_conditioned.ggp"
    contents = read_model(path)
    out = contents.outputs[0]
    cond = float(np.linalg.cond(out.chol_active))
    assert cond > 1e6  # the regime in which the bound is eps cond(L), not 1e-12
    rng = np.random.default_rng(0)
    X = np.vstack([contents.x_mean + contents.x_scale * rng.normal(size=(200, 1)) * 1.5,
                   contents.x_mean + contents.x_scale * out.active_inputs])
    reference = _long_double_latent(contents, X)
    _, std = greedygp.load(path).predict(X, return_std=True)
    python = np.asarray(std) ** 2
    bound = float(_var_tolerance(contents)[0])
    assert bound == pytest.approx(2 * EPS * cond * float(_var_scale(contents)[0]))
    np.testing.assert_array_less(np.abs(python - reference), bound)
    for solve_variance in (False, True):
        with RealtimePredictor.load(path, solve_variance=solve_variance) as rt:
            latent = rt.predict_batch(X, variance=True)[1][:, 0]
        np.testing.assert_array_less(np.abs(latent - python), bound)
        np.testing.assert_array_less(np.abs(latent - reference), bound)


# ------------------------------------------------------- binding audit: inputs, threads


def _in_threads(run, count: int) -> None:
    """``run(seed)`` for seeds ``0..count-1``, each in its own thread, all joined."""
    import threading

    threads = [threading.Thread(target=run, args=(s,)) for s in range(count)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()

def test_threads_sharing_one_predictor_get_the_one_thread_variances():
    """The workspace was one per predictor: threads calling the same predictor wrote
    into each other's workspace through the C call (ctypes releases the GIL), and got
    wrong variances silently (7 of 9000 calls) or GGRT_E_NUMERIC (34). Now each calling
    thread has its own workspace."""

    rng = np.random.default_rng(21)
    contents = random_model(rng, 6, 2, 300)
    X = _inputs(rng, contents, 32)
    rt = RealtimePredictor.from_bytes(encode_model(contents))
    want = [rt.predict(x, variance=True) for x in X]
    want_out = [rt.predict_output(1, x, variance=True) for x in X]
    failures: list[str] = []

    def run(seed: int) -> None:
        for it in range(600):
            i = (7 * it + seed) % len(X)
            try:
                got = rt.predict(X[i], variance=True)
                if not _bitwise_equal(got, want[i]):
                    failures.append(f"predict row {i}")
                if it % 5 == 0 and rt.predict_output(1, X[i], variance=True) != want_out[i]:
                    failures.append(f"predict_output row {i}")
                if it % 50 == 0 and not _bitwise_equal(
                        rt.predict_batch(X[i : i + 1], variance=True),
                        tuple(w[None] for w in want[i])):
                    failures.append(f"predict_batch row {i}")
            except RealtimeError as exc:
                failures.append(f"row {i}: {exc}")

    _in_threads(run, 3)
    rt.close()
    assert not failures, failures[:5]


def test_threads_sharing_one_shared_predictor_get_the_one_thread_results(tmp_path):

    from greedygp import SparseGPRegressor
    from greedygp.realtime import SharedRealtimePredictor

    rng = np.random.default_rng(22)
    X = rng.normal(size=(300, 3))
    Y = np.column_stack([np.sin(X @ rng.normal(size=3)) + 0.2 * j for j in range(3)])
    SparseGPRegressor(n_active=150, n_em_iter=0, batch_size=32, multi_output="shared",
                      random_state=0).fit(X, Y).save(tmp_path / "shared.ggp")
    rt = SharedRealtimePredictor(tmp_path / "shared.ggp")
    Xs = X[:16] + 0.05
    want = [rt.predict(x, variance=True) for x in Xs]
    failures: list[int] = []

    def run(seed: int) -> None:
        for it in range(400):
            i = (5 * it + seed) % len(Xs)
            if not _bitwise_equal(rt.predict(Xs[i], variance=True), want[i]):
                failures.append(i)

    _in_threads(run, 3)
    rt.close()
    assert not failures


def test_an_input_of_the_right_size_but_an_ambiguous_shape_is_refused():
    """x of shape (2, 2) for 4 features was flattened in C order without a word: [q, qd]
    stacked as columns instead of rows gave another input and a wrong prediction."""
    rng = np.random.default_rng(23)
    contents = random_model(rng, 4, 2, 20)
    x = _inputs(rng, contents, 1)[0]
    with RealtimePredictor.from_bytes(encode_model(contents)) as rt:
        want = rt.predict(x, variance=True)
        for shaped in (x.reshape(1, 4), x.reshape(4, 1), x.reshape(1, 1, 4)):
            assert _bitwise_equal(rt.predict(shaped, variance=True), want)
            assert rt.predict_output(0, shaped) == want[0][0]
        for bad in (x.reshape(2, 2), x.reshape(2, 2).T):
            with pytest.raises(ValueError, match=r"shape \(4,\), \(1, 4\) or \(4, 1\)"):
                rt.predict(bad)
            with pytest.raises(ValueError, match="guess the order"):
                rt.predict_output(1, bad)
        with pytest.raises(ValueError, match="x has 3 values, the model has 4 features"):
            rt.predict(x[:3])


def test_inputs_of_any_layout_predict_what_a_plain_vector_does():
    """Big-endian, float32, integer, strided, Fortran-ordered and unaligned inputs are
    converted (the C library reads native, aligned, contiguous doubles)."""
    rng = np.random.default_rng(24)
    contents = random_model(rng, 4, 2, 20)
    X = _inputs(rng, contents, 6)
    with RealtimePredictor.from_bytes(encode_model(contents)) as rt:
        want = rt.predict(X[0], variance=True)
        buf = np.zeros(4 * 8 + 1, dtype=np.uint8)
        unaligned = np.frombuffer(buf.data, dtype=np.float64, count=4, offset=1)
        unaligned[:] = X[0]
        assert not unaligned.flags.aligned
        wide = np.zeros((4, 3))
        wide[:, 1] = X[0]
        for x in (X[0].astype(">f8"), unaligned, wide[:, 1], list(X[0])):
            assert _bitwise_equal(rt.predict(x, variance=True), want)
        batch = rt.predict_batch(X, variance=True)
        for Xv in (np.asfortranarray(X), X.astype(">f8"), np.repeat(X, 2, axis=0)[::2]):
            assert _bitwise_equal(rt.predict_batch(Xv, variance=True), batch)
        ints = np.round(X[0]).astype(np.int64)
        assert _bitwise_equal(rt.predict(ints), rt.predict(ints.astype(np.float64)))


# ------------------------------------------------------- masked and boolean inputs
def test_masked_and_boolean_inputs_are_refused(tmp_path):
    """A masked array lost its mask (np.asarray) and the values under it were predicted
    as if measured; a boolean array was read as 0 and 1. Both are a TypeError naming
    the problem, in RealtimePredictor (predict, predict_output, predict_batch) and
    SharedRealtimePredictor; float arrays of the same values still predict."""
    from greedygp import SparseGPRegressor
    from greedygp.realtime import SharedRealtimePredictor

    rng = np.random.default_rng(8)
    X = rng.normal(size=(100, 3))
    Y = np.column_stack([np.sin(X[:, 0]), np.cos(X[:, 1])])
    SparseGPRegressor(n_active=10, n_em_iter=0, random_state=0).fit(X, Y).save(
        tmp_path / "m.ggp")
    SparseGPRegressor(n_active=10, n_em_iter=0, multi_output="shared",
                      random_state=0).fit(X, Y).save(tmp_path / "s.ggp")
    masked = np.ma.masked_array(X[:2], mask=[[False, True, False], [False] * 3])
    flags = X[:2] > 0
    with RealtimePredictor.load(tmp_path / "m.ggp") as rt, \
            SharedRealtimePredictor(tmp_path / "s.ggp") as shared:
        calls = [rt.predict, lambda x: rt.predict_output(1, x), shared.predict]
        for call in calls:
            with pytest.raises(TypeError, match="x is a masked array.*filled"):
                call(masked[0])
            with pytest.raises(TypeError, match="x holds booleans.*astype"):
                call(flags[0])
            call(flags[0].astype(float))
            call(masked[1].filled(0.0))
        with pytest.raises(TypeError, match="X is a masked array"):
            rt.predict_batch(masked)
        with pytest.raises(TypeError, match="X holds booleans"):
            rt.predict_batch(flags)
        # a masked array without a masked value is refused too: it is not what predicts
        with pytest.raises(TypeError, match="masked array"):
            rt.predict(np.ma.masked_array(X[0]))
