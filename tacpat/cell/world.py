"""The simulated cell's world: which part is where, persisted atomically after every change.

``world.json`` under the cell's ``world_dir``: one entry per part of the loaded job with its
carved STL, its pattern (simulator truth), its destination and its location (``table`` with a
pose, ``gripper``, a box id, or ``REJECT``). A run killed at any point and resumed later sees
only what is still on the table; a part that was in the gripper when the run died is put back on
the table where it was picked (as an operator would), so it is picked again.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from tacpat.atomic import atomic_write_text
from tacpat.errors import TacpatError

WORLD_FILE = "world.json"
FORMAT = "tacpat.cell.world/1"


@dataclass
class WorldPart:
    name: str                    # job part id (simulator truth: a real cell does not know it)
    model: str                   # job manifest entry id (the STL the part was made from)
    stl: str                     # carved STL, absolute path
    pattern_id: int | None
    destination: str
    T_part_pattern: list[float]  # 16, row-major
    location: str = "table"      # table | gripper | <box id> | REJECT
    T_base_part: list[float] = field(default_factory=lambda: np.eye(4).ravel().tolist())
    source_stl: str = ""         # the model's STL before carving (what the 3D camera registers)

    @property
    def pose(self) -> np.ndarray:
        return np.asarray(self.T_base_part, float).reshape(4, 4)


class World:
    def __init__(self, path: Path | None, job: str | None = None, parts: list[WorldPart] | None = None) -> None:
        self.path = path
        self.job = job
        self.parts: list[WorldPart] = parts or []

    @classmethod
    def open(cls, world_dir: Path | None) -> World:
        if world_dir is None:
            return cls(None)
        path = Path(world_dir) / WORLD_FILE
        if not path.is_file():
            return cls(path)
        try:
            raw = json.loads(path.read_text())
            if raw.get("format") != FORMAT:
                raise ValueError(f"format {raw.get('format')!r}, expected {FORMAT!r}")
            parts = [WorldPart(**p) for p in raw["parts"]]
        except (ValueError, KeyError, TypeError) as exc:
            raise TacpatError(f"{path}: not a simulated cell world ({exc}); remove it to start a fresh world") from None
        for p in parts:
            if p.location == "gripper":
                p.location = "table"
        world = cls(path, raw.get("job"), parts)
        world.save()
        return world

    def save(self) -> None:
        if self.path is None:
            return
        atomic_write_text(self.path, json.dumps({"format": FORMAT, "job": self.job,
                                                 "parts": [asdict(p) for p in self.parts]}, indent=1))

    def part(self, name: str) -> WorldPart:
        for p in self.parts:
            if p.name == name:
                return p
        raise KeyError(name)

    def on_table(self) -> list[WorldPart]:
        return [p for p in self.parts if p.location == "table"]

    def move(self, name: str, location: str, T_base_part: np.ndarray | None = None) -> None:
        p = self.part(name)
        p.location = location
        if T_base_part is not None:
            p.T_base_part = np.asarray(T_base_part, float).ravel().tolist()
        self.save()
