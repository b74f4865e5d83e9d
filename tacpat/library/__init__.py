"""The pattern library (paper §III-B): grid, annealing, exact Hu dispersion, catalog, report.

Public API::

    from tacpat.library import load_library, build_library, expand_library, save_library
    lib = load_library()            # the catalog named in line_config.yaml
    lib.by_id(17).triangles_mm      # (N, 3, 2) mm, pattern frame
    load_library_version(version)   # the catalog a job was augmented with
"""

from tacpat.library.build import (
    DispersionIndex,
    build_library,
    build_params,
    expand_catalog,
    expand_library,
)
from tacpat.library.catalog import (
    PatternLibrary,
    catalog_lock,
    load_library,
    load_library_version,
    save_library,
)
from tacpat.library.features import ReadabilityRule, library_features
from tacpat.library.grid import TriangleGrid, staggered_grid
from tacpat.library.hu import dispersion, dispersion_matrix, hu_moments, log_hu

__all__ = [
    "DispersionIndex",
    "PatternLibrary",
    "ReadabilityRule",
    "TriangleGrid",
    "build_library",
    "build_params",
    "catalog_lock",
    "dispersion",
    "dispersion_matrix",
    "expand_catalog",
    "expand_library",
    "hu_moments",
    "library_features",
    "load_library",
    "load_library_version",
    "log_hu",
    "save_library",
    "staggered_grid",
]
