"""The one interface every tactile sensor implements, simulated or real."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from tacpat.frame import TactileFrame


@runtime_checkable
class TactileSensor(Protocol):
    """A tactile sensor that yields frames obeying the convention of :mod:`tacpat.coordinates`."""

    sensor_id: str

    def capture(self) -> TactileFrame:
        """One frame of whatever touches the gel now. Unusable frames carry ``unusable_reason``."""
        ...

    def close(self) -> None:
        """Release the device."""
        ...
