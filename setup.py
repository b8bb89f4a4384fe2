"""Build hook for greedygp: compiles the real-time C predictor (``csrc/``), optionally.

All package metadata lives in ``pyproject.toml``; this file only declares the C
library, built by ``pip install .`` / ``pip install -e .`` / ``python -m build`` with
the platform's C compiler (no CMake needed). It is compiled as
``greedygp._greedygp_rt`` so that it lands inside the package, and is loaded with
:mod:`ctypes` by ``greedygp.realtime`` (it is a plain C shared library, not a Python
extension module: nothing in it uses the Python C API).

The C library is optional: when no working C compiler is found (``CC=false pip
install .``), the build warns and installs the pure-Python package;
``greedygp.realtime`` then raises ``RealtimeUnavailableError`` on use. The C header
``greedygp_rt.h`` is shipped in the package either way (``greedygp/include/``), so
that a C or C++ controller can be built against an installed wheel.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

try:  # setuptools >= 59 vendors distutils under this name
    from setuptools.errors import CCompilerError, ExecError, PlatformError
except ImportError:  # pragma: no cover - older setuptools
    from distutils.errors import CCompilerError
    from distutils.errors import DistutilsExecError as ExecError
    from distutils.errors import DistutilsPlatformError as PlatformError

HEADER = Path("csrc") / "include" / "greedygp_rt.h"

# -ffp-contract=fast: fused multiply-adds (ISO C mode turns them off by default)
# -pthread: the worker pool (csrc/src/ggrt_pool.c)
_UNIX_FLAGS = [
    "-std=c11", "-O3", "-ffp-contract=fast", "-fopenmp-simd", "-fvisibility=hidden", "-pthread",
]

# what a missing or broken compiler raises while building one extension
_BUILD_ERRORS = (CCompilerError, ExecError, PlatformError, OSError, ValueError)


class _OptionalRealtimeBuild(build_ext):
    """``build_ext`` for the C predictor: compiler-specific flags, and optional.

    A failure to compile (no compiler, ``CC=false``, missing headers) is reported as a
    warning and the package installs without the C library. ``GREEDYGP_REQUIRE_C=1``
    turns the warning back into an error (for wheel builders, where a wheel without
    the library would be a broken artefact).
    """

    def run(self) -> None:
        self._copy_header()
        try:
            super().run()
        except _BUILD_ERRORS as exc:
            self.extensions = []
            self._skip(exc)

    def build_extension(self, ext: Extension) -> None:
        if self.compiler.compiler_type == "msvc":
            ext.extra_compile_args = ["/O2"]
        else:
            ext.extra_compile_args = list(_UNIX_FLAGS)
            ext.extra_link_args = ["-pthread"]
            ext.define_macros = [*ext.define_macros, ("GGRT_HAVE_OMP_SIMD", "1")]
        try:
            super().build_extension(ext)
        except _BUILD_ERRORS as exc:
            # an extension that was not built has no output: without this, the editable
            # install (``pip install -e .``) fails copying the library that is not there
            self.extensions = [other for other in self.extensions if other is not ext]
            self._skip(exc)

    def get_export_symbols(self, ext: Extension) -> list[str]:
        # A ctypes library exports its own C API, not a PyInit_ function.
        return []

    def _skip(self, exc: BaseException) -> None:
        if os.environ.get("GREEDYGP_REQUIRE_C", "") not in ("", "0"):
            raise exc
        message = (
            f"greedygp: the C real-time library was not built ({type(exc).__name__}: {exc}). "
            "Installing the pure-Python package; greedygp.realtime will raise "
            "RealtimeUnavailableError. Install a C compiler and reinstall to get it."
        )
        print(f"WARNING: {message}", file=sys.stderr)

    def _copy_header(self) -> None:
        """Put the C headers (``greedygp_rt*.h``) into the built package
        (``greedygp/include/``)."""
        if self.inplace:
            package_dir = Path(self.get_finalized_command("build_py").get_package_dir("greedygp"))
        else:
            package_dir = Path(self.build_lib) / "greedygp"
        target = package_dir / "include"
        target.mkdir(parents=True, exist_ok=True)
        for header in sorted(HEADER.parent.glob("greedygp_rt*.h")):
            shutil.copyfile(header, target / header.name)


setup(
    ext_modules=[
        Extension(
            "greedygp._greedygp_rt",
            sources=[
                "csrc/src/greedygp_rt.c",
                "csrc/src/greedygp_rt_online.c",
                "csrc/src/greedygp_rt_shared.c",
                "csrc/src/ggrt_pool.c",
            ],
            include_dirs=["csrc/include"],
            depends=[
                str(HEADER),
                "csrc/include/greedygp_rt_online.h",
                "csrc/include/greedygp_rt_shared.h",
                "csrc/include/greedygp_rt_pool.h",
                "csrc/src/ggrt_pool_internal.h",
                "csrc/src/ggrt_exp.h",
                "csrc/src/ggrt_crc32.h",
                "csrc/src/ggrt_layout.h",
                "csrc/src/ggrt_simd.h",
            ],
            define_macros=[("GGRT_BUILD_SHARED", "1")],
            libraries=["m"] if os.name != "nt" else [],
        )
    ],
    cmdclass={"build_ext": _OptionalRealtimeBuild},
)
