"""``lionmpc codegen``."""

from __future__ import annotations

import json
import shutil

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


@pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc on PATH")
def test_codegen_nmpc_build_compiles_the_controller_and_its_harness(tmp_path, monkeypatch,
                                                                    tf_model):
    # the thin-film RTI controller in place of the P2D study's (same path, seconds)
    import numpy as np

    import lionmpc.cli.codegen as cli
    from lionmpc.control import NMPC, NMPCConfig

    cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 2),
                     output_bounds={"z": (-np.inf, 0.46)}, transcription="sqp", rti=True)
    monkeypatch.setattr(cli, "_nmpc_transcription", lambda args: NMPC(tf_model,
                                                                        cfg).transcription)
    out = tmp_path / "tf"
    assert main(["codegen", "--what", "nmpc", "--out", str(out), "--name", "tf",
                 "--build"]) == 0
    info = json.loads((out / "export.json").read_text())
    assert info["built"] == ["libtf.so", "tf_rti_harness"]
    assert (out / "libtf.so").exists() and (out / "tf_rti_harness").exists()
    size = info["size_bytes"]
    # static memory holds at least the two state buffers and the preparation's work
    assert size["bss"] >= 8 * (2 * info["state_size"] + info["work"]["tf_preparation"]["sz_w"])
    assert size["text"] > 10_000
