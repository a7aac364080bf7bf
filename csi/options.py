"""Command-line options that several ``hynn`` commands share, declared once (standard library only:
every command module imports this at ``hynn --help``)."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from typing import Any

from csi.paper import ANTENNA_COUNTS, ARRAY_NAMES


def add_antennas(
    parser: argparse.ArgumentParser,
    *,
    several: bool = True,
    help: str = "antenna counts (the paper's ULA subsets), one bundle each",
) -> None:
    """``--antennas``: the paper's antenna counts; ``several`` takes a list (all of them by
    default), else one count (8 by default)."""
    if several:
        add_choices(parser, "--antennas", ANTENNA_COUNTS, convert=int, help=help)
    else:
        parser.add_argument(
            "--antennas", type=int, choices=ANTENNA_COUNTS, default=ANTENNA_COUNTS[0], help=help
        )


def add_choices(
    parser: argparse.ArgumentParser,
    flag: str,
    choices: Sequence[Any],
    *,
    help: str,
    default: Sequence[Any] | None = None,
    convert: Callable[[str], Any] = str,
) -> None:
    """``flag``: one or more of ``choices`` (each read by ``convert``), by default all of them."""
    parser.add_argument(
        flag,
        nargs="+",
        type=convert,
        choices=choices,
        default=list(choices if default is None else default),
        help=help,
    )


#: ``--array`` of the commands that read a survey (``hynn data calibrate``, ``hynn site-check``).
SURVEY_ARRAY_HELP = "array whose paper subset a CSV's A1..An columns are"


def add_array(parser: argparse.ArgumentParser, help: str = "base-station array") -> None:
    """``--array``: one of the dataset's arrays, the ULA by default."""
    parser.add_argument("--array", choices=ARRAY_NAMES, default="ULA", help=help)
