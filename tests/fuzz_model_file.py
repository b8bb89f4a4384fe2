"""Coverage-guided fuzzing of the Python model-file reader with atheris.

The seeded mutation loop in ``test_fuzz_reader.py`` runs in every test run; this
harness is for longer, coverage-guided campaigns where atheris installs
(``pip install .[fuzz]``). A finding is any exception other than
``ModelFileError`` from decoding a file, or from predicting with one the reader
accepted; each input is also tried with its size field and CRC made
consistent. atheris writes the input that failed as ``crash-*``.

    python tests/fuzz_model_file.py -atheris_runs=200000          # or -max_total_time=60
    python tests/fuzz_model_file.py CORPUS_DIR -max_total_time=600

With no corpus folder, the valid files of ``test_fuzz_reader.seeds()`` are
written to a temporary one first, so the fuzzer starts from real structure.
"""

from __future__ import annotations

import os
import sys
import tempfile

import atheris

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# instrument greedygp only: numpy, pytest and the rest would take minutes
with atheris.instrument_imports(include=["greedygp"]):
    import greedygp.dtc
    import greedygp.model_file  # noqa: F401 - instrumented for coverage

from test_fuzz_reader import exercise, resign, seeds  # noqa: E402


def test_one_input(data: bytes) -> None:
    exercise(data)
    # and with a consistent size field and CRC, so that mutations behind the
    # checksum reach the structural checks (the fuzzer cannot compute a CRC)
    exercise(resign(data))


def main() -> None:
    args = list(sys.argv)
    if not any(os.path.isdir(a) for a in args[1:]):
        corpus = tempfile.mkdtemp(prefix="greedygp-fuzz-corpus-")
        for i, data in enumerate(seeds()):
            with open(os.path.join(corpus, f"seed{i}.ggp"), "wb") as handle:
                handle.write(data)
        args.insert(1, corpus)
    atheris.Setup(args, test_one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
