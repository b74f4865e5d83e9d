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
  symmetric_check: true       # also require d(Pj, Pnew) > alpha (the paper checks d(Pnew, Pj) only)
  min_iou_loss: 0.0           # > 0: also refuse a candidate whose centroid-aligned mask IoU loss to
                              # a library pattern is <= this (0 = off, the paper's library)
  seed: 1095
  size: 1095

sensor:
  backend: sim                # sim | gelsight_mini
  width_px: 320
  height_px: 240
  mm_per_px: 0.0634
  sim:                        # simulated GelSight Mini, docs/sensor_sim.md
    press_depth_mm: 0.5       # indentation of the deepest point of the part
    noise_std_rgb: null       # null: measured on taxim's real frames; or [r, g, b] in 0..255
    lighting_drift: 0.0       # LED brightness change since the background frame (0.05 = +5 %)
    marker_pitch_mm: 0.0      # 0: no marker dots (standard Mini gel)
    marker_radius_mm: 0.2
    supersample: 8            # sub-pixels per axis when rasterising the engraving outline
    lookup_reference: flat    # flat | taxim (see docs)
    depth_mode: reconstructed # reconstructed: depth from colour, as a real sensor; exact: diagnosis only
    blur_sigma_mm: 0.0        # measurement blur (optics, coating) of what the camera sees, mm
    recess_fill: null         # how far the gel enters a recess, fraction of press depth; null: model's own
    noise_scale: 1.0          # multiplies the measured colour noise (the calibration sees it too)
    sensor_model: mini        # mini (GelSight Mini) | gelsight (taxim's other GelSight, domed gel)
    calibration_source: simulated  # simulated: ball presses of the simulated sensor | real: taxim's presses
  gelsight_mini:              # the real sensor (backend: gelsight_mini); docs/sensor_real.md
    device_name: GelSight Mini  # matched in /sys/class/video4linux/*/name
    device_path: null           # or a fixed /dev/v4l/by-id/... path
    crop_fraction: 0.142857     # 1/7 border cut from each side, as gsrobotics does, then resize
    flip_horizontal: false      # mounting correction so frames obey tacpat/coordinates.py
    flip_vertical: false
    rotation_deg: 0             # 0 | 90 | 180 | 270, clockwise, applied after the flips
    background_frames: 10       # averaged at start, nothing touching the gel
    warmup_frames: 5
    max_read_retries: 5
    calibration: null           # .npz from `tacpat sensor calibrate` at width_px x height_px

perception:                   # docs/perception.md
  segmenter: classical        # classical | fastsam (needs local weights: fastsam_weights)
  contact_sigmas: 8.0         # contact: colour change to the background > this x the frame's colour noise
  recess_sigmas: 6.0          # low: relative height below the local face by > this x the face's height noise
  recess_min_mm: 0.015        # ... and by more than this (mm)
  boundary_fraction: 0.15     # pattern outline: this share of the way from the local face to the local floor
  floor_radius_mm: 0.5        # local floor: the lowest relief within this radius (mm)
  dilate_mm: 0.0              # elliptical dilation of library masks
  shortlist: 200              # descriptor-nearest patterns that get the aligned IoU (a loose imprint needs many)
  max_theta_deg: 10.0         # in-plane rotations searched
  accept_fraction: 0.5        # identified only if loss < accept_fraction x the pattern's separation
  max_loss: 0.35              # ... and loss < max_loss
  max_loss_incomplete: 0.08   # ... or < this when the imprint touches the edge of the view
  min_visible_fraction: 0.6   # ... and then at least this share of the pattern in view
  min_margin: 0.05            # ... and second-best loss - best loss >= min_margin
  relative_margin: 1.0        # ... and >= relative_margin x best loss (second best twice as far)
  identify_incomplete: true   # try patterns partly outside the view (window-aware IoU)
  full_search_above_loss: 0.3       # best loss from the shortlist above this: compare with every candidate ...
  full_search_max_candidates: 2000  # ... if there are at most this many (also for incomplete imprints)
  registration: contour       # contour (most accurate, measured) | filterreg (paper) | icp_point | icp_generalized
  voxel_mm: 0.1
  cache_dir: catalogs/cache   # precomputed library index, per library version and mm_per_px

augment:                      # build-job augmentation, docs/augment.md
  offset_from_top_mm: 1.0     # gap from the face's top edge to the pattern (paper: 1 mm)
  margin_mm: 0.5              # planar face needed around the pattern
  lease_db: catalogs/leases.sqlite
  overshoot_mm: 0.2           # cutter height above the face
  sensor_side: auto           # auto (gripper closes across the narrowest side, sensor at -) | +x | -x | +y | -y
  max_face_tilt_deg: 10.0
  workers: 2                  # parts carved in parallel
  cache_dir: catalogs/cache/geometry

cell:
  backend: sim                # sim | real (UR5e + Hand-E via ur-rtde)
