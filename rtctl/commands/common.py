"""What every command of ``rtctl`` shares: the error and exit-status convention, the help
formatter, the output-path check, the argument types and the progress bar.

Standard library only at import: ``rtctl --help``, ``rtctl ctl`` and the daemon's start-up
(its stop signals already armed) import this, so anything heavy is imported where it is used.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Callable

EXIT_REFUSED = 1
EXIT_USAGE = 2

# What matplotlib writes (Figure.savefig infers the format from the suffix).
IMAGE_SUFFIXES = (".png", ".pdf", ".svg", ".svgz", ".jpg", ".jpeg", ".tif", ".tiff", ".webp", ".eps", ".ps")


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def user_message(exc: Exception) -> str:
    """The one-line text of a bad-input error: a KeyError's own message, without the quotes
    its str() adds (every other error as it is, so a message ending in a quote keeps it)."""
    if isinstance(exc, KeyError) and len(exc.args) == 1 and isinstance(exc.args[0], str):
        return exc.args[0]
    return str(exc)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every sub-command's ``--help``: the defaults shown, unless the help already says its
    default or there is none to show (None, a flag's False)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text.lower() or action.default is None or action.default is argparse.SUPPRESS \
                or action.nargs == 0 or not action.option_strings:  # flags, positionals: nothing to show
            return text
        return text + " (default: %(default)s)"


def add_command(subparsers, name: str, run: Callable[[argparse.Namespace], int], **kwargs) -> argparse.ArgumentParser:
    """The sub-parser of command ``name``, with the shared help formatter, that runs ``run``."""
    parser = subparsers.add_parser(name, formatter_class=HelpFormatter, **kwargs)
    parser.set_defaults(func=run)
    return parser


def check_output_path(path: str, option: str, *, image: bool = False) -> None:
    """Raise :class:`CliError` unless ``path`` can be written as a file: run before the work
    it is the output of, so a typo costs nothing."""
    target = Path(path)
    if target.is_dir():
        raise CliError(f"{option} {path}: is a directory; give a file name in it")
    if image and target.suffix.lower() not in IMAGE_SUFFIXES:
        raise CliError(f"{option} {path}: give an image file name ending in .png, .pdf or .svg")
    parent = target.parent
    if not parent.exists():
        raise CliError(f"{option} {path}: directory {parent} does not exist; create it first")
    if not parent.is_dir():
        raise CliError(f"{option} {path}: {parent} is not a directory")
    if not os.access(parent, os.W_OK) or (target.exists() and not os.access(target, os.W_OK)) \
            or os.statvfs(parent).f_flag & os.ST_RDONLY:
        raise CliError(f"{option} {path}: not writable here; choose another place")


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def positive_int(text: str) -> int:
    """A count (``--calls``): a whole number from 1."""
    if not text.strip().isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number from 1")
    return int(text)


def cpu(text: str) -> int:
    """A CPU number (``--cpu``): a whole number from 0."""
    if not text.strip().isdigit():
        raise argparse.ArgumentTypeError(f"a CPU is a number from 0, not {text!r}")
    return int(text)


def _numbers(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers") from None


def limits(text: str) -> tuple[float, ...]:
    values = _numbers(text)
    if not all(v > 0 for v in values):
        raise argparse.ArgumentTypeError("input limits must be > 0")
    return values


class Tolerances(tuple):
    """``--tol POS,VEL`` (or one value for every state); printed as it is written."""

    def __str__(self) -> str:
        return ",".join(f"{v:g}" for v in self)


def tolerances(text: str) -> Tolerances:
    values = _numbers(text)
    if not all(v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: tolerances must be > 0")
    if len(values) not in (1, 2):
        raise argparse.ArgumentTypeError(f"{text!r}: give POSITIONS,VELOCITIES (e.g. 0.01,0.05) or one value")
    return Tolerances(values * 2 if len(values) == 1 else values)


def progress_bar(total: int, desc: str):
    """A tqdm bar on stderr that shows itself only on a terminal and for long runs."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="step", disable=None, leave=False, mininterval=0.3)


def load_config(path: str):
    """The rig configuration at ``path``; a bad one is a :class:`CliError` (exit 2)."""
    from ..config import ConfigError, load_config as load

    try:
        return load(path)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
