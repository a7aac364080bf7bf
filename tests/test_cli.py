"""The `hynn` command: every subcommand is listed, documented, and cheap to load."""

from __future__ import annotations

import subprocess
import sys

import pytest

from hynn.cli import build_parser

COMMANDS = [
    "data",
    "train",
    "adapt",
    "site-check",
    "evaluate",
    "export",
    "serve",
    "openapi",
    "simulate",
    "replay",
    "route",
    "models",
    "loadtest",
    "demo",
]


def test_loading_the_cli_imports_no_heavy_dependency():
    code = (
        "import sys; from hynn.cli import build_parser; build_parser(); "
        "heavy = {'torch', 'onnxruntime', 'fastapi', 'matplotlib', 'numpy'} & set(sys.modules); "
        "print(sorted(heavy)); sys.exit(bool(heavy))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_documents_its_options(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args([command, "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: hynn " + command)
    assert "-h, --help" in out
