"""lionmpc.studies."""
