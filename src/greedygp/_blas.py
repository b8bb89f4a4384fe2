"""BLAS ``gemm``, ``trsm`` and ``trsv`` that release the GIL while they run.

scipy's f2py wrappers (``scipy.linalg.get_blas_funcs``) hold the GIL for the whole
call, so the fits that ``n_jobs`` runs on Python threads took turns in their
triangular solves and products (docs/benchmarks.md, "On a quiet machine"). These
functions call the same BLAS routines through the function pointers that
``scipy.linalg.cython_blas`` exports, by :mod:`ctypes`, which releases the GIL around
every foreign call. They take the arguments of the f2py wrappers the library uses
and return bitwise the same arrays (``tests/test_blas.py``); without
``cython_blas`` (or for other dtypes) they are the f2py wrappers.

BLAS is column-major: an operand is passed as is when it is Fortran-contiguous,
else as a Fortran-ordered copy (as f2py does). The output operand (``c`` of
``gemm``, ``b`` of ``trsm``, ``x`` of ``trsv``) is written in place when
``overwrite_*`` is set and it is contiguous of the right dtype; otherwise into a copy,
which is returned.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np
from scipy.linalg import get_blas_funcs

__all__ = ["blas_funcs"]

_SCALAR = {"d": ctypes.c_double, "s": ctypes.c_float}
_DTYPE: dict[str, np.dtype] = {"d": np.dtype(np.float64), "s": np.dtype(np.float32)}
_ARGUMENTS = {"gemm": 13, "trsm": 11, "trsv": 8}
_TRANS = (b"N", b"T", b"C")


@cache
def _routine(name: str) -> Callable[..., None] | None:
    """The BLAS routine ``name`` (e.g. ``"dgemm"``) as a ctypes function, or None."""
    try:
        from scipy.linalg import cython_blas

        capsule = cython_blas.__pyx_capi__[name]
        get_name = ctypes.pythonapi.PyCapsule_GetName
        get_name.restype, get_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
        get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
        get_pointer.restype = ctypes.c_void_p
        get_pointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
        address = get_pointer(capsule, get_name(capsule))
    except (ImportError, AttributeError, KeyError, ValueError):
        return None
    if not address:
        return None
    # Fortran BLAS: every argument by reference; CFUNCTYPE calls drop the GIL
    return ctypes.CFUNCTYPE(None, *([ctypes.c_void_p] * _ARGUMENTS[name[1:]]))(address)


def _fortran(a: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """``a`` itself if Fortran-contiguous of ``dtype``, else a Fortran-ordered copy."""
    return a if a.dtype == dtype and a.flags.f_contiguous else np.asfortranarray(a, dtype=dtype)


def _output(a: np.ndarray, dtype: np.dtype, overwrite: bool) -> np.ndarray:
    """The array BLAS writes: ``a`` (in place) when allowed, else a Fortran copy."""
    if overwrite and a.dtype == dtype and a.flags.f_contiguous and a.flags.writeable:
        return a
    return np.array(a, dtype=dtype, order="F", copy=True)


def _ref(value: Any) -> ctypes._CArgObject:
    return ctypes.byref(value)


def _lead(a: np.ndarray) -> ctypes.c_int:
    """Leading dimension of a Fortran-contiguous 2-D array (at least 1)."""
    return ctypes.c_int(max(1, a.shape[0]))


def _gemm(prefix: str, routine: Callable[..., None]) -> Callable[..., np.ndarray]:
    scalar, dtype = _SCALAR[prefix], _DTYPE[prefix]

    def gemm(alpha: float, a: np.ndarray, b: np.ndarray, beta: float = 0.0,
             c: np.ndarray | None = None, trans_a: int = 0, trans_b: int = 0,
             overwrite_c: int = 0) -> np.ndarray:
        """``alpha op(a) op(b) + beta c``, as ``scipy.linalg.blas.?gemm``."""
        a, b = _fortran(a, dtype), _fortran(b, dtype)
        m, k = (a.shape[1], a.shape[0]) if trans_a else a.shape
        kb, n = (b.shape[1], b.shape[0]) if trans_b else b.shape
        if kb != k:
            raise ValueError(f"gemm: inner dimensions differ ({k} and {kb})")
        if c is None:
            c = np.zeros((m, n), dtype=dtype, order="F")
            beta = 0.0
        else:
            if c.shape != (m, n):
                raise ValueError(f"gemm: c has shape {c.shape}, expected {(m, n)}")
            c = _output(c, dtype, bool(overwrite_c))
        if m == 0 or n == 0:
            return c
        if k == 0:  # BLAS would only scale c
            c *= beta
            return c
        routine(_ref(ctypes.c_char(_TRANS[trans_a])), _ref(ctypes.c_char(_TRANS[trans_b])),
                _ref(ctypes.c_int(m)), _ref(ctypes.c_int(n)), _ref(ctypes.c_int(k)),
                _ref(scalar(alpha)), a.ctypes.data, _ref(_lead(a)), b.ctypes.data,
                _ref(_lead(b)), _ref(scalar(beta)), c.ctypes.data, _ref(_lead(c)))
        return c

    return gemm


def _trsm(prefix: str, routine: Callable[..., None]) -> Callable[..., np.ndarray]:
    scalar, dtype = _SCALAR[prefix], _DTYPE[prefix]

    def trsm(alpha: float, a: np.ndarray, b: np.ndarray, side: int = 0, lower: int = 0,
             trans_a: int = 0, diag: int = 0, overwrite_b: int = 0) -> np.ndarray:
        """``alpha op(a)^-1 b`` (``side=0``) or ``alpha b op(a)^-1`` (``side=1``), as
        ``scipy.linalg.blas.?trsm``."""
        a = _fortran(a, dtype)
        b = _output(b, dtype, bool(overwrite_b))
        m, n = b.shape
        order = m if side == 0 else n
        if a.shape != (order, order):
            raise ValueError(f"trsm: a has shape {a.shape}, expected {(order, order)}")
        if m == 0 or n == 0:
            return b
        routine(_ref(ctypes.c_char(b"R" if side else b"L")),
                _ref(ctypes.c_char(b"L" if lower else b"U")),
                _ref(ctypes.c_char(_TRANS[trans_a])), _ref(ctypes.c_char(b"U" if diag else b"N")),
                _ref(ctypes.c_int(m)), _ref(ctypes.c_int(n)), _ref(scalar(alpha)),
                a.ctypes.data, _ref(_lead(a)), b.ctypes.data, _ref(_lead(b)))
        return b

    return trsm


def _trsv(prefix: str, routine: Callable[..., None]) -> Callable[..., np.ndarray]:
    dtype = _DTYPE[prefix]

    def trsv(a: np.ndarray, x: np.ndarray, lower: int = 0, trans: int = 0, diag: int = 0,
             overwrite_x: int = 0) -> np.ndarray:
        """``op(a)^-1 x`` for a vector ``x`` (n,), as ``scipy.linalg.blas.?trsv`` (unit
        stride)."""
        a = _fortran(a, dtype)
        if x.ndim != 1:
            raise ValueError(f"trsv: x must be 1-D, got shape {x.shape}")
        if overwrite_x and x.dtype == dtype and x.flags.c_contiguous and x.flags.writeable:
            out = x
        else:
            out = np.array(x, dtype=dtype, copy=True)
        n = out.shape[0]
        if a.shape != (n, n):
            raise ValueError(f"trsv: a has shape {a.shape}, expected {(n, n)}")
        if n == 0:
            return out
        routine(_ref(ctypes.c_char(b"L" if lower else b"U")),
                _ref(ctypes.c_char(_TRANS[trans])), _ref(ctypes.c_char(b"U" if diag else b"N")),
                _ref(ctypes.c_int(n)), a.ctypes.data, _ref(_lead(a)), out.ctypes.data,
                _ref(ctypes.c_int(1)))
        return out

    return trsv


_WRAPPERS = {"gemm": _gemm, "trsm": _trsm, "trsv": _trsv}


def blas_funcs(names: tuple[str, ...], arrays: tuple[np.ndarray, ...]) -> list[Callable]:
    """``scipy.linalg.get_blas_funcs(names, arrays)``, GIL-free for ``gemm``, ``trsm``, ``trsv``.

    Parameters
    ----------
    names : tuple of str
        ``"gemm"``, ``"trsm"``, ``"trsv"`` (others: scipy's wrappers).
    arrays : tuple of ndarray
        The operands; their common type picks the routine (float64 -> ``d``, float32 ->
        ``s``), as in scipy.

    Returns
    -------
    list of callable
        One per name, with the call signature of scipy's f2py wrapper.
    """
    scipy_funcs = get_blas_funcs(names, arrays)
    out = []
    for name, fallback in zip(names, scipy_funcs, strict=True):
        wrapper = _wrapper(getattr(fallback, "prefix", ""), name)
        out.append(fallback if wrapper is None else wrapper)
    return out


@cache
def _wrapper(prefix: str, name: str) -> Callable[..., np.ndarray] | None:
    """The GIL-free ``prefix + name`` routine with scipy's signature, or None (scipy's)."""
    if name not in _WRAPPERS or prefix not in _SCALAR:
        return None
    routine = _routine(prefix + name)
    return None if routine is None else _WRAPPERS[name](prefix, routine)
