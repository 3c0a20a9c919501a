"""beamctl.synthesis: the beam-column model and the gain-scheduled H-infinity synthesis (offline)."""
