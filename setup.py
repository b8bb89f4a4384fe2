"""Build hook for greedygp: compiles the real-time C predictor (``csrc/``).

All package metadata lives in ``pyproject.toml``; this file only declares the C
library, built by ``pip install .`` / ``pip install -e .`` with the platform's C
compiler (no CMake needed). It is compiled as ``greedygp._greedygp_rt`` so that it
lands inside the package, and is loaded with :mod:`ctypes` by ``greedygp.realtime``
(it is a plain C shared library, not a Python extension module: nothing in it uses
the Python C API).
"""

from __future__ import annotations

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

# -ffp-contract=fast: fused multiply-adds (ISO C mode turns them off by default)
_UNIX_FLAGS = ["-std=c11", "-O3", "-ffp-contract=fast", "-fopenmp-simd", "-fvisibility=hidden"]


class _BuildRealtime(build_ext):
    """``build_ext`` with compiler-specific optimisation flags for the C predictor."""

    def build_extension(self, ext: Extension) -> None:
        if self.compiler.compiler_type == "msvc":
            ext.extra_compile_args = ["/O2"]
        else:
            ext.extra_compile_args = list(_UNIX_FLAGS)
            ext.define_macros = [*ext.define_macros, ("GGRT_HAVE_OMP_SIMD", "1")]
        super().build_extension(ext)

    def get_export_symbols(self, ext: Extension) -> list[str]:
        # A ctypes library exports its own C API, not a PyInit_ function.
        return []


setup(
    ext_modules=[
        Extension(
            "greedygp._greedygp_rt",
            sources=["csrc/src/greedygp_rt.c", "csrc/src/greedygp_rt_online.c"],
            include_dirs=["csrc/include"],
            depends=["csrc/include/greedygp_rt.h"],
            define_macros=[("GGRT_BUILD_SHARED", "1")],
            libraries=["m"],
        )
    ],
    cmdclass={"build_ext": _BuildRealtime},
)
