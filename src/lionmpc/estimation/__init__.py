"""lionmpc.estimation."""
