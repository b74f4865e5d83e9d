"""Tactile sensors: the simulated GelSight Mini (the line's default) and the real one.

:func:`open_sensor` makes the one choice, from ``sensor.backend`` in ``line_config.yaml``; the
rest of the line only sees :class:`tacpat.sensor.base.TactileSensor`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tacpat.config import LineConfig
    from tacpat.sensor.base import TactileSensor


def open_sensor(config: LineConfig, seed: int | None = 0) -> TactileSensor:
    """The configured tactile sensor: ``sim`` (default) or ``gelsight_mini`` (a real device).

    ``seed`` drives the simulator's noise; a real sensor ignores it.
    """
    backend = config.sensor.backend
    if backend == "sim":
        from tacpat.sensor.sim import SimParams, SimulatedGelSight

        return SimulatedGelSight(SimParams.from_config(config.sensor), seed=seed)
    from tacpat.sensor.gelsight_mini import GelSightMini

    return GelSightMini.from_line_config(config)
