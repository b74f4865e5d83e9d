"""Tactile sensors: the simulated GelSight Mini (the line's default) and the real one."""
