"""beamctl.hil: plant emulator, HIL experiments, the rig daemon and the ``beamctl`` command."""
