"""benchmarks/bench_c_variance_accuracy.py (the C variance studies of docs/realtime.md) on
its ``--quick`` set, so that the script that regenerates the doc's numbers cannot rot."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest
from benchmark_scripts import csv_rows, load_benchmark

from greedygp.realtime import is_available

pytestmark = pytest.mark.skipif(
    not is_available(), reason="greedygp_rt C library not built (pip install . with a C compiler)"
)


def test_the_model_set_is_the_documented_one():
    bench = load_benchmark("bench_c_variance_accuracy")
    specs = bench.model_specs()
    assert Counter(s.group for s in specs) == {
        "fitc-matern-1e3": 52, "sines": 30, "factor-extra": 14, "larger": 21}
    assert sum(s.group in bench.FACTOR_GROUPS for s in specs) == 66
    assert set(bench.QUICK) <= {s.name for s in specs}
    X1, y1 = bench.make_data(specs[0])
    X2, y2 = bench.make_data(specs[0])
    assert np.array_equal(X1, X2) and np.array_equal(y1, y2)  # seeded
    assert np.std(y1) > 100  # targets of scale 1e3


def test_quick_run_writes_rows_within_the_documented_bound(tmp_path):
    bench = load_benchmark("bench_c_variance_accuracy")
    result = bench.main(["--quick", "--out", str(tmp_path / "quick")])
    rows = csv_rows(tmp_path / "quick.csv")
    assert [r["model"] for r in rows] == [s for s in bench.QUICK]
    meta = json.loads((tmp_path / "quick.json").read_text())
    assert meta["machine"]["cpu_count"] >= 1 and meta["code_version"]
    assert len(meta["rows"]) == len(rows) and meta["summary"]["all"]["models"] == len(rows)
    assert set(result["summary"]) == {"all", "fitc_matern", "factor_forms"}
    for r in rows:
        assert r["c_methods"] == "factor/solves"
        # docs/realtime.md: |dvar| <= max(1e-12, 2 eps cond(L)) of the prior
        bound = max(1e-12, 2 * bench.EPS * float(r["cond_L"]))
        for key in ("c_factor_vs_python", "c_solves_vs_python", "c_factor_vs_ref",
                    "c_solves_vs_ref", "python_vs_ref"):
            assert float(r[f"{key}_prior"]) < bound, (r["model"], key)
        assert float(r["c_solves_vs_ref_terms"]) < 1e-14, r["model"]
        if r["group"] in bench.FACTOR_GROUPS:
            # the present form is within a few times the exact factor rounded to double
            assert float(r["form_present_prior"]) < 1e-13, r["model"]
            assert float(r["form_exact_prior"]) < 1e-13, r["model"]
