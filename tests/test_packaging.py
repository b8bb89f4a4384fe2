"""Packaging: ``python -m build`` wheels, with and without a C compiler, in a fresh venv.

The slow test builds an sdist and a wheel from it (``python -m build``), and a second
wheel with ``CC=false`` (no working C compiler: ``setup.py`` warns and builds the
pure-Python package), installs each into a fresh virtual environment and runs the
binding's tests there: without the C library they skip with a message and
``greedygp.realtime`` raises ``RealtimeUnavailableError``; with it they pass. Both
wheels ship the C header ``greedygp/include/greedygp_rt.h``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd: list[str], timeout: float, **kwargs) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kwargs)
    assert done.returncode == 0, (cmd, done.stdout[-3000:], done.stderr[-3000:])
    return done


def _source_tree(tmp_path: Path) -> Path:
    """The committed-or-not source files (no build outputs) in a clean folder."""
    src = tmp_path / "src_tree"
    ignore = shutil.ignore_patterns(".venv", ".git", "build", "dist", "*.egg-info", "*.so",
                                    "__pycache__", "build*", ".pytest_cache", ".ruff_cache",
                                    "results", "include")
    shutil.copytree(ROOT, src, ignore=ignore)
    shutil.copytree(ROOT / "csrc" / "include", src / "csrc" / "include")
    return src


def _wheel_names(wheel: Path) -> list[str]:
    with zipfile.ZipFile(wheel) as zf:
        return zf.namelist()


_CHECK_NO_C = """
import greedygp, greedygp.realtime as r
from pathlib import Path
assert "site-packages" in greedygp.__file__, greedygp.__file__
assert not r.is_available()
assert r.header_path() is not None and r.header_path().read_text() == Path(HEADER).read_text()
try:
    r.RealtimePredictor.load("model.ggp")
except r.RealtimeUnavailableError as exc:
    assert "not built" in str(exc), exc
else:
    raise AssertionError("no RealtimeUnavailableError")
import numpy as np
X = np.random.default_rng(0).normal(size=(60, 2))
est = greedygp.SparseGPRegressor(n_active=10, n_em_iter=0).fit(X, X[:, 0])
assert est.predict(X).shape == (60,)
print("pure-python ok")
"""

_CHECK_C = """
import greedygp.realtime as r
from pathlib import Path
assert r.is_available(), "no C library in the wheel"
assert r.header_path().read_text() == Path(HEADER).read_text()
print("c ok", r.c_version())
"""


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None,
                    reason="no C compiler for the wheel with the C library")
def test_wheels_install_into_a_fresh_venv_with_and_without_a_compiler(tmp_path):
    pytest.importorskip("build", reason="the 'build' package is needed (pip install build)")
    src = _source_tree(tmp_path)
    dist_c, dist_py = tmp_path / "dist_c", tmp_path / "dist_py"
    env = {k: v for k, v in os.environ.items() if k not in ("CC", "GREEDYGP_RT_LIBRARY")}
    # sdist, then a wheel built from the sdist (checks MANIFEST.in as well)
    _run([sys.executable, "-m", "build", "--outdir", str(dist_c), str(src)], 900, env=env)
    built = _run([sys.executable, "-m", "build", "--wheel", "--outdir", str(dist_py), str(src)],
                 900, env=dict(env, CC="false"))
    assert "the C real-time library was not built" in built.stdout + built.stderr
    (wheel_c,) = dist_c.glob("*.whl")
    (wheel_py,) = dist_py.glob("*.whl")
    names_c, names_py = _wheel_names(wheel_c), _wheel_names(wheel_py)
    assert "greedygp/include/greedygp_rt.h" in names_c
    assert "greedygp/include/greedygp_rt.h" in names_py
    assert any(n.startswith("greedygp/_greedygp_rt") for n in names_c)
    assert not any(n.startswith("greedygp/_greedygp_rt") for n in names_py)

    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    python = str(env_dir / ("Scripts" if os.name == "nt" else "bin") / "python")
    header = src / "csrc" / "include" / "greedygp_rt.h"  # the header the wheels were built with
    run_env = dict(env, PYTHONNOUSERSITE="1")
    run_env.pop("PYTHONPATH", None)
    work = tmp_path / "run"  # not the source tree: greedygp must come from site-packages
    work.mkdir()
    tests = [str(ROOT / "tests" / "test_realtime.py")]

    _run([python, "-m", "pip", "install", "-q", str(wheel_py), "pytest"], 900, env=run_env)
    out = _run([python, "-c", _CHECK_NO_C.replace("HEADER", repr(str(header)))], 300,
               env=run_env, cwd=work)
    assert "pure-python ok" in out.stdout
    skipped = _run([python, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", *tests], 600,
                   env=run_env, cwd=work)
    assert "C library not built" in skipped.stdout and " passed" not in skipped.stdout

    _run([python, "-m", "pip", "install", "-q", "--force-reinstall", "--no-deps", str(wheel_c)],
         900, env=run_env)
    out = _run([python, "-c", _CHECK_C.replace("HEADER", repr(str(header)))], 300, env=run_env,
               cwd=work)
    assert "c ok" in out.stdout
    passed = _run([python, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests], 900,
                  env=run_env, cwd=work)
    assert " passed" in passed.stdout and "skipped" not in passed.stdout, passed.stdout[-2000:]


def test_cibuildwheel_configuration_selects_manylinux_and_macos_wheels():
    """``[tool.cibuildwheel]`` parses and selects CPython 3.10-3.13 wheels (no build)."""
    exe = shutil.which("cibuildwheel") or str(Path(sys.executable).parent / "cibuildwheel")
    if not Path(exe).exists():
        pytest.skip("cibuildwheel not installed (pip install cibuildwheel)")
    ids = {}
    for platform in ("linux", "macos"):
        done = _run([exe, "--print-build-identifiers", "--platform", platform, str(ROOT)], 120)
        ids[platform] = set(done.stdout.split())
    assert ids["linux"] == {f"cp3{v}-manylinux_{a}" for v in (10, 11, 12, 13)
                            for a in ("x86_64", "aarch64")}
    assert ids["macos"] == {f"cp3{v}-macosx_{a}" for v in (10, 11, 12, 13)
                            for a in ("x86_64", "arm64")}
