"""Bad NMPC configurations give clear errors naming the parameter and the legal range."""

from __future__ import annotations

import numpy as np
import pytest

from lionmpc.control import NMPC, ConfigurationError, NMPCConfig

BASE = {"p": 3, "m": 3, "dt": 100.0, "controlled": "y", "setpoint": 0.9, "u_bounds": (0, 2)}


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"m": 4}, r"m \(control horizon\) must be an integer in \[1, p=3\]"),
        ({"p": 0, "m": 1}, r"p \(prediction horizon\) must be an integer >= 1"),
        ({"dt": 0.0}, r"dt \(sampling time\) must be > 0 s"),
        ({"dt": -5.0}, r"dt \(sampling time\) must be > 0 s"),
        ({"dt": 2e7}, r"dt \(sampling time\) must be in \[1e-06, 1e\+07\] s"),
        ({"constraint_substeps": 20000}, r"constraint_substeps must be an integer in "
                                         r"\[1, 10000\]"),
        ({"transcription": "magic"}, "transcription must be 'shooting' or 'collocation'"),
        ({"solver": "fmincon"}, "solver must be 'ipopt' or 'sqpmethod'"),
        ({"output_bounds": {"z": (1.0, 0.0)}}, "lower bound .* above upper bound"),
        ({"output_correction": True}, "output_correction must be 'off', 'state' or"),
    ],
)
def test_bad_config(change, match):
    with pytest.raises(ConfigurationError, match=match):
        NMPCConfig(**{**BASE, **change})


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"u_bounds": (3, 2)}, r"u_bounds: lower bound \[3.0\] above upper bound \[2.0\]"),
        ({"controlled": "voltage"}, "unknown output 'voltage'.*known outputs: y, z"),
        ({"output_bounds": {"V": (0, 1)}}, "unknown output 'V'"),
        ({"setpoint": np.ones((5, 2))}, r"setpoint must give 1 value\(s\) per time"),
        ({"Q": np.ones((2, 2))}, "Q must be a scalar, a vector of 1 or a 1x1 matrix"),
        ({"R": -1.0}, "R must be positive semi-definite"),
    ],
)
def test_bad_config_against_model(tf_model, change, match):
    with pytest.raises(ConfigurationError, match=match):
        NMPC(tf_model, NMPCConfig(**{**BASE, **change}))
