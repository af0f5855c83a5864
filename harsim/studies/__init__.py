"""Measurements built on the rest: the stream benchmark, robustness sweeps, sim-to-real, the fall-detector fit, demo, viewer."""
