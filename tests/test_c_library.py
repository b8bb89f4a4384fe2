"""Build the C library in ``csrc/`` with CMake into a temporary folder and run ctest.

This makes ``python -m pytest`` cover the C tests too (reference predictions, the
malformed-file corpus, the no-allocation/no-system-call checks and their
ASan/UBSan builds). Skipped, saying why, when CMake or a C compiler is missing.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

CSRC = Path(__file__).resolve().parents[1] / "csrc"


def _c_compiler() -> str | None:
    """The C compiler CMake would use, if it runs (``CC=false`` means none)."""
    names = [os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc", "clang"]
    for name in names:
        if shutil.which(name.split()[0]):
            try:
                ok = subprocess.run([*name.split(), "--version"], capture_output=True,
                                    timeout=30).returncode == 0
            except (OSError, subprocess.TimeoutExpired):
                ok = False
            if ok:
                return name
    return None


@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake not installed")
@pytest.mark.skipif(_c_compiler() is None, reason="no C compiler (cc/gcc/clang) found")
def test_ctest(tmp_path):
    if not (CSRC / "CMakeLists.txt").is_file():
        pytest.skip("csrc/ not present (installed package without sources)")
    build = tmp_path / "build"
    generator = ["-G", "Ninja"] if shutil.which("ninja") else []
    configure = subprocess.run(
        ["cmake", "-S", str(CSRC), "-B", str(build), *generator, "-DCMAKE_BUILD_TYPE=Release",
         "-DGGRT_BUILD_BENCH=OFF"],
        capture_output=True, text=True, timeout=120,
    )
    assert configure.returncode == 0, configure.stdout + configure.stderr
    jobs = str(min(os.cpu_count() or 1, 2))
    built = subprocess.run(
        ["cmake", "--build", str(build), "--parallel", jobs],
        capture_output=True, text=True, timeout=300,
    )
    assert built.returncode == 0, built.stdout + built.stderr
    tested = subprocess.run(
        ["ctest", "--output-on-failure", "--timeout", "120"],
        cwd=build, capture_output=True, text=True, timeout=300,
    )
    assert tested.returncode == 0, tested.stdout + tested.stderr
    assert "100% tests passed" in tested.stdout, tested.stdout


@pytest.mark.skipif(_c_compiler() is None, reason="no C compiler (cc/gcc/clang) found")
def test_pool_under_thread_sanitizer(tmp_path):
    """csrc/tests/test_pool.c (pooled = one-thread predictions, bit for bit) built with
    -fsanitize=thread: no data race in the pool's hand-off."""
    if not (CSRC / "tests" / "test_pool.c").is_file():
        pytest.skip("csrc/ not present (installed package without sources)")
    exe = tmp_path / "test_pool_tsan"
    sources = [str(CSRC / "tests" / "test_pool.c")] + [
        str(CSRC / "src" / name)
        for name in ("greedygp_rt.c", "greedygp_rt_online.c", "greedygp_rt_shared.c",
                     "ggrt_pool.c")
    ]
    # ifunc resolvers (multi-versioning) run before ThreadSanitizer is initialised
    cmd = [*_c_compiler().split(), "-std=c11", "-O1", "-g", "-fsanitize=thread", "-pthread",
           "-DGGRT_NO_MULTIVERSION", "-fopenmp-simd", "-DGGRT_HAVE_OMP_SIMD=1",
           f"-I{CSRC / 'include'}", *sources, "-lm", "-o", str(exe)]
    built = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if built.returncode != 0:
        pytest.skip(f"ThreadSanitizer unavailable: {built.stderr[-300:]}")
    env = dict(os.environ, TSAN_OPTIONS="halt_on_error=1")
    ran = subprocess.run([str(exe), "quick"], capture_output=True, text=True, timeout=600,
                         env=env)
    assert ran.returncode == 0, ran.stdout + ran.stderr
    assert "ThreadSanitizer" not in ran.stderr, ran.stderr


def test_missing_library_fails_on_use_not_on_import(tmp_path):
    """Without the C library, ``import greedygp`` works and use raises a clear error."""
    import sys

    code = (
        "import greedygp, greedygp.realtime as r\n"
        "assert not r.is_available()\n"
        "try:\n"
        "    r.RealtimePredictor.load('model.ggp')\n"
        "except r.RealtimeUnavailableError as exc:\n"
        "    print('unavailable:', exc)\n"
    )
    env = dict(os.environ, GREEDYGP_RT_LIBRARY=str(tmp_path / "libmissing.so"))
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert "unavailable: cannot load the greedygp_rt C library" in done.stdout
