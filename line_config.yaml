# tacpat line configuration. Every key is optional; unknown keys are errors.
# Relative paths are resolved against this file's folder.

library:                      # pattern library, paper §III-B
  catalog: catalogs/patterns.parquet
  grid_rows: 4                # Delaunay grid of staggered rows, 4x4 as in the paper
  grid_cols: 4
  pattern_size_mm: 5.0
  depth_mm: 1.0
  n_triangles_min: 10
  n_triangles_max: 20
  alpha: 0.1                  # dispersion threshold: delta(S) > alpha
  seed: 1095
  size: 1095

sensor:
  backend: sim                # sim | gelsight_mini
  width_px: 320
  height_px: 240
  mm_per_px: 0.0634

perception:
  segmenter: classical        # classical | fastsam (needs local weights)

augment:
  offset_from_top_mm: 1.0
  margin_mm: 0.5
  lease_db: catalogs/leases.sqlite

cell:
  backend: sim                # sim | real (UR5e + Hand-E via ur-rtde)
