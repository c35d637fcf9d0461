"""Models: the DAE interface, the thin-film electrode and the P2D cell."""
