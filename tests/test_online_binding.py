"""The Python binding of the C online update (greedygp.realtime_online) against
SparseGPRegressor.partial_fit, which is tested against a dense reference in
tests/test_online.py."""

from __future__ import annotations

import copy
import ctypes
import pickle
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import greedygp
from greedygp import SparseGPRegressor
from greedygp.realtime import RealtimeError, RealtimeUnavailableError

try:
    from greedygp.realtime_online import RealtimeOnlineModel, _online_library

    _online_library()
except (ImportError, RealtimeUnavailableError) as error:  # pragma: no cover - build dependent
    pytest.skip(f"the C online update is not built: {error}", allow_module_level=True)

RTOL = 1e-10


def _fitted(
    k: int = 2, seed: int = 0, kernel: str = "se"
) -> tuple[SparseGPRegressor, np.random.Generator]:
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(150, 3))
    Y = np.column_stack([np.sin(X @ rng.normal(size=3)) + 0.3 * j for j in range(k)])
    Y += 0.05 * rng.normal(size=Y.shape)
    model = SparseGPRegressor(n_active=20, n_em_iter=1, kernel=kernel, random_state=0)
    return model.fit(X, Y), rng


def _stream(rng: np.random.Generator, n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    X = rng.normal(size=(n, 3)) + 0.5
    return X, np.column_stack([np.sin(X[:, 0]), np.cos(X[:, 1])])


def _close(a: np.ndarray, b: np.ndarray, rtol: float = RTOL) -> None:
    scale = max(float(np.max(np.abs(b))), 1e-300)
    assert float(np.max(np.abs(np.asarray(a) - b))) / scale < rtol


@pytest.mark.parametrize("readers", [1, 0])
def test_equals_partial_fit_row_by_row(tmp_path, readers):
    model, rng = _fitted()
    X1, Y1 = _stream(rng)
    online = RealtimeOnlineModel.from_model(model, readers=readers)
    python = copy.deepcopy(model)
    X_test = rng.normal(size=(15, 3))
    for i in range(len(X1)):
        python.partial_fit(X1[i : i + 1], Y1[i : i + 1])
        if i % 2:
            mean, latent = online.step(X1[i], Y1[i], X_test[i % 15], variance=True)
            mean_p, std_p = python.predict(X_test[i % 15 : i % 15 + 1], return_std=True)
            _close(mean, mean_p[0])
            _close(np.sqrt(latent), std_p[0], 1e-8)
        else:
            online.update(X1[i], Y1[i])
    mean_p, std_p = python.predict(X_test, return_std=True)
    for x, m, s in zip(X_test, mean_p, std_p, strict=True):
        mean, latent = online.predict(x, variance=True)
        _close(mean, m)
        _close(np.sqrt(latent), s, 1e-8)
    # the saved file, read back by Python, holds partial_fit's alpha and L_M
    online.save(tmp_path / "updated.ggp")
    from_c = greedygp.load(tmp_path / "updated.ggp")
    for a, b in zip(from_c.predictors_, python.predictors_, strict=True):
        _close(a.alpha, b.alpha)
        _close(a.chol_m, b.chol_m)
    assert (tmp_path / "updated.ggp").read_bytes() == online.to_bytes()


@pytest.mark.parametrize("kernel", ["matern52", "matern32"])
def test_matern_kernels_equal_partial_fit(kernel):
    model, rng = _fitted(kernel=kernel)
    X1, Y1 = _stream(rng, 20)
    online = RealtimeOnlineModel.from_model(model, readers=0)
    python = copy.deepcopy(model)
    python.partial_fit(X1, Y1)
    online.update(X1, Y1)
    X_test = rng.normal(size=(10, 3))
    _close(online.predict_rows(X_test), python.predict(X_test))
    # and the model before any row equals Python's (the kernel alone)
    _close(RealtimeOnlineModel.from_model(model).predict_rows(X_test), model.predict(X_test))


@pytest.mark.parametrize("kernel", ["matern52", "matern32"])
def test_matern_kernels_predict_the_prior_far_from_the_data(kernel):
    """An input whose r^2 overflows to inf: k = 0, not (1 + s + ...) * 0 = NaN.

    The C online Matern profiles returned a NaN mean with latent variance 0 (the NaN
    clipped at 0: "certain") for a finite input ~1e154 length scales from the data.
    """
    model, rng = _fitted(kernel=kernel)
    online = RealtimeOnlineModel.from_model(model, readers=0)
    online.update(*_stream(rng, 5))
    hyp = model.hyperparameters_
    for v in (1e160, 1e200, 1.7e308):
        mean, latent = online.predict(np.array([v, 0.0, -v]), variance=True)
        np.testing.assert_allclose(mean, model._y_mean, rtol=1e-12)
        np.testing.assert_allclose(latent, [h["signal_var"] for h in hyp], rtol=1e-12)


def test_block_update_equals_rows(tmp_path):
    model, rng = _fitted()
    X1, Y1 = _stream(rng, 25)
    model.save(tmp_path / "m.ggp")
    block, rows = (RealtimeOnlineModel.load(tmp_path / "m.ggp") for _ in range(2))
    block.update(X1, Y1)
    for x, y in zip(X1, Y1, strict=True):
        rows.update(x, y)
    assert block.to_bytes() == rows.to_bytes()


def test_forgetting_after_refresh_equals_partial_fit():
    model, rng = _fitted()
    X1, Y1 = _stream(rng, 30)
    python = copy.deepcopy(model).set_params(forgetting=0.9)
    online = RealtimeOnlineModel.from_model(python)
    assert online.forgetting == 0.9
    before = online.predict(X1[0])
    for i in range(len(X1)):
        python.partial_fit(X1[i : i + 1], Y1[i : i + 1])
        online.update(X1[i], Y1[i])
    np.testing.assert_array_equal(online.predict(X1[0]), before)  # not refreshed yet
    online.refresh()
    X_test = rng.normal(size=(10, 3))
    _close(online.predict_rows(X_test), python.predict(X_test))


def test_bad_rows_leave_the_model_unchanged():
    model, rng = _fitted()
    online = RealtimeOnlineModel.from_model(model)
    X1, Y1 = _stream(rng, 6)
    state = online.to_bytes()
    X_bad = X1.copy()
    X_bad[3, 1] = np.nan
    with pytest.raises(RealtimeError, match="row 3: a non-finite") as info:
        online.update(X_bad, Y1)
    assert info.value.name == "GGRT_E_INPUT"
    Y_bad = Y1.copy()
    Y_bad[5, 0] = np.inf
    with pytest.raises(RealtimeError, match="non-finite"):
        online.update(X1, Y_bad)
    with pytest.raises(RealtimeError, match="non-finite"):
        online.step(X1[0], [np.nan, 0.0], X1[1])
    with pytest.raises(ValueError, match="shape"):
        online.update(X1[:, :2], Y1)
    with pytest.raises(ValueError, match="value"):
        online.update(X1, Y1[:, :1])
    with pytest.raises(ValueError, match="x_predict has 2 values"):
        online.step(X1[0], Y1[0], X1[1, :2])
    assert online.to_bytes() == state


def test_rejects_bad_files_and_arguments(tmp_path):
    model, _ = _fitted()
    model.save(tmp_path / "mean_only.ggp", include_variance=False)
    with pytest.raises(RealtimeError, match="Cholesky factors") as info:
        RealtimeOnlineModel.load(tmp_path / "mean_only.ggp")
    assert info.value.name == "GGRT_E_NO_VARIANCE"
    with pytest.raises(RealtimeError, match="missing.ggp: cannot open the model file"):
        RealtimeOnlineModel.load(tmp_path / "missing.ggp")
    with pytest.raises(ValueError, match="forgetting"):
        RealtimeOnlineModel.from_model(model, forgetting=1.5)
    with pytest.raises(ValueError, match="readers"):
        RealtimeOnlineModel.from_model(model, readers=-1)
    data = bytearray((tmp_path / "mean_only.ggp").read_bytes())
    data[70] ^= 0xFF
    with pytest.raises(RealtimeError, match="checksum mismatch"):  # the shared reader
        RealtimeOnlineModel.from_bytes(bytes(data))


class _BusyOnRow:
    """The C library, except that ``ggrt_online_update`` answers GGRT_E_BUSY at row ``n``."""

    def __init__(self, lib, n: int):
        self._lib, self._n, self._calls = lib, n, 0

    def __getattr__(self, name):
        return getattr(self._lib, name)

    def ggrt_online_update(self, *args):
        self._calls += 1
        return 20 if self._calls == self._n + 1 else self._lib.ggrt_online_update(*args)


def test_busy_says_what_was_applied():
    # the message said "the model is unchanged" when rows before it had been applied
    model, rng = _fitted()
    X1, Y1 = _stream(rng, 5)
    online = RealtimeOnlineModel.from_model(model)
    online._lib = _BusyOnRow(online._lib, 3)
    with pytest.raises(RealtimeError, match="rows 0 to 2 of the block were applied") as info:
        online.update(X1, Y1)
    assert info.value.name == "GGRT_E_BUSY"
    assert "unchanged" not in str(info.value)
    assert "no output took this row or a later one" in str(info.value)


@pytest.fixture(scope="module")
def hooks_library(tmp_path_factory):
    """The C library built with its test hook (``-DGGRT_TEST_HOOKS``):
    ``ggrt_online_test_hold(model, j, +1)`` pins every copy of output ``j``, as that
    many readers would that each still read a different published copy, so that an
    update of output ``j`` meets ``GGRT_E_BUSY`` on purpose (``-1`` lets go)."""
    compiler = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    csrc = Path(__file__).resolve().parents[1] / "csrc"
    if compiler is None or sys.platform == "win32":
        pytest.skip("no C compiler (or Windows): the busy-update tests need a hook build")
    if not (csrc / "src" / "greedygp_rt_online.c").is_file():
        pytest.skip("csrc/ not present (installed package without sources)")
    out = tmp_path_factory.mktemp("hooks") / "libgreedygp_rt_hooks.so"
    sources = [str(csrc / "src" / name) for name in
               ("greedygp_rt.c", "greedygp_rt_online.c", "greedygp_rt_shared.c", "ggrt_pool.c")]
    cmd = [compiler, "-std=c11", "-O1", "-shared", "-fPIC", "-pthread", "-fvisibility=hidden",
           "-fopenmp-simd", "-DGGRT_HAVE_OMP_SIMD=1", "-DGGRT_BUILD_SHARED=1",
           "-DGGRT_TEST_HOOKS=1", f"-I{csrc / 'include'}", *sources, "-lm", "-o", str(out)]
    built = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr
    return out


@pytest.fixture
def hold(hooks_library, monkeypatch):
    """The binding on the hook build (restored after the test); ``hold(model, j, +-1)``."""
    import greedygp.realtime as realtime

    monkeypatch.setenv("GREEDYGP_RT_LIBRARY", str(hooks_library))
    monkeypatch.setattr(realtime, "_lib", None)
    monkeypatch.setattr(realtime, "_lib_error", None)
    lib = _online_library()
    lib.ggrt_online_test_hold.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    lib.ggrt_online_test_hold.restype = ctypes.c_int

    def call(online: RealtimeOnlineModel, j: int, delta: int) -> None:
        assert lib.ggrt_online_test_hold(online._handle, j, delta) == 0

    return call


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.uint64)


@pytest.mark.parametrize("n_threads", [1, 2])
@pytest.mark.parametrize("busy", [0, 1])
def test_a_busy_row_changes_no_output(hold, n_threads, busy):
    """Every spare copy of one output held by readers (more readers than declared):
    update and step raise GGRT_E_BUSY and the model is exactly as before, bit for bit;
    the retry then equals the row applied once. The one-thread C update used to stop
    at the busy output after the outputs before it had taken the row, and the pooled
    one updated all the others: a retry gave them the row twice."""
    model, rng = _fitted()
    X1, Y1 = _stream(rng, 4)
    online = RealtimeOnlineModel.from_model(model, n_threads=n_threads)
    online.update(X1[0], Y1[0])
    twin = copy.copy(online)
    state, means = online.to_bytes(), online.predict_rows(X1)
    hold(online, busy, 1)
    try:
        with pytest.raises(RealtimeError, match="no output took the row, the model is "
                           "unchanged") as info:
            online.update(X1[1:3], Y1[1:3])
        assert info.value.name == "GGRT_E_BUSY"
        with pytest.raises(RealtimeError, match="no output took the row") as info:
            online.step(X1[1], Y1[1], X1[2], variance=True)
        assert info.value.name == "GGRT_E_BUSY"
    finally:
        hold(online, busy, -1)
    assert online.to_bytes() == state
    assert np.array_equal(_bits(online.predict_rows(X1)), _bits(means))
    online.update(X1[1:3], Y1[1:3])
    twin.update(X1[1:3], Y1[1:3])
    assert online.to_bytes() == twin.to_bytes()
    online.close()
    twin.close()


class _HoldOnRow:
    """The hook build, with output ``j`` held by readers during the C update of row ``n``."""

    def __init__(self, lib, hold, online, n: int, j: int):
        self._lib, self._hold, self._online, self._n, self._j = lib, hold, online, n, j
        self._calls = 0

    def __getattr__(self, name):
        return getattr(self._lib, name)

    def _held(self, name, *args):
        self._calls += 1
        if self._calls != self._n + 1:
            return getattr(self._lib, name)(*args)
        self._hold(self._online, self._j, 1)
        try:
            return getattr(self._lib, name)(*args)
        finally:
            self._hold(self._online, self._j, -1)

    def ggrt_online_update(self, *args):
        return self._held("ggrt_online_update", *args)

    def ggrt_online_update_pool(self, *args):
        return self._held("ggrt_online_update_pool", *args)


@pytest.mark.parametrize("n_threads", [1, 2])
def test_a_block_stops_at_the_busy_row_with_that_row_untaken(hold, n_threads):
    """A block whose row 2 finds output 1 busy: rows 0 and 1 are applied, row 2 by no
    output, so the model equals one given rows 0 and 1 alone, bit for bit, and
    update(X[2:], Y[2:]) resumes to the state of the whole block."""
    model, rng = _fitted()
    X1, Y1 = _stream(rng, 5)
    online = RealtimeOnlineModel.from_model(model, n_threads=n_threads)
    twin = copy.copy(online)
    lib = online._lib
    online._lib = _HoldOnRow(lib, hold, online, 2, 1)
    with pytest.raises(RealtimeError, match="no output took this row or a later one; rows "
                       "0 to 1 of the block were applied") as info:
        online.update(X1, Y1)
    assert info.value.name == "GGRT_E_BUSY"
    online._lib = lib
    twin.update(X1[:2], Y1[:2])
    assert online.to_bytes() == twin.to_bytes()
    online.update(X1[2:], Y1[2:])
    twin.update(X1[2:], Y1[2:])
    assert online.to_bytes() == twin.to_bytes()
    assert np.array_equal(_bits(online.predict_rows(X1)), _bits(twin.predict_rows(X1)))
    online.close()
    twin.close()


@pytest.mark.parametrize("estimator", ["FITCRegressor", "ExactGPRegressor"])
def test_refuses_models_whose_factors_are_not_a_dtc_state(tmp_path, estimator):
    # FITC's L_M carries its row weights and the exact GP's L is chol(K + sn2 I) / sqrt 2:
    # the DTC update loaded and updated both without a word, to a wrong posterior
    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, 3))
    y = np.sin(X[:, 0])
    if estimator == "FITCRegressor":
        model = greedygp.FITCRegressor(n_active=8, n_steps=3, random_state=0).fit(X, y)
    else:
        model = greedygp.ExactGPRegressor(max_iter=2, n_starts=1, random_state=0).fit(X, y)
    model.save(tmp_path / "other.ggp")
    message = f"a {estimator} model cannot be updated online"
    with pytest.raises(ValueError, match=message):
        RealtimeOnlineModel.from_model(model)
    with pytest.raises(ValueError, match=message):
        RealtimeOnlineModel.from_bytes((tmp_path / "other.ggp").read_bytes())
    with pytest.raises(ValueError, match=f"other.ggp: {message}"):
        RealtimeOnlineModel.load(tmp_path / "other.ggp")
    # a SparseGPRegressor file, and one the C online update saved, still load
    sparse, _ = _fitted()
    sparse.save(tmp_path / "dtc.ggp")
    with RealtimeOnlineModel.load(tmp_path / "dtc.ggp") as online:
        data = online.to_bytes()
    RealtimeOnlineModel.from_bytes(data).close()


def test_copy_is_independent_and_pickle_refuses():
    model, rng = _fitted()
    X1, Y1 = _stream(rng, 5)
    online = RealtimeOnlineModel.from_model(model)
    twin = copy.copy(online)
    online.update(X1, Y1)
    assert twin.to_bytes() != online.to_bytes()
    _close(twin.predict(X1[0]), model.predict(X1[:1])[0])  # the model before the update
    # a copy holds the C state itself (test_a_copy_is_exact)
    np.testing.assert_array_equal(copy.deepcopy(online).predict_rows(X1),
                                  online.predict_rows(X1))
    with pytest.raises(TypeError, match="to_bytes"):
        pickle.dumps(online)
    online.close()
    online.close()
    with pytest.raises(ValueError, match="closed"):
        online.predict(X1[0])
    with pytest.raises(ValueError, match="closed"):
        online.update(X1[0], Y1[0])


@pytest.mark.parametrize("forgetting", [1.0, 0.9])
@pytest.mark.parametrize("readers", [1, 0])
def test_a_copy_is_exact(readers, forgetting):
    """copy.copy / copy.deepcopy went through to_bytes / from_bytes, which solves
    L_M = L^-1 R and alpha = R^-T b and then forms R = L L_M and b = R^T alpha again:
    the copy's state was rounded (1e-13 at once, 3e-9 relative after 6 updates on one
    model). The copy now holds the C state itself (ggrt_online_clone): the same updates
    give the same predictions, to the bit, and with forgetting the S and r since the
    last refresh are copied too."""
    model, rng = _fitted()
    X1, Y1 = _stream(rng, 30)
    X_test = rng.normal(size=(6, 3))
    online = RealtimeOnlineModel.from_model(model, forgetting=forgetting, readers=readers)
    for i in range(12):
        online.update(X1[i], Y1[i])
        if forgetting < 1.0 and i % 5 == 4:
            online.refresh()
    twins = [copy.copy(online), copy.deepcopy(online)]  # rows 10, 11 not yet refreshed
    for twin in twins:
        assert (twin.forgetting, twin.readers) == (forgetting, readers)
        assert twin.to_bytes() == online.to_bytes()
    for i in range(12, 30):
        if i % 3:
            want = online.step(X1[i], Y1[i], X_test[i % 6], variance=True)
            for twin in twins:
                got = twin.step(X1[i], Y1[i], X_test[i % 6], variance=True)
                for a, b in zip(got, want, strict=True):
                    assert np.array_equal(a.view(np.uint64), b.view(np.uint64)), i
        else:
            for m in [online, *twins]:
                m.update(X1[i], Y1[i])
        if forgetting < 1.0 and i % 5 == 4:
            for m in [online, *twins]:
                m.refresh()
    for x in X_test:
        want = online.predict(x, variance=True)
        for twin in twins:
            got = twin.predict(x, variance=True)
            for a, b in zip(got, want, strict=True):
                assert np.array_equal(a.view(np.uint64), b.view(np.uint64))
    for twin in twins:
        assert twin.to_bytes() == online.to_bytes()
        twin.close()
    online.close()


def test_saved_model_is_read_by_the_c_predictor(tmp_path):
    from greedygp.realtime import RealtimePredictor

    model, rng = _fitted()
    X1, Y1 = _stream(rng, 10)
    with RealtimeOnlineModel.from_model(model) as online:
        online.update(X1, Y1)
        online.save(Path(tmp_path) / "m.ggp")
        expected = online.predict_rows(X1)
    rt = RealtimePredictor.load(tmp_path / "m.ggp")
    _close(np.array([rt.predict(x) for x in X1]), expected)


def test_a_reader_thread_sees_only_published_states():
    model, rng = _fitted()
    X1, Y1 = _stream(rng, 60)
    x0 = X1[0]
    sequential = RealtimeOnlineModel.from_model(model)
    published = [sequential.predict(x0)]
    for x, y in zip(X1, Y1, strict=True):
        sequential.update(x, y)
        published.append(sequential.predict(x0))
    online = RealtimeOnlineModel.from_model(model, readers=1)
    seen: list[np.ndarray] = []
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            seen.append(online.predict(x0))

    thread = threading.Thread(target=read)
    thread.start()
    for x, y in zip(X1, Y1, strict=True):
        online.update(x, y)
    done.set()
    thread.join()
    # per output, in order, as csrc/tests/test_online_driver.c checks: each output is
    # published on its own, so one predict may join outputs of different rows (the
    # whole-vector check failed about once in 50 runs on a loaded machine)
    table = np.array(published)
    last = np.zeros(table.shape[1], dtype=int)
    for mean in seen:
        for j, value in enumerate(mean):
            states = np.flatnonzero(table[last[j] :, j] == value)
            assert states.size, f"output {j}: a prediction from no published state, or an older one"
            last[j] += states[0]


@pytest.mark.parametrize("readers", [1, 0])
@pytest.mark.parametrize("forgetting", [1.0, 0.9])
def test_pooled_model_equals_one_thread_bit_for_bit(readers, forgetting):
    """n_threads = 2..4 (spinning and blocking) against n_threads = 1: every step's
    mean and latent variance, and the saved bytes, bit for bit; close stops the pool."""
    model, rng = _fitted(k=2)
    X1, Y1 = _stream(rng, 30)
    # the same file for all (each save records its time)
    data = RealtimeOnlineModel.from_model(model).to_bytes()
    one = RealtimeOnlineModel.from_bytes(data, forgetting=forgetting, readers=readers)
    pooled = [
        RealtimeOnlineModel.from_bytes(data, forgetting=forgetting, readers=readers,
                                       n_threads=n, spin=spin)
        for n, spin in ((2, False), (3, True), (4, False))
    ]
    for i in range(len(X1)):
        if i % 3 == 0:
            one.update(X1[i], Y1[i])
            for p in pooled:
                p.update(X1[i], Y1[i])
        else:
            want = one.step(X1[i], Y1[i], X1[(i + 1) % len(X1)], variance=True)
            for p in pooled:
                got = p.step(X1[i], Y1[i], X1[(i + 1) % len(X1)], variance=True)
                for a, b in zip(got, want, strict=True):
                    assert np.array_equal(a.view(np.uint64), b.view(np.uint64))
        if forgetting < 1.0 and i % 7 == 6:
            one.refresh()
            for p in pooled:
                p.refresh()
    saved = one.to_bytes()
    for p in pooled:
        assert p.to_bytes() == saved
        twin = copy.copy(p)  # same pool settings, its own pool
        assert (twin.n_threads, twin.spin) == (p.n_threads, p.spin)
        twin.close()
        p.close()
        p.close()
    one.close()
    with pytest.raises(ValueError, match="n_threads"):
        RealtimeOnlineModel.from_model(model, n_threads=0)


# ------------------------------------------------ non-finite and negative variances
def _factor_file(chol_active: float, k: int = 1, chol_m: float = 1e4,
                 y_scale: float = 1.0) -> bytes:
    """m = 1, d = 1, sf2 = 2, sn2 = 1e-2 per output: at x = 0, latent = sf2 - sf2^2 / L^2
    + sn2 sf2^2 / (L chol_m)^2 (``chol_m = 1e4`` makes the last term ~1e-10). Output 0
    has ``L = chol_active``, the others ``L = 2`` (latent ~ sf2 / 2)."""
    from greedygp.kernels import Hyperparameters
    from greedygp.model_file import ModelFileContents, OutputPredictor, encode_model

    hyp = Hyperparameters(np.zeros(1), float(np.log(2.0)), float(np.log(1e-2)))
    outputs = [
        OutputPredictor(hyp, np.zeros((1, 1)), np.ones(1),
                        np.array([[chol_active if j == 0 else 2.0]]), np.array([[chol_m]]),
                        y_mean=0.0, y_scale=y_scale)
        for j in range(k)
    ]
    return encode_model(ModelFileContents(np.zeros(1), np.ones(1), outputs, {"test": True}))


@pytest.mark.parametrize("n_threads", [1, 2])
def test_a_nan_variance_is_reported_never_clamped_to_zero(n_threads):
    """A valid file (finite, positive factors) whose ||L^-1 k||^2 and ||R^-1 k||^2 both
    overflow: latent = sf2 - inf + sn2 inf = NaN. ggrt_online_predict / step clamped it
    with ``var > 0 ? var : 0`` to 0 ("certain") with GGRT_OK; now GGRT_E_NUMERIC with NaN
    in place of that output's variance, as ggrt_predict does for the same file."""
    data = _factor_file(1e-200, k=2, chol_m=1.0)
    x = np.zeros(1)
    online = RealtimeOnlineModel.from_bytes(data, n_threads=n_threads)
    assert np.isfinite(online.predict(x)).all()  # the mean does not involve L alone
    with pytest.raises(RealtimeError, match="NaN, never 0") as info:
        online.predict(x, variance=True)
    assert info.value.name == "GGRT_E_NUMERIC"
    # the raw C call writes NaN for output 0 and a valid variance for output 1
    mean, latent = np.empty(2), np.full(2, -1.0)
    work = np.empty(online._work_len)
    rc = online._lib.ggrt_online_predict(online._handle, x.ctypes.data, mean.ctypes.data,
                                         latent.ctypes.data, work.ctypes.data, work.size)
    assert rc == 12 and np.isnan(latent[0]) and 0.9 < latent[1] < 1.1
    assert np.isfinite(mean).all()
    # step: every output takes the row (the state changes), then the prediction is
    # reported broken; the C predictor agrees on the same file
    before = online.to_bytes()
    with pytest.raises(RealtimeError, match="every output took the row") as info:
        online.step(x + 1.0, [0.5, 0.5], x, variance=True)
    assert info.value.name == "GGRT_E_NUMERIC"
    after = online.to_bytes()
    assert after != before
    twin = RealtimeOnlineModel.from_bytes(before)
    twin.update(x + 1.0, [0.5, 0.5])
    assert twin.to_bytes() == after  # the same row, applied by update
    online.step(x + 1.0, [0.5, 0.5], x)  # the mean alone is fine
    online.close()
    from greedygp.realtime import RealtimePredictor

    with RealtimePredictor.from_bytes(data) as rt, pytest.raises(RealtimeError) as info:
        rt.predict(x, variance=True)
    assert info.value.name == "GGRT_E_NUMERIC"


@pytest.mark.parametrize("readers", [1, 0])
def test_round_off_below_zero_is_zero_but_a_real_negative_is_an_error(readers):
    """The rule of ggrt_predict: a latent variance in [-1e-6 sf2, 0) is round-off and 0,
    anything lower is GGRT_E_NUMERIC (it was clamped to 0 too)."""
    sf2 = 2.0
    for eps, ok in ((1e-9, True), (5e-7, True), (1e-4, False), (0.5, False)):
        online = RealtimeOnlineModel.from_bytes(_factor_file(np.sqrt(sf2 * (1 - eps))),
                                                readers=readers)
        if ok:
            assert online.predict(np.zeros(1), variance=True)[1][0] == 0.0, eps
        else:
            with pytest.raises(RealtimeError) as info:
                online.predict(np.zeros(1), variance=True)
            assert info.value.name == "GGRT_E_NUMERIC", eps
            assert online.predict(np.zeros(1))[0] == pytest.approx(sf2)
    # a positive variance is untouched: L^2 = 2 sf2 gives sf2 / 2
    online = RealtimeOnlineModel.from_bytes(_factor_file(2.0))
    assert online.predict(np.zeros(1), variance=True)[1][0] == pytest.approx(1.0, rel=1e-7)


def test_a_target_whose_standardised_value_overflows_is_refused():
    """y = 1e300 is finite, but (y - y_mean) / y_scale with y_scale = 1e-10 is inf: it went
    into b and made every later mean inf or NaN. Now GGRT_E_INPUT, nothing changed."""
    online = RealtimeOnlineModel.from_bytes(_factor_file(2.0, y_scale=1e-10))
    state = online.to_bytes()
    with pytest.raises(RealtimeError, match="overflows; the model is unchanged") as info:
        online.update(np.ones(1), [1e300])
    assert info.value.name == "GGRT_E_INPUT"
    with pytest.raises(RealtimeError, match="standardised"):
        online.step(np.ones(1), [1e300], np.zeros(1))
    with pytest.raises(RealtimeError, match="row 1: .* this row was not applied; rows 0 to 0"):
        online.update(np.ones((2, 1)), [[1e-10], [1e300]])
    online.update(np.ones(1), [1e-10])
    assert np.isfinite(online.predict(np.zeros(1))).all()
    assert online.to_bytes() != state


# ------------------------------------------------------------------ prior mean
def _trends(X):
    return np.column_stack([3.0 * X[:, 0] + 5.0, np.cos(X[:, 2])])


def test_a_prior_mean_model_needs_prior_mean_and_then_takes_raw_targets(tmp_path):
    """A model fitted with prior_mean=f was updated with whatever targets the caller
    passed (raw ones corrupted it silently) and predicted the residual. Now the loaders
    refuse it without prior_mean=; with f, update/step take raw targets and the means
    include f, as partial_fit and predict of the estimator; 'residual' is the old
    arithmetic, on purpose."""
    from greedygp.realtime import PriorMeanRequiredError

    rng = np.random.default_rng(4)
    X = rng.normal(size=(150, 3))
    Y = _trends(X) + np.column_stack([np.sin(X[:, 1]), np.sin(X[:, 0])])
    model = SparseGPRegressor(n_active=20, n_em_iter=1, random_state=0,
                              prior_mean=_trends).fit(X, Y)
    model.save(tmp_path / "prior.ggp")
    with pytest.raises(PriorMeanRequiredError, match="update and step then subtract"):
        RealtimeOnlineModel.from_model(model)
    with pytest.raises(PriorMeanRequiredError, match="prior.ggp: this model"):
        RealtimeOnlineModel.load(tmp_path / "prior.ggp")
    with pytest.raises(PriorMeanRequiredError):
        RealtimeOnlineModel.from_bytes((tmp_path / "prior.ggp").read_bytes())
    assert RealtimeOnlineModel.from_model(model, prior_mean=model.prior_mean).prior_mean_required
    # the same file for both (from_model's save records another time; to_bytes rounds)
    online = RealtimeOnlineModel.from_bytes((tmp_path / "prior.ggp").read_bytes(),
                                            prior_mean=model.prior_mean)
    residual = RealtimeOnlineModel.load(tmp_path / "prior.ggp", prior_mean="residual")
    assert online.prior_mean_required and residual.prior_mean == "residual"
    python = copy.deepcopy(model)
    X1, Y1 = _stream(rng, 12)
    Y1 = Y1 + _trends(X1)
    X_test = rng.normal(size=(5, 3))
    online.update(X1[:6], Y1[:6])
    residual.update(X1[:6], Y1[:6] - _trends(X1[:6]))
    python.partial_fit(X1[:6], Y1[:6])
    for i in range(6, 12):
        mean, latent = online.step(X1[i], Y1[i], X_test[i % 5], variance=True)
        r_mean, r_latent = residual.step(X1[i], Y1[i] - _trends(X1[i : i + 1])[0],
                                         X_test[i % 5], variance=True)
        python.partial_fit(X1[i : i + 1], Y1[i : i + 1])
        want, std = python.predict(X_test[i % 5 : i % 5 + 1], return_std=True)
        # C against partial_fit: 1e-8 here (this model's own agreement, also without a
        # prior mean: 1.7e-9); f against "residual": the same arithmetic, to the bit
        _close(mean, want[0], 1e-8)
        np.testing.assert_array_equal(mean, r_mean + _trends(X_test[i % 5 : i % 5 + 1])[0])
        _close(np.sqrt(latent), std[0], 1e-8)
        np.testing.assert_array_equal(latent, r_latent)
    _close(online.predict_rows(X_test), python.predict(X_test), 1e-8)
    assert online.to_bytes() == residual.to_bytes()  # the same residual state
    twin = copy.copy(online)
    assert twin.prior_mean is _trends
    _close(twin.predict(X_test[0]), python.predict(X_test[:1])[0], 1e-8)
    # the file keeps the flag: what the online model saves needs prior_mean again
    online.save(tmp_path / "adapted.ggp")
    with pytest.raises(PriorMeanRequiredError):
        RealtimeOnlineModel.load(tmp_path / "adapted.ggp")
    with pytest.raises(ValueError, match="fitted without a prior mean"):
        RealtimeOnlineModel.from_model(_fitted()[0], prior_mean=_trends)


def test_ambiguous_shapes_and_non_integer_readers_are_refused():
    """x of the right size but shape (1, 4) / (4, 1) is a vector; (2, 2) would be
    flattened in a guessed order (refused, as RealtimePredictor does). readers=2.5 was
    truncated to 2, and 0.5 to 0 (the exclusive mode)."""
    rng = np.random.default_rng(5)
    X = rng.normal(size=(100, 4))
    model = SparseGPRegressor(n_active=10, n_em_iter=0, random_state=0).fit(
        X, np.sin(X[:, 0]) + X[:, 3])
    online = RealtimeOnlineModel.from_model(model)
    x = rng.normal(size=4)
    want = online.predict(x)
    np.testing.assert_array_equal(online.predict(x.reshape(1, 4)), want)
    np.testing.assert_array_equal(online.predict(x.reshape(4, 1)), want)
    state = online.to_bytes()
    for call in (lambda: online.predict(x.reshape(2, 2)),
                 lambda: online.step(x.reshape(2, 2), [0.5], x),
                 lambda: online.step(x, [0.5], x.reshape(2, 2).T)):
        with pytest.raises(ValueError, match="guess the order"):
            call()
    assert online.to_bytes() == state
    for readers in (2.5, 0.5, "2", True):
        with pytest.raises(ValueError, match="readers"):
            RealtimeOnlineModel.from_model(model, readers=readers)
    assert RealtimeOnlineModel.from_model(model, readers=np.int64(2)).readers == 2
    assert RealtimeOnlineModel.from_model(model, readers=2.0).readers == 2


def test_masked_and_boolean_rows_are_refused():
    """A masked array lost its mask and the values under it were learned and predicted
    as if measured; booleans were read as 0 and 1. A TypeError naming the problem, for
    inputs and targets of update, step and predict; the model is unchanged."""
    model, rng = _fitted()
    X1, Y1 = _stream(rng, 3)
    online = RealtimeOnlineModel.from_model(model)
    before = online.to_bytes()
    masked_x = np.ma.masked_array(X1, mask=np.zeros(X1.shape, dtype=bool))
    masked_y = np.ma.masked_array(Y1, mask=[[False, True]] + [[False, False]] * 2)
    for bad, what in ((masked_x, "X is a masked array"), (X1 > 0, "X holds booleans")):
        with pytest.raises(TypeError, match=what):
            online.update(bad, Y1)
        with pytest.raises(TypeError, match=what.replace("X ", "x ")):
            online.predict(bad[0])
        with pytest.raises(TypeError, match=what.replace("X ", "x ")):
            online.step(bad[0], Y1[0], X1[1])
        with pytest.raises(TypeError, match=what.replace("X ", "x_predict ")):
            online.step(X1[0], Y1[0], bad[1])
    for bad, what in ((masked_y, "Y is a masked array"), (Y1 > 0, "Y holds booleans")):
        with pytest.raises(TypeError, match=what):
            online.update(X1, bad)
        with pytest.raises(TypeError, match=what.replace("Y ", "y ")):
            online.step(X1[0], bad[0], X1[1])
    assert online.to_bytes() == before
    online.update(X1, Y1)  # the same rows as float arrays
    online.close()


def _size_of_terms(model: SparseGPRegressor, X: np.ndarray) -> np.ndarray:
    """|y_mean| + y_scale sum_i |k_i a_i| per row and output: the size of the terms the
    mean sums (the unit of docs/online.md's agreement, as in docs/realtime.md)."""
    Z = (X - model.x_mean_) / model.x_scale_
    columns = []
    for j, p in enumerate(model.predictors_):
        K = p.hyperparameters.kernel().evaluate(Z, p.active_inputs)
        columns.append(abs(model._y_mean[j]) + model._y_scale[j] * np.abs(K * p.alpha).sum(1))
    return np.column_stack(columns)


def test_agreement_with_partial_fit_on_a_noise_free_model():
    """docs/online.md: C and partial_fit agree to 1e-10 of the size of the terms the mean
    sums, and to 1e-10 of the mean itself only on a well-conditioned model. Targets
    without noise (this model: sn2 = 4e-8 and 7e-8 of the standardised variance) make
    R = L L_M ill-conditioned and the mean a sum of terms 1e6 times larger than it; the
    two implementations (C rotates k into R; Python rotates v = L^-1 k into L_M and
    predicts through alpha) then differ by 3.5e-8 of the mean, 4.2e-12 of the terms
    (the worst of 12 fitted models measured)."""
    rng = np.random.default_rng(2)
    X = rng.normal(size=(150, 3))
    Y = np.column_stack([np.sin(X[:, 1]), np.sin(X[:, 0])])  # no noise
    model = SparseGPRegressor(n_active=20, n_em_iter=1, random_state=0).fit(X, Y)
    assert max(h["noise_var"] for h in model.hyperparameters_) < 1e-6  # ill-conditioned
    online = RealtimeOnlineModel.from_model(model)
    python = copy.deepcopy(model)
    X1 = rng.normal(size=(40, 3)) + 0.5
    Y1 = np.column_stack([np.sin(X1[:, 0]), np.cos(X1[:, 1])])
    for i in range(40):
        online.update(X1[i], Y1[i])
        python.partial_fit(X1[i : i + 1], Y1[i : i + 1])
    X_test = rng.normal(size=(30, 3))
    got, want = online.predict_rows(X_test), python.predict(X_test)
    assert np.max(np.abs(got - want) / _size_of_terms(python, X_test)) < RTOL
    online.close()


def test_every_library_loaded_gets_the_signatures(monkeypatch):
    """A library loaded after another was freed has its signatures declared too. The
    binding used to remember declared libraries by ``id``; CPython gives a new object the
    id of one just freed, so the hook build loaded anew for each test (``hold``) was
    taken as declared and called without argtypes (a ctypes ArgumentError in CI)."""
    import gc

    import greedygp.realtime as realtime

    monkeypatch.setattr(realtime, "_lib", None)  # restored after the test
    monkeypatch.setattr(realtime, "_lib_error", None)
    for _ in range(20):
        realtime._lib = None
        lib = _online_library()
        assert lib.ggrt_online_load_memory.argtypes is not None
        del lib
        realtime._lib = None
        gc.collect()
