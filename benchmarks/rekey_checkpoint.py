"""Move a checkpoint directory to the package code that runs now (a harness tool).

The command line of :func:`greedygp.checkpoint.rekey`: a checkpoint's ``fit.json``, log
headers and optimizer states hold a SHA-256 of the package's Python sources, and a fit
refuses a checkpoint written by other code. When a later commit is known to compute the
same numbers for this kind of fit (for example, the same row bitwise from a whole fit
with each code, as docs/results.md records for the Fig. 2 grid's FITC fits), this
rewrites the digests and keeps every record and every state's arrays.

    python benchmarks/rekey_checkpoint.py results/fig2-paper/checkpoints/fitc_m1400_seed0

Run it with the package the fit will resume with first on ``PYTHONPATH``. It refuses
a directory whose log another process has open.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from greedygp.checkpoint import rekey


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("directories", nargs="+", type=Path)
    args = parser.parse_args(argv)
    for directory in args.directories:
        done = rekey(directory)
        print(f"{done['directory']}: code {done['old_code'][:12]} -> {done['new_code'][:12]} "
              f"({len(done['logs'])} logs, {len(done['states'])} optimizer states)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
