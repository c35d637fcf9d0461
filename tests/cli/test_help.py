"""``--help`` of every command prints its help and exits 0 (argparse formats each help
string with ``%``: a literal ``%`` in an option's help, e.g. "Ds_p=+20%", crashed
``lionmpc charge --help`` with a ValueError)."""

from __future__ import annotations

import pytest

from lionmpc.cli import build_parser, main


def _commands() -> list[str]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return sorted(sub.choices)


def _exit_code(argv: list[str]) -> int:
    """main's exit code (it returns argparse's SystemExit code)."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


@pytest.mark.parametrize("command", _commands())
def test_help_of_every_command(command: str, capsys: pytest.CaptureFixture) -> None:
    assert _exit_code([command, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: lionmpc " + command)


def test_charge_help_shows_percent_signs(capsys: pytest.CaptureFixture) -> None:
    assert _exit_code(["charge", "--help"]) == 0
    assert "Ds_p=+20%" in capsys.readouterr().out
