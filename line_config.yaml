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
  contact_min_depth_mm: 0.02  # deeper than this touches the part
  min_face_depth_mm: 0.08     # the face must press this deep for the pattern to show
  edge_fraction: 0.995        # pattern pixels: depth < edge_fraction x face depth
  dilate_mm: 0.0              # elliptical dilation of library masks
  shortlist: 24               # descriptor-nearest patterns that get the aligned IoU
  max_theta_deg: 10.0         # in-plane rotations searched
  accept_fraction: 0.5        # identified only if loss < accept_fraction x the pattern's separation
  max_loss: 0.35              # ... and loss < max_loss
  max_loss_incomplete: 0.08   # ... or < this when the imprint touches the edge of the view
  min_visible_fraction: 0.6   # ... and then at least this share of the pattern in view
  min_margin: 0.05            # ... and second-best loss - best loss >= min_margin
  relative_margin: 1.0        # ... and >= relative_margin x best loss (second best twice as far)
  identify_incomplete: true   # try patterns partly outside the view (window-aware IoU)
  full_search_above_loss: 0.06      # best loss from the shortlist above this: compare with every candidate ...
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
  camera:                     # 3D camera above the table (Intel RealSense L515 in the paper), docs/camera.md
    backend: sim              # sim | realsense (pip install 'tacpat[realsense]')
    camera_id: l515
    position_mm: [400.0, 0.0, 600.0]  # optical centre in the robot base frame (hand-eye calibration)
    rpy_deg: [180.0, 0.0, 0.0]        # roll, pitch, yaw about fixed x, y, z of the optical frame
                                      # (x right, y down, z along the view): 180, 0, 0 looks straight down
    width_px: 1024            # L515 depth: 1024 x 768 or 640 x 480
    height_px: 768
    fov_h_deg: 70.0           # L515 depth field of view 70 x 55 deg; K from it unless fx_px... given
    fov_v_deg: 55.0
    fx_px: null               # calibrated intrinsics (px) override the field of view
    fy_px: null
    cx_px: null               # null: the image centre
    cy_px: null
    min_range_mm: 250.0       # L515 working range 0.25-9 m; returns outside it are dropped
    max_range_mm: 9000.0
    depth_unit_mm: 0.25       # depth quantisation (L515: Z16 units of 0.25 mm)
    noise:                    # the simulated camera's nuisances (sources in docs/camera.md)
      depth_std_at_1m_mm: 2.5         # depth noise std, 95 % reflective target head on, at 1 m (L515 spec)
      depth_std_range_exponent: 0.83  # std grows as range^p (2.5 mm at 1 m, 15.5 mm at 9 m)
      depth_bias_at_1m_mm: 5.0        # per-camera depth scale error, uniform within +-this at 1 m (spec: < 5 mm)
      part_reflectivity: 0.5          # IR reflectivity of the printed parts (noise ~ 1/sqrt(reflectivity x cos))
      table_reflectivity: 0.8         # ... of the table top
      max_incidence_deg: 80.0         # no return from surfaces seen more obliquely than this
      dropout_fraction: 0.01          # random missing returns
      edge_jump_mm: 5.0               # a depth step larger than this makes both sides edge pixels
      edge_dropout_fraction: 0.5      # edge pixels with no return ...
      flying_pixel_fraction: 0.3      # ... and with a depth mixed between the two sides (sum <= 1)
      extrinsic_error_mm: 0.0         # hand-eye calibration error the camera does not know (std per axis)
      extrinsic_error_deg: 0.0        # ... of the rotation (std per axis)
    detect:                   # parts from the depth image (docs/camera.md)
      stride_px: 1            # use every n-th row and column
      plane_distance_mm: 6.0  # RANSAC inlier distance to the table plane
      min_height_mm: 5.0      # points this far above the table belong to parts
      cluster_eps_mm: 4.0     # DBSCAN neighbour distance
      cluster_min_points: 10  # DBSCAN neighbours of a core point
      speckle_open_px: 3      # part pixels not in a 3 x 3 block of part pixels are speckle (1 = off)
      min_cluster_points: 150 # smaller clusters are noise, not parts
      max_size_error_mm: 8.0  # a cluster matches a model if height and footprint agree this well
      icp_max_distance_mm: 4.0  # ICP correspondence distance (final rounds; at least 2x the table's noise)
      yaw_step_deg: 30.0      # initial yaws tried for square or round footprints
      model_points: 6000      # points sampled on each model mesh for the registration
      min_fitness: 0.6        # detections whose fitted share of points is lower are dropped
    realsense:                # backend: realsense
      serial: null            # null: the first device found
      fps: 30
      warmup_frames: 10       # frames dropped at start
      timeout_ms: 5000        # wait for a frame at most this long
