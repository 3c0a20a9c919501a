"""beamctl.rt_core: the real-time runtime (artifact loading, compiled controller step, frame protocol, loops).

Imports only numpy, numba and pyzmq so that a rig process starts fast and carries little.
"""
