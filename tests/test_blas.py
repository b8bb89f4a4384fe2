"""greedygp._blas: GIL-free gemm / trsm against scipy's f2py wrappers, bit for bit."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from scipy.linalg import get_blas_funcs

from greedygp._blas import _routine, blas_funcs

pytestmark = pytest.mark.skipif(_routine("dgemm") is None,
                                reason="scipy.linalg.cython_blas pointers not available")


def _layouts(rng, shape, dtype):
    a = rng.normal(size=shape).astype(dtype)
    return {"C": np.ascontiguousarray(a), "F": np.asfortranarray(a),
            "strided": np.asfortranarray(np.repeat(a, 2, axis=1))[:, ::2]}


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("trans_a, trans_b", [(0, 0), (1, 0), (0, 1), (1, 1)])
def test_gemm_equals_scipy_bitwise(dtype, trans_a, trans_b):
    rng = np.random.default_rng(0)
    m, k, n = 37, 23, 41
    for la, a in _layouts(rng, (k, m) if trans_a else (m, k), dtype).items():
        for lb, b in _layouts(rng, (n, k) if trans_b else (k, n), dtype).items():
            (ours,) = blas_funcs(("gemm",), (a, b))
            (theirs,) = get_blas_funcs(("gemm",), (a, b))
            assert ours is not theirs
            c = rng.normal(size=(m, n)).astype(dtype)
            expect = theirs(0.7, a, b, beta=0.3, c=np.asfortranarray(c), trans_a=trans_a,
                            trans_b=trans_b)
            got = ours(0.7, a, b, beta=0.3, c=np.asfortranarray(c), trans_a=trans_a,
                       trans_b=trans_b)
            assert got.dtype == expect.dtype and np.array_equal(got, expect), (la, lb)
            assert np.array_equal(ours(1.0, a, b, trans_a=trans_a, trans_b=trans_b),
                                  theirs(1.0, a, b, trans_a=trans_a, trans_b=trans_b))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("side", [0, 1])
@pytest.mark.parametrize("lower", [0, 1])
@pytest.mark.parametrize("trans_a", [0, 1])
def test_trsm_equals_scipy_bitwise(dtype, side, lower, trans_a):
    rng = np.random.default_rng(1)
    m, n = 29, 17
    order = m if side == 0 else n
    L = np.tril(rng.normal(size=(order, order))) + order * np.eye(order)
    A = (L if lower else L.T).astype(dtype)
    for la, a in _layouts(rng, (order, order), dtype).items():
        a = np.asarray(a)
        a[...] = A
        for lb, b in _layouts(rng, (m, n), dtype).items():
            (ours,) = blas_funcs(("trsm",), (a, b))
            (theirs,) = get_blas_funcs(("trsm",), (a, b))
            expect = theirs(1.5, a, b, side=side, lower=lower, trans_a=trans_a)
            got = ours(1.5, a, b, side=side, lower=lower, trans_a=trans_a)
            assert np.array_equal(got, expect), (la, lb)


def test_outputs_are_written_in_place_exactly_when_f2py_would():
    rng = np.random.default_rng(2)
    a, b = np.asfortranarray(rng.normal(size=(8, 5))), np.asfortranarray(rng.normal(size=(5, 6)))
    (gemm,) = blas_funcs(("gemm",), (a, b))
    c = np.asfortranarray(rng.normal(size=(8, 6)))
    out = gemm(1.0, a, b, beta=1.0, c=c, overwrite_c=1)
    assert out is c  # Fortran-contiguous: in place
    c_order = np.ascontiguousarray(rng.normal(size=(8, 6)))
    before = c_order.copy()
    out = gemm(1.0, a, b, beta=1.0, c=c_order, overwrite_c=1)
    assert out is not c_order and np.array_equal(c_order, before)  # a copy, input untouched
    L = np.asfortranarray(np.tril(rng.normal(size=(6, 6))) + 6 * np.eye(6))
    X = np.asfortranarray(rng.normal(size=(8, 6)))
    (trsm,) = blas_funcs(("trsm",), (L, X))
    assert trsm(1.0, L, X, side=1, lower=1, overwrite_b=1) is X
    with pytest.raises(ValueError, match="inner"):
        gemm(1.0, a, a)
    with pytest.raises(ValueError, match="trsm"):
        trsm(1.0, L, np.ones((5, 5)), side=1)


def test_empty_operands():
    (gemm,) = blas_funcs(("gemm",), (np.ones((2, 2)),))
    assert gemm(1.0, np.ones((3, 0)), np.ones((0, 4))).shape == (3, 4)
    assert gemm(1.0, np.ones((0, 2)), np.ones((2, 4))).shape == (0, 4)


def test_gemm_releases_the_gil():
    """A Python thread keeps running while our gemm runs, not while scipy's does."""
    rng = np.random.default_rng(3)
    a = np.asfortranarray(rng.normal(size=(1500, 1500)))  # one call: ~0.1-0.5 s
    (ours,) = blas_funcs(("gemm",), (a, a))
    (theirs,) = get_blas_funcs(("gemm",), (a, a))
    count, stop = [0], threading.Event()

    def counter():
        while not stop.is_set():
            count[0] += 1

    worker = threading.Thread(target=counter, daemon=True)
    worker.start()
    time.sleep(0.05)
    progress: dict[str, list[int]] = {"scipy": [], "ours": []}
    try:
        for _ in range(3):
            for name, gemm in (("scipy", theirs), ("ours", ours)):
                start = count[0]
                gemm(1.0, a, a)  # with the GIL held, the counter cannot run meanwhile
                progress[name].append(count[0] - start)
    finally:
        stop.set()
        worker.join()
    assert min(progress["ours"]) > 3 * max(progress["scipy"]), progress


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("order", ["C", "F"])
@pytest.mark.parametrize("shape", [(23,), (23, 1)])
def test_column_solves_equal_solve_triangular_bitwise(dtype, order, shape):
    from scipy.linalg import solve_triangular

    from greedygp._linalg import solve_lower, solve_upper_from_lower

    rng = np.random.default_rng(4)
    L = (np.tril(rng.normal(size=(23, 23))) + 23 * np.eye(23)).astype(dtype)
    L = np.asfortranarray(L) if order == "F" else np.ascontiguousarray(L)
    b = rng.normal(size=shape).astype(dtype)
    for ours, trans in ((solve_lower, 0), (solve_upper_from_lower, 1)):
        got = ours(L, b)
        expect = solve_triangular(L, b, lower=True, trans=trans, check_finite=False)
        assert got.shape == b.shape and got.dtype == expect.dtype
        assert np.array_equal(got, expect)
    singular = L.copy()
    singular[5, 5] = 0.0
    with pytest.raises(np.linalg.LinAlgError, match="diagonal 5"):
        solve_lower(singular, b)
    mixed = solve_lower(L.astype(np.float64), b.astype(np.float32))  # scipy's upcast
    assert mixed.dtype == np.float64
