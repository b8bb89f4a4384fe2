"""The C online update (csrc/src/greedygp_rt_online.c) against partial_fit.

The driver csrc/tests/test_online_driver.c is built here with the system C compiler
(plain, with malloc wrapped, and under ThreadSanitizer); the tests skip with a
message when no compiler is found.
"""

from __future__ import annotations

import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

import greedygp
from greedygp import SparseGPRegressor

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [
    str(ROOT / "csrc" / "tests" / "test_online_driver.c"),
    str(ROOT / "csrc" / "src" / "greedygp_rt_online.c"),
    str(ROOT / "csrc" / "src" / "greedygp_rt.c"),  # the model-file reader both share
    str(ROOT / "csrc" / "src" / "ggrt_pool.c"),  # the worker pool of the pooled calls
]
FLAGS = [
    "-std=c11",
    "-g",
    "-fopenmp-simd",
    "-DGGRT_HAVE_OMP_SIMD=1",
    f"-I{ROOT / 'csrc' / 'include'}",
    "-Wall",
    "-Wextra",
    "-Werror",
    "-pthread",
]
VARIANTS = {
    "plain": ["-O2"],
    "wrap": [
        "-O2",
        "-DWRAP_MALLOC",
        "-Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc,--wrap=free",
    ],
    # ifunc resolvers (multi-versioning) run before ThreadSanitizer is initialised
    "tsan": ["-O1", "-fsanitize=thread", "-DGGRT_NO_MULTIVERSION"],
    "asan": ["-O1", "-fsanitize=address,undefined", "-fno-sanitize-recover=all"],
}


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    compiler = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if compiler is None:
        pytest.skip("no C compiler found: the C online update is not tested")
    out = tmp_path_factory.mktemp("online_c")
    built = {}

    def get(variant: str) -> Path:
        if variant not in built:
            exe = out / f"driver_{variant}"
            cmd = [compiler, *FLAGS, *VARIANTS[variant], "-o", str(exe), *SOURCES, "-lm"]
            result = subprocess.run(cmd + ["-lpthread"], capture_output=True, text=True)
            if result.returncode != 0:
                if variant in ("tsan", "asan"):
                    pytest.skip(f"{variant} unavailable: {result.stderr[-300:]}")
                raise AssertionError(result.stderr)
            built[variant] = exe
        return built[variant]

    return get


def _model(tmp_path: Path, k: int = 2) -> tuple[Path, np.random.Generator]:
    rng = np.random.default_rng(0)
    X = rng.normal(size=(150, 3))
    Y = np.column_stack([np.sin(X @ rng.normal(size=3)) + 0.3 * j for j in range(k)])
    Y += 0.05 * rng.normal(size=Y.shape)
    model = SparseGPRegressor(n_active=20, n_em_iter=1, random_state=0).fit(X, Y)
    path = tmp_path / "model.ggp"
    model.save(path)
    return path, rng


def _write_rows(path: Path, X: np.ndarray, Y: np.ndarray) -> None:
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", X.shape[0]))
        f.write(np.ascontiguousarray(np.column_stack([X, Y]), dtype="<f8").tobytes())


def _run(args: list) -> str:
    result = subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout


# readers = 0: the exclusive mode (one copy, updated in place)
@pytest.mark.parametrize("readers", [1, 0])
@pytest.mark.parametrize("forgetting", [1.0, 0.9])
def test_c_update_equals_python_update(driver, tmp_path, forgetting, readers):
    path, rng = _model(tmp_path)
    X1 = rng.normal(size=(60, 3)) + 0.5
    Y1 = np.column_stack([np.sin(X1[:, 0]), np.cos(X1[:, 1])])
    rows, out = tmp_path / "rows.bin", tmp_path / "updated.ggp"
    _write_rows(rows, X1, Y1)
    printed = _run([driver("plain"), "replay", path, rows, out, repr(forgetting), readers])

    python = greedygp.load(path).set_params(forgetting=forgetting)
    for i in range(len(X1)):
        python.partial_fit(X1[i : i + 1], Y1[i : i + 1])
    from_c = greedygp.load(out)  # written by C, read by Python
    for a, b in zip(from_c.predictors_, python.predictors_, strict=True):
        scale = np.max(np.abs(b.alpha))
        assert np.max(np.abs(a.alpha - b.alpha)) / scale < 1e-10
        assert np.max(np.abs(a.chol_m - b.chol_m)) / np.max(np.abs(b.chol_m)) < 1e-10
    X_test = rng.normal(size=(25, 3))
    mean_c, std_c = from_c.predict(X_test, return_std=True)
    mean_p, std_p = python.predict(X_test, return_std=True)
    assert np.max(np.abs(mean_c - mean_p)) / np.max(np.abs(mean_p)) < 1e-10
    assert np.max(np.abs(std_c - std_p)) / np.max(np.abs(std_p)) < 1e-10

    # what the C library itself predicts at the last row: the fused step (forgetting
    # = 1; with forgetting the step predicts from the last refresh) and predict
    mean_last, std_last = python.predict(X1[-1:], return_std=True)
    for line in printed.splitlines():
        kind, mean, var = line.split()
        if kind == "step" and forgetting < 1.0:
            continue  # predicted from the refresh before the rows: not comparable
        j = [ln for ln in printed.splitlines() if ln.startswith(kind)].index(line)
        assert abs(float(mean) - mean_last[0, j]) < 1e-10 * np.abs(mean_last).max()
        latent_std = np.sqrt(float(var))
        assert abs(latent_std - std_last[0, j]) < 1e-8 * np.abs(std_last).max()

    # and by the C predictor of greedygp_rt
    try:
        from greedygp.realtime import RealtimePredictor, RealtimeUnavailableError

        rt = RealtimePredictor.load(out)
    except (ImportError, RealtimeUnavailableError) as error:
        pytest.skip(f"greedygp_rt not built: {error}")
    rt_mean = np.array([rt.predict(x) for x in X_test])
    np.testing.assert_allclose(rt_mean, mean_p, rtol=1e-10, atol=1e-10 * np.abs(mean_p).max())


@pytest.mark.parametrize("readers", [2, 0])
@pytest.mark.parametrize("forgetting", [1.0, 0.95])
def test_no_allocation_no_system_call(driver, tmp_path, forgetting, readers):
    path, _ = _model(tmp_path)
    printed = _run([driver("wrap"), "guarantees", path, repr(forgetting), readers])
    assert printed.strip() == "ok"


@pytest.mark.parametrize("sanitizer", ["tsan", pytest.param("asan", marks=pytest.mark.slow)])
@pytest.mark.parametrize("forgetting", [1.0, 0.95])
def test_concurrent_predict_and_update_under_sanitizer(driver, tmp_path, sanitizer, forgetting):
    path, _ = _model(tmp_path, k=3)
    out = _run([driver(sanitizer), "concurrent", path, repr(forgetting), "3000"])
    counts = dict(zip(out.split()[::2], map(int, out.split()[1::2]), strict=True))
    assert counts["bad"] == 0 and counts["reads"] > 0


@pytest.mark.parametrize("variant", ["plain", "wrap"])
@pytest.mark.parametrize("readers", [1, 0])
@pytest.mark.parametrize("forgetting", [1.0, 0.9])
def test_pooled_update_and_step_equal_one_thread_bit_for_bit(
    driver, tmp_path, variant, readers, forgetting
):
    """ggrt_online_update_pool / step_pool on pools of 1..4 threads (k = 3 outputs), both
    hand-offs: predictions and saved bytes equal the one-thread calls' (no allocation
    in the wrap variant)."""
    path, _ = _model(tmp_path, k=3)
    assert _run([driver(variant), "pool", path, repr(forgetting), readers]).strip() == "ok"


@pytest.mark.parametrize("forgetting", [1.0, 0.95])
def test_concurrent_predict_and_pooled_update_under_tsan(driver, tmp_path, forgetting):
    """The writer's rows go through a pool of 3 threads while two readers predict."""
    path, _ = _model(tmp_path, k=3)
    out = _run([driver("tsan"), "concurrent", path, repr(forgetting), "1500", "3"])
    counts = dict(zip(out.split()[::2], map(int, out.split()[1::2]), strict=True))
    assert counts["bad"] == 0 and counts["reads"] > 0


def test_c_rejects_bad_rows_and_files(driver, tmp_path):
    path, _ = _model(tmp_path)
    rows, out = tmp_path / "rows.bin", tmp_path / "x.ggp"
    _write_rows(rows, np.array([[0.0, np.nan, 1.0]]), np.array([[1.0, 2.0]]))
    result = subprocess.run(
        [str(driver("plain")), "replay", str(path), str(rows), str(out), "1.0"],
        capture_output=True,
        text=True,
    )
    assert result.returncode != 0 and "update: status 11" in result.stderr  # GGRT_E_INPUT
    mean_only = tmp_path / "mean_only.ggp"
    greedygp.load(path).save(mean_only, include_variance=False)
    result = subprocess.run(
        [str(driver("plain")), "guarantees", str(mean_only), "1.0"], capture_output=True, text=True
    )
    assert result.returncode != 0 and "Cholesky factors" in result.stderr
