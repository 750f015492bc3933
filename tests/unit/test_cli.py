"""The console script: --help on every subcommand, usage errors exit 2, no traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

from appliance.cli import COMMANDS, main


def test_top_level_help_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_subcommand_has_help(name: str) -> None:
    res = subprocess.run([sys.executable, "-m", "appliance.cli", name, "--help"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "usage:" in res.stdout
    assert "Traceback" not in res.stderr


def test_no_command_is_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2


def test_unknown_command_is_usage_error() -> None:
    assert main(["frobnicate"]) == 2


def test_product_commands_do_not_import_hw_mocks() -> None:
    code = (
        "import sys; from appliance.cli import main; "
        "main(['config','check','examples/courtside.toml']); "
        "sys.exit(1 if any(m.startswith('hw_mocks') for m in sys.modules) else 0)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
