"""argparse ``type=`` validators shared by every subcommand (counts, seeds, image sizes, output paths): a bad
value is refused while the options are parsed, as one line naming the option (``causal-act CMD: error: argument
--steps: must be >= 1, got 0``), before any file is written."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Callable


class OneLineErrorParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (``PROG: error: MESSAGE``), exit status 2, as the commands'
    own errors are; ``--help`` still shows the usage."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def int_at_least(minimum: int) -> Callable[[str], int]:
    """A type for integer options of at least ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def parse_hw(text: str) -> tuple[int, int]:
    """'120x160' -> (120, 160)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW such as 120x160, got '{text}'") from None
    if h <= 0 or w <= 0:
        raise argparse.ArgumentTypeError(f"image size must be positive, got '{text}'")
    return h, w


POSITIVE = int_at_least(1)  # counts, steps, workers, threads
NON_NEGATIVE = int_at_least(0)  # seeds, seed starts, videos


def check_writable(path: Path, folder: bool) -> Path:
    """``path`` as an output (a folder, or a file with ``folder=False``): ValueError unless it is one or can be
    created, in a place this process may write to. Nothing is created."""
    path = Path(path)
    if folder and path.exists() and not path.is_dir():
        raise ValueError(f"'{path}' is an existing file, not a folder")
    if not folder and path.is_dir():
        raise ValueError(f"'{path}' is a folder, not a file")
    existing = path if folder and path.is_dir() else path.parent
    existing = Path(os.path.abspath(existing))
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"'{path}' cannot be created: '{existing}' is a file")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"'{path}' is not writable: no write permission in '{existing}'")
    return path


def _path_type(folder: bool) -> Callable[[str], Path]:
    def parse(text: str) -> Path:
        try:
            return check_writable(Path(text), folder=folder)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return parse


OUT_FOLDER = _path_type(folder=True)  # an output folder: created if missing
OUT_FILE = _path_type(folder=False)  # an output file: its folder created if missing


def out_file_or_folder(text: str) -> Path:
    """An output file, or an existing folder to write it in (the caller picks the name)."""
    return OUT_FOLDER(text) if Path(text).is_dir() else OUT_FILE(text)
