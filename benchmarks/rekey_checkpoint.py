"""Move a checkpoint directory to the package code that runs now (a harness tool).

A checkpoint's ``fit.json`` and log headers hold a SHA-256 of the package's Python
sources, and a fit refuses a checkpoint written by other code: any edit could change
the values its records hold. When a later commit is known to compute the same
numbers for this kind of fit (for example, the same row bitwise from a whole fit with
each code, as docs/results.md records for the Fig. 2 grid's FITC fits), this tool
rewrites the code digest and library version of ``fit.json``, of each
``output_<j>.log`` header and of each FITC optimizer state's (``output_<j>.state``)
fingerprint, and keeps every record and every state's arrays as they are. A resumed
fit still checks each record's argument digest, so a path that departs from the log
drops the records from there and evaluates for real; a state is used only by the run
it was saved for (its key: SciPy's version, the start, the bounds and the caps).

    python benchmarks/rekey_checkpoint.py results/fig2-paper/checkpoints/fitc_m1400_seed0

Run it with the package the fit will resume with first on ``PYTHONPATH``. It refuses
a directory whose log another process has open.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import numpy as np

from greedygp import checkpoint
from greedygp._version import __version__
from greedygp.model_file import write_atomically


def rekey(directory: Path) -> dict:
    """Rewrite ``directory``'s fingerprints for this package; old and new digests."""
    fit_path = directory / "fit.json"
    stored = json.loads(fit_path.read_text())
    new = {**stored, "code": checkpoint._source_digest(), "library": f"greedygp {__version__}"}
    logs = sorted(directory.glob("output_*.log"))
    # hold every log (flock) while the files are rewritten, so no fit writes meanwhile
    opened = []
    states: list[str] = []
    try:
        for path in logs:
            output = int(path.stem.split("_", 1)[1])
            opened.append((path, output,
                           checkpoint.FileEvaluationLog(path, {**stored, "output": output})))
        for path, output, log in opened:
            log._file.seek(0)
            data = log._file.read()
            start = checkpoint._HEADER.size + len(log._header_json)
            if data[:8] == checkpoint._BASED_MAGIC:
                start += checkpoint._BASE.size
            text = json.dumps({**new, "output": output}, sort_keys=True).encode()
            write_atomically(path, checkpoint._header_bytes(text, log.base) + data[start:])
        for path in sorted(directory.glob("output_*.state")):
            # the state's meta names the fit it belongs to: without this, the rekeyed
            # fit refuses its state ("written for another fit")
            output = int(path.stem.split("_", 1)[1])
            found = checkpoint.FileOptimizerState(
                path, {**stored, "output": output}, None  # type: ignore[arg-type]
            ).read()
            if found is None:
                continue
            arrays, meta = found
            meta["fingerprint"] = json.loads(json.dumps({**new, "output": output}))
            buffer = io.BytesIO()
            np.savez(buffer, meta=np.frombuffer(json.dumps(meta, sort_keys=True).encode(),
                                                dtype=np.uint8), **arrays)
            write_atomically(path, buffer.getvalue())
            states.append(str(path))
        write_atomically(fit_path, json.dumps(new, indent=1, sort_keys=True).encode())
    finally:
        for _, _, log in opened:
            log.close()
    for path, output, _ in opened:  # the rewritten logs open with the new fingerprint
        checkpoint.FileEvaluationLog(path, {**new, "output": output}).close()
    return {"directory": str(directory), "old_code": stored["code"], "new_code": new["code"],
            "logs": [str(p) for p, _, _ in opened], "states": states}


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
