"""A fast stand-in for the 3D camera (``cell.detector.source: truth``): the world's truth plus an error.

The simulated world knows every part's pose; this detector returns it with a camera-like error
(Gaussian in x and y with ``cell.detector.xy_sigma_mm``, in yaw with ``yaw_sigma_deg``; height
and tilt exact because the part stands on the known table), the error class the paper's tactile
refinement exists for (millimetres). The default is the simulated 3D camera and
:func:`tacpat.cell.camera.detect_parts`; this is for fast tests and for separating camera errors
from the rest. It never sees a real scene.
"""

from __future__ import annotations

import numpy as np

from tacpat.cell.camera_types import Detection
from tacpat.cell.transforms import rot_z, translation


def detect_from_truth(parts, cfg, rng: np.random.Generator) -> list[Detection]:
    """One detection per part on the table (``World.on_table()``), with the configured error."""
    out = []
    for p in parts:
        dx, dy = rng.normal(0.0, cfg.xy_sigma_mm, 2) if cfg.xy_sigma_mm else (0.0, 0.0)
        dyaw = float(rng.normal(0.0, cfg.yaw_sigma_deg)) if cfg.yaw_sigma_deg else 0.0
        T = p.pose
        # the error turns the part about its own origin and shifts it in the table plane
        T_err = translation(T[0, 3] + dx, T[1, 3] + dy, T[2, 3]) @ rot_z(dyaw) @ translation(*(-T[:3, 3]))
        out.append(Detection(p.model, T_err @ T, 1.0, float(np.hypot(dx, dy)), 0, p.name))
    return out
