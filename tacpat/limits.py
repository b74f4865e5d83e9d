"""Limits on untrusted input: customer files are refused before they can exhaust the machine.

Configured in ``line_config.yaml`` under ``limits:`` (see docs/reliability.md); every check
raises :class:`~tacpat.errors.TacpatError` naming the file, the measured size and the key to raise.

- ``max_stl_mb`` / ``max_triangles``: checked from the file size and the binary STL header
  *before* the mesh is parsed, so a huge STL costs nothing.
- ``max_manifest_kb`` / ``max_parts_per_job``: a job manifest, before and after parsing.
- ``part_timeout_s``: the time one part may take to carve (mesh checks, boolean, verification);
  a part past it fails alone (its worker process is killed by the kernel), the job goes on.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tacpat.errors import TacpatError


@dataclass(frozen=True)
class InputLimits:
    """The ``limits:`` section as a small picklable value (passed to worker processes)."""

    max_stl_mb: float = 256.0
    max_triangles: int = 5_000_000
    max_manifest_kb: float = 1024.0
    max_parts_per_job: int = 10_000
    part_timeout_s: float | None = 600.0

    @classmethod
    def from_config(cls, cfg) -> InputLimits:
        """From a :class:`tacpat.config.LineConfig` (or its ``limits`` section)."""
        sec = getattr(cfg, "limits", cfg)
        return cls(sec.max_stl_mb, sec.max_triangles, sec.max_manifest_kb, sec.max_parts_per_job,
                   sec.part_timeout_s)


DEFAULT_LIMITS = InputLimits()


def check_file_size(path: Path, max_mb: float, what: str, key: str) -> int:
    """The size of ``path`` in bytes; TacpatError if it is over ``max_mb``."""
    size = path.stat().st_size
    if size > max_mb * 1e6:
        raise TacpatError(f"{path}: {what} is {size / 1e6:.1f} MB, over the limit of {max_mb:g} MB "
                          f"(limits.{key}); simplify the file or raise the limit")
    return size
