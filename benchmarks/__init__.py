"""beamctl benchmarks: latency and synthesis benchmarks (``beamctl bench``)."""
