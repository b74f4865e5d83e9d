"""Shared test geometry: the 18 triangles of a 4 x 4 point grid over a 5 mm square (mm)."""

import numpy as np


def square_grid_triangles_mm() -> np.ndarray:
    """(18, 3, 2) triangles, two per cell of a 3 x 3 cell grid spanning -2.5..2.5 mm."""
    g = np.linspace(-2.5, 2.5, 4)
    tris = []
    for i in range(3):
        for j in range(3):
            p00, p10, p01, p11 = (g[i], g[j]), (g[i + 1], g[j]), (g[i], g[j + 1]), (g[i + 1], g[j + 1])
            tris += [[p00, p10, p11], [p00, p11, p01]]
    return np.array(tris)
