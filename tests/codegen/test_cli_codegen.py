"""``lionmpc codegen``."""

from __future__ import annotations

import json

import pytest

from lionmpc.cli import main


def test_codegen_plant_writes_sources_and_summary(tmp_path, capsys):
    out = tmp_path / "cg"
    code = main(["codegen", "--out", str(out), "--n-points", "1", "--elements", "1",
                 "--degree", "2", "--name", "tiny"])
    assert code == 0
    info = json.loads((out / "export.json").read_text())
    assert info["functions"] == ["tiny_plant"]
    assert info["work"]["tiny_plant"]["sz_w"] > 0
    hdr = (out / "tiny.h").read_text()
    assert "int lionmpc_tiny_plant(const double* const in[], double* const out[]);" in hdr
    assert (out / "main.c").exists() and (out / "tiny_casadi.c").exists()
    assert "wrote" in capsys.readouterr().out


def test_codegen_bad_usage_exits_2(tmp_path, capsys):
    assert main(["codegen", "--out", str(tmp_path), "--dt", "0"]) == 2
    assert "--dt" in capsys.readouterr().err
    assert main(["codegen", "--out", str(tmp_path), "--elements", "0"]) == 2
    assert "--elements" in capsys.readouterr().err


@pytest.mark.slow
def test_codegen_nmpc_writes_the_rti_controller(tmp_path, capsys):
    out = tmp_path / "nmpc"
    assert main(["codegen", "--what", "nmpc", "--formulation", "IV", "--out", str(out),
                 "--name", "ctl"]) == 0
    info = json.loads((out / "export.json").read_text())
    assert info["functions"] == ["ctl_fb", "ctl_fb_soft", "ctl_preparation"]
    assert "ctl_rti.c" in info["files"] and "ctl_rti.h" in info["files"]
    hdr = (out / "ctl_rti.h").read_text()
    assert "int lionmpc_ctl_prepare(void);" in hdr
    assert f"#define LIONMPC_CTL_STATE_SIZE {info['state_size']}" in hdr
    assert "#define LIONMPC_CTL_NU 1" in hdr
    assert "#define LIONMPC_CTL_FB_OUT_NNZ_0 1  /* u */" in (out / "ctl.h").read_text()
