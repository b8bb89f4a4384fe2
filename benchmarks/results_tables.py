"""Markdown tables for docs/results.md from the CSVs of paper_fig2 / paper_fig3 / peers.

    python benchmarks/results_tables.py --fig2 results/fig2/fig2.csv \
        --fig3 results/fig3/fig3.csv --peers results/peers/peers.csv \
        --curve results/fig3-rfrls-curve/fig3.csv

Prints the tables to stdout (mean ± std over seeds where there are several; the std is
the population standard deviation, ``np.std`` with ``ddof = 0``: for two seeds half their
difference). A fit's last row counts: a failed row that a resumed run retried is not
listed, and a fit written twice is counted once.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _paper_common import _key_value, group_stats, read_csv  # noqa: E402


def _fmt(stat, pct=False, digits=4):
    if stat is None:
        return "—"
    mean, std, n = stat
    f = 100.0 if pct else 1.0
    s = f"{f * mean:.{digits}g}"
    return s + (f" ± {f * std:.2g}" if n > 1 else "")


def _fig2_key(r: dict) -> tuple:
    return tuple(_key_value(r.get(k)) for k in ("method", "m", "seed"))


def _latest_fig2_rows(rows: list[dict]) -> list[dict]:
    """Each fit's latest row (a resume retries a failed fit; a fit written twice counts once)."""
    return list({_fig2_key(r): r for r in rows}.values())


def fig2_table(rows: list[dict]) -> str:
    latest = _latest_fig2_rows(rows)
    ok = [r for r in latest if r.get("status") == "ok"]
    nm = group_stats(ok, ("method", "m"), "nmse")
    nd = group_stats(ok, ("method", "m"), "nmse_dedup")
    tm = group_stats(ok, ("method", "m"), "fit_time")
    methods = sorted({k[0] for k in nm})
    ms = sorted({k[1] for k in nm})
    out = ["| method | m | runs | NMSE (published test) | NMSE (dedup test) | learning time [s] |",
           "|---|---|---|---|---|---|"]
    for meth in methods:
        for m in ms:
            if (meth, m) in nm:
                out.append(f"| {meth} | {int(m)} | {nm[(meth, m)][2]} | {_fmt(nm[(meth, m)])} | "
                           f"{_fmt(nd[(meth, m)])} | {_fmt(tm[(meth, m)], digits=3)} |")
    bad = [r for r in latest if r.get("status") != "ok"]
    for r in bad:
        m = r.get("m")
        m = int(m) if isinstance(m, float) and np.isfinite(m) else m
        out.append(f"| {r.get('method')} | {m} | failed | {r.get('status') or 'no status'}"
                   " | | |")
    return "\n".join(out)


def fig2_ratio_table(rows: list[dict], reference: str = "dtc-me") -> str:
    """NMSE (published test set) by m, one column per method, each cell with its ratio
    to ``reference`` at the same m: ``value (ratio)``; several seeds give their mean
    ± population std and count, and the ratio is that of the mean."""
    ok = [r for r in _latest_fig2_rows(rows) if r.get("status") == "ok"]
    nm = group_stats(ok, ("method", "m"), "nmse")
    methods = sorted({k[0] for k in nm}, key=lambda meth: (meth != reference, meth))
    out = ["| m | " + " | ".join(methods) + " |", "|---" * (len(methods) + 1) + "|"]
    for m in sorted({k[1] for k in nm}):
        ref = nm.get((reference, m))
        cells = []
        for meth in methods:
            stat = nm.get((meth, m))
            if stat is None:
                cells.append("—")
                continue
            cell = _fmt(stat) + (f", n = {stat[2]}" if stat[2] > 1 else "")
            if ref is not None and meth != reference:
                cell += f" ({stat[0] / ref[0]:.2f})"
            cells.append(cell)
        out.append(f"| {int(m)} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def fig3_table(rows: list[dict], peers: list[dict], key: str = "nmse") -> str:
    def label(r: dict, name: str) -> str:
        m = int(float(r.get("m") or 0))
        size = "D" if r.get(name) == "rfrls" else "m"  # RFRLS: the feature count
        return f"{r[name]} ({size}={m})" if m else r[name]

    ok = [dict(r, label=label(r, "method")) for r in rows if r.get("status") == "ok"]
    ok += [dict(r, label=label(r, "peer")) for r in peers if r.get("status") == "ok"]
    out = []
    for ds in sorted({r["dataset"] for r in ok}):
        sub = [r for r in ok if r["dataset"] == ds]
        labels = list(dict.fromkeys(r["label"] for r in sub))
        dofs = sorted({int(r["dof"]) for r in sub})
        val = {(r["label"], int(r["dof"])): r for r in sub}
        # the mean column is over the DoFs that every greedygp method run on the most
        # DoFs finished (a method run on fewer, as a spot check, gets no mean)
        count = Counter(r["label"] for r in sub if "method" in r)
        core = {lab for lab, c in count.items() if c == max(count.values(), default=0)}
        common = [d for d in dofs if all((lab, d) in val for lab in core)]
        out.append(f"\n**{ds}** — NMSE in percent ({'published' if key == 'nmse' else 'dedup'}"
                   " test set); `mean*`: over the DoFs that every fully run greedygp method"
                   " finished "
                   f"({', '.join(str(d + 1) for d in common) or 'none'}); fit time per DoF "
                   "(mean over the DoFs present)\n")
        out.append("| method | " + " | ".join(f"DoF {d + 1}" for d in dofs)
                   + " | mean* | fit time per DoF [s] |")
        out.append("|---" * (len(dofs) + 3) + "|")
        for lab in labels:
            cells = [f"{100 * val[(lab, d)][key]:.3g}" if (lab, d) in val else "—"
                     for d in dofs]
            present = [val[(lab, d)] for d in dofs if (lab, d) in val]
            mean = (f"{np.mean([100 * val[(lab, d)][key] for d in common]):.3g}"
                    if common and all((lab, d) in val for d in common) else "—")
            t = np.mean([r["fit_time"] for r in present])
            out.append(f"| {lab} | " + " | ".join(cells) + f" | {mean} | {t:.0f} |")
    return "\n".join(out)


def curve_table(rows: list[dict], key: str = "nmse") -> str:
    """NMSE [%] and fit time per (data set, DoF) against the size column ``m`` of one
    method (RFRLS: the feature count D)."""
    ok = [r for r in rows if r.get("status") == "ok"]
    sizes = sorted({int(r["m"]) for r in ok})
    out = ["| data set | DoF | method | " + " | ".join(f"{s}" for s in sizes) + " |",
           "|---" * (len(sizes) + 3) + "|"]
    groups = sorted({(r["dataset"], int(r["dof"]), r["method"]) for r in ok})
    for ds, dof, meth in groups:
        val = {int(r["m"]): r for r in ok
               if (r["dataset"], int(r["dof"]), r["method"]) == (ds, dof, meth)}
        cells = [f"{100 * val[s][key]:.3g} ({val[s]['fit_time']:.0f} s)" if s in val else "—"
                 for s in sizes]
        out.append(f"| {ds} | {dof + 1} | {meth} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--fig2")
    p.add_argument("--fig3", nargs="+", default=[], help="one or more fig3.csv")
    p.add_argument("--peers", nargs="+", default=[], help="one or more peers.csv")
    p.add_argument("--curve", nargs="+", default=[],
                   help="fig3 CSVs of one method over several sizes (the RFRLS D curve)")
    a = p.parse_args(argv)
    peers = [r for c in a.peers if Path(c).is_file() for r in read_csv(Path(c))]
    if a.fig2 and Path(a.fig2).is_file():
        print("### Fig. 2\n")
        fig2_rows = read_csv(Path(a.fig2))
        print(fig2_table(fig2_rows))
        print("\n### Fig. 2, NMSE by m (published test set; in brackets: ratio to dtc-me)\n")
        print(fig2_ratio_table(fig2_rows))
    rows = [r for c in a.fig3 if Path(c).is_file() for r in read_csv(Path(c))]
    if rows:
        print("\n### Fig. 3 (published test set)")
        print(fig3_table(rows, peers, "nmse"))
        print("\n### Fig. 3 (de-duplicated test set)")
        print(fig3_table(rows, peers, "nmse_dedup"))
    elif peers:
        print(fig3_table([], peers, "nmse"))
    curve = [r for c in a.curve if Path(c).is_file() for r in read_csv(Path(c))]
    if curve:
        print("\n### NMSE [%] (fit time) over the size (published test set)\n")
        print(curve_table(curve))


if __name__ == "__main__":
    main()
