"""Checks shared by the example scripts' argument parsers (demo, pr2.run, pr2.payload)."""

from __future__ import annotations

import argparse
from pathlib import Path


def check_out_folder(parser: argparse.ArgumentParser, path: Path, option: str = "--out") -> None:
    """Refuse, as an argparse error, an output folder that cannot be created or used.

    Refused: ``path`` is an existing file (or anything else that is not a folder), a
    folder above it is a file, or ``path`` or a folder above it is a symbolic link to
    nothing. ``mkdir(parents=True, exist_ok=True)`` would fail on each of them later
    (``FileExistsError`` / ``NotADirectoryError``), after the data collection or the fits.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The parser whose ``error`` reports the problem (exit status 2).
    path : Path
        The folder named by ``option``.
    option : str
        The option's name, for the message.
    """
    path = Path(path)
    for part in (path, *path.parents):
        if part.exists():  # follows links: a link to a folder is a folder
            if part.is_dir():
                return
            what = "is a file, not a folder"
            parser.error(f"{option} {path} {what}" if part == path
                         else f"{option} {path}: {part} {what}")
        if part.is_symlink():
            parser.error(f"{option} {path}: {part} is a symbolic link to "
                         f"{part.readlink()}, which does not exist")
