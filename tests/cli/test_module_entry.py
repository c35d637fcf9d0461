"""``python -m lionmpc`` and ``python -m lionmpc.cli`` run the same command as
``lionmpc``: a usage error exits 2 with one line naming the option."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize("module", ["lionmpc", "lionmpc.cli"])
def test_module_entry_points(module, tmp_path):
    proc = subprocess.run([sys.executable, "-m", module, "simulate", "--current", "nan",
                           "--out", str(tmp_path / "out")], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--current" in lines[0] and "nan" in lines[0]
    assert not (tmp_path / "out").exists()
