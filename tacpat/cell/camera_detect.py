"""Parts on the table from one depth image: plane removal, clustering, registration (Open3D).

1. Back-project the depth image to points in the robot base (the image's calibrated pose).
2. Table: the dominant plane by RANSAC (:func:`_ransac_plane`, seeded: the same image gives the
   same plane; Open3D's multithreaded ``segment_plane`` did not), refined by least squares on its
   inliers; points higher than ``min_height_mm`` above it are part points.
3. Parts: part pixels not in a ``speckle_open_px`` square of part pixels are speckle (table
   noise above the threshold; a morphological opening of the image mask); DBSCAN clusters the
   rest's footprints on the table; clusters smaller than ``min_cluster_points`` are noise.
4. Which model: the cluster's height above the table and the extents of its footprint along its
   principal axes, against each model's, within ``max_size_error_mm``.
5. Pose: the part is assumed to rest upright on the table, on the face its part frame stands on
   (the lowest z of its mesh), so only x, y, yaw are unknown and z comes from the table.
   Global initialisation: the footprint's centre and principal axis (both directions for an
   elongated footprint, every ``yaw_step_deg`` within the part's symmetry for a square one, one
   for a round one); each initial pose gets a coarse upright ICP of the voxel-thinned cluster
   against points sampled on the model's mesh with the mesh's normals; the best two are refined
   on the whole cluster. The upright ICP solves for x, y, yaw only (point-to-plane plus
   horizontal point-to-point residuals, Tukey weights), so the base stays on the table.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

from tacpat.cell.camera_types import DepthImage, Detection
from tacpat.errors import TacpatError

_REFINE_ITERATIONS = 50      # upright ICP iterations on the whole cluster (stops when converged)
# A turn that moves no surface point farther than this is a symmetry *for the camera*: smaller
# features (an engraved 1 mm pattern, the sample cylinder's 0.6 mm flat) are below its depth noise
# (~2 mm std per pixel on a part at 0.6 m), so they cannot fix the yaw; the detection says so.
_SYMMETRY_TOL_MM = 1.5
_COARSE_VOXEL_MM = 2.0       # cluster thinned to this for the coarse search over initial poses
_REFINED = 2                 # coarse results refined on the full cluster
_RECT_STEP_DEG = 1.0        # side directions tried for the footprint's rectangle
_PLANE_SUBSAMPLE = 4         # RANSAC on every n-th point; inliers then from all points
_PLANE_ITERATIONS = 300      # RANSAC planes tried (3 points each)


@dataclass(frozen=True)
class _Model:
    points: np.ndarray        # (N, 3) on the mesh, part frame, mm
    normals: np.ndarray       # (N, 3) outward face normals
    z_min_mm: float           # lowest point: the face the part stands on
    height_mm: float
    footprint_mm: tuple[float, float]   # outline extents along its principal axes, long first
    axis_deg: float           # principal (long) axis of the footprint in the part frame
    centre_xy_mm: np.ndarray  # footprint centre in the part frame (box centre along the axes)
    elongated: bool
    symmetry_deg: float       # 360: none; 0: any turn (round)
    tree: object = None       # scipy cKDTree of points


def _footprint(xy: np.ndarray, robust: bool) -> tuple[np.ndarray, float, tuple[float, float]]:
    """Minimum-area bounding rectangle of a footprint: centre, long-axis angle (deg), extents.

    The rectangle's sides are searched every ``_RECT_STEP_DEG`` (principal axes are undefined for
    a square or round footprint); ``robust`` uses the 1st/99th percentiles instead of min/max so
    that a few flying pixels do not widen it.
    """
    angles = np.deg2rad(np.arange(0.0, 90.0, _RECT_STEP_DEG))
    c, s = np.cos(angles), np.sin(angles)
    proj_x = xy @ np.vstack([c, s])           # (N, A): along each candidate axis
    proj_y = xy @ np.vstack([-s, c])
    if robust:
        lo_x, hi_x = np.percentile(proj_x, [1, 99], axis=0)
        lo_y, hi_y = np.percentile(proj_y, [1, 99], axis=0)
    else:
        lo_x, hi_x, lo_y, hi_y = proj_x.min(0), proj_x.max(0), proj_y.min(0), proj_y.max(0)
    k = int(np.argmin((hi_x - lo_x) * (hi_y - lo_y)))
    ex, ey = float(hi_x[k] - lo_x[k]), float(hi_y[k] - lo_y[k])
    mx, my = (lo_x[k] + hi_x[k]) / 2, (lo_y[k] + hi_y[k]) / 2
    centre = np.array([c[k] * mx - s[k] * my, s[k] * mx + c[k] * my])
    angle = float(np.degrees(angles[k]))
    if ey > ex:
        ex, ey, angle = ey, ex, angle + 90.0
    return centre, angle, (ex, ey)


def _mesh_key(mesh) -> str:
    v = np.ascontiguousarray(np.asarray(mesh.vertices, dtype=np.float64))
    f = np.ascontiguousarray(np.asarray(mesh.faces, dtype=np.int64))
    return hashlib.sha1(v.tobytes() + f.tobytes()).hexdigest()


_MESHES: dict[str, object] = {}


@lru_cache(maxsize=64)
def _model_cached(key: str, n_points: int) -> _Model:
    import open3d as o3d

    mesh = _MESHES.pop(key)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    om.compute_triangle_normals()
    o3d.utility.random.seed(0)
    pcd = om.sample_points_uniformly(number_of_points=n_points, use_triangle_normal=True)
    pts, nrm = np.asarray(pcd.points), np.asarray(pcd.normals)
    centre, axis_deg, ext = _footprint(v[:, :2], robust=False)  # the outline seen from above
    return _Model(points=pts, normals=nrm, z_min_mm=float(v[:, 2].min()),
                  height_mm=float(v[:, 2].max() - v[:, 2].min()), footprint_mm=ext,
                  axis_deg=axis_deg, centre_xy_mm=centre, elongated=ext[0] > 1.15 * ext[1],
                  symmetry_deg=_yaw_symmetry_deg(om, pts, centre), tree=cKDTree(pts))


def _yaw_symmetry_deg(o3d_mesh, points: np.ndarray, centre_xy: np.ndarray) -> float:
    """Smallest turn about the vertical through the footprint centre that maps the mesh onto itself."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d_mesh))
    sub = points[:: max(1, len(points) // 3000)]

    def maps_onto_itself(angle_deg: float) -> bool:
        a = np.deg2rad(angle_deg)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        p = sub.copy()
        p[:, :2] = (p[:, :2] - centre_xy) @ R.T + centre_xy
        d = scene.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy()
        return float(d.max()) < _SYMMETRY_TOL_MM

    if maps_onto_itself(37.0) and maps_onto_itself(90.0):
        return 0.0
    for angle in (90.0, 120.0, 180.0):
        if maps_onto_itself(angle):
            return angle
    return 360.0


def model_info(mesh, n_points: int = 6000) -> _Model:
    """The model's sampled points, size and symmetry (cached per mesh content)."""
    v = np.asarray(getattr(mesh, "vertices", None), dtype=float)
    f = np.asarray(getattr(mesh, "faces", None))
    if v.ndim != 2 or v.shape[1:] != (3,) or f.ndim != 2 or len(f) == 0:
        raise TacpatError("a model must be a triangle mesh (trimesh.Trimesh) in mm")
    key = _mesh_key(mesh)
    _MESHES[key] = mesh
    info = _model_cached(key, int(n_points))
    _MESHES.pop(key, None)
    return info


def _ransac_plane(points: np.ndarray, distance_mm: float, iterations: int = _PLANE_ITERATIONS,
                  seed: int = 0) -> tuple[np.ndarray, int]:
    """The plane (unit normal n, offset d: n . p + d = 0) through 3 of ``points`` that has the most
    points within ``distance_mm``, and that count; the draws come from ``seed`` alone.

    (Open3D 0.20's ``segment_plane`` with ``o3d.utility.random.seed(0)`` returned a different
    plane for the same points in about one call of five: its worker threads share the sampler.
    The table plane then moved the part poses by up to 0.014 mm and, through the grasps, made a
    ``tacpat experiment pack`` run differ from the same run before it.)
    """
    rng = np.random.default_rng(seed)
    best_count, best = -1, (np.array([0.0, 0.0, 1.0]), 0.0)
    picks = rng.integers(0, len(points), size=(iterations, 3))
    for i, j, k in picks:
        n = np.cross(points[j] - points[i], points[k] - points[i])
        norm = float(np.linalg.norm(n))
        if norm < 1e-9:
            continue                      # collinear (or repeated) points: no plane
        n /= norm
        d = -float(n @ points[i])
        count = int(np.count_nonzero(np.abs(points @ n + d) < distance_mm))
        if count > best_count:
            best_count, best = count, (n, d)
    return np.append(*best), max(best_count, 0)


def _plane_frame(points: np.ndarray, camera_pos: np.ndarray) -> np.ndarray:
    """T_base_table from the table's points: least-squares plane, z its normal towards the camera,
    origin below the camera."""
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[2]
    if np.dot(camera_pos - c, n) < 0:
        n = -n
    origin = camera_pos - np.dot(camera_pos - c, n) * n
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - n[1] * n
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(n, x), n])
    T[:3, 3] = origin
    return T


def _upright(T_table_part: np.ndarray, model: _Model) -> np.ndarray:
    """The nearest upright pose: yaw about the table normal only, the base face on the table."""
    R = T_table_part[:3, :3]
    yaw = np.arctan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])  # the rotation about z closest to R
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:2, 3] = T_table_part[:2, 3]
    T[2, 3] = -model.z_min_mm
    return T


def _icp_upright(src: np.ndarray, model: _Model, T: np.ndarray, d_mm: float,
                 max_iteration: int) -> np.ndarray:
    """ICP over the upright poses only: x, y and yaw about the table normal.

    Each iteration pairs every cluster point (table frame) with its nearest model point within
    ``d_mm`` and solves the linearised least squares (point-to-plane plus horizontal
    point-to-point residuals) for a small turn about z and a shift in x, y, with Tukey weights
    from the point-to-plane distance (k = ``d_mm``). The base stays on the table. (Open3D's 6-DoF
    ICP projected back onto the upright poses converged to tilted optima whose projection was
    off by degrees in yaw: see docs/camera.md.)
    """
    tree = model.tree
    for _ in range(max_iteration):
        T_inv = np.linalg.inv(T)
        p_part = src @ T_inv[:3, :3].T + T_inv[:3, 3]
        dist, j = tree.query(p_part, distance_upper_bound=d_mm)
        ok = np.isfinite(dist)
        if ok.sum() < 10:
            break
        s = src[ok]
        q = model.points[j[ok]] @ T[:3, :3].T + T[:3, 3]
        n = model.normals[j[ok]] @ T[:3, :3].T
        r = np.einsum("ij,ij->i", n, s - q)
        w = np.where(np.abs(r) < d_mm, (1 - (r / d_mm) ** 2) ** 2, 0.0)
        # Moving the cluster by a turn a about z and a shift (tx, ty): r' = r + J (a, tx, ty).
        # Point-to-plane rows (walls fix x, y, yaw) plus the horizontal point-to-point rows: a
        # part right below the camera shows no walls (grazing), only its top face, whose outline
        # point-to-plane cannot see.
        J = np.column_stack([n[:, 0] * -s[:, 1] + n[:, 1] * s[:, 0], n[:, 0], n[:, 1]])
        dx, dy = s[:, 0] - q[:, 0], s[:, 1] - q[:, 1]
        one, zero = np.ones_like(dx), np.zeros_like(dx)
        J = np.vstack([J, np.column_stack([-s[:, 1], one, zero]), np.column_stack([s[:, 0], zero, one])])
        r = np.concatenate([r, dx, dy])
        w = np.concatenate([w, w, w])
        A = (J * w[:, None]).T @ J + 1e-9 * np.eye(3)
        a, tx, ty = np.linalg.solve(A, -(J * w[:, None]).T @ r)
        D = np.eye(4)
        D[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        D[:2, 3] = (tx, ty)
        T = _upright(np.linalg.inv(D) @ T, model)   # the model moves by the inverse
        if abs(a) < 1e-6 and np.hypot(tx, ty) < 1e-4:
            break
    return T


def _fit(src: np.ndarray, model: _Model, T: np.ndarray, d_mm: float) -> tuple[float, float]:
    """Fitness (share of cluster points within d_mm of the model) and their RMS distance, mm."""
    T_inv = np.linalg.inv(T)
    dist, _ = model.tree.query(src @ T_inv[:3, :3].T + T_inv[:3, 3], distance_upper_bound=d_mm)
    ok = np.isfinite(dist)
    return float(ok.mean()), float(np.sqrt(np.mean(dist[ok] ** 2))) if ok.any() else np.inf


def _candidates(cluster_table: np.ndarray, model: _Model, cfg) -> list[np.ndarray]:
    """Initial upright poses: footprint centre and principal axis, turned as the footprint allows."""
    centre, axis_deg, _ = _footprint(cluster_table[:, :2], robust=True)
    step = 180.0 if model.elongated else cfg.yaw_step_deg
    span = model.symmetry_deg if model.symmetry_deg > 0 else step  # round: one yaw is as good as any
    yaws = list(axis_deg - model.axis_deg + np.arange(0.0, span - 1e-9, step))
    out = []
    for yaw_deg in yaws:
        a = np.deg2rad(yaw_deg)
        R2 = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        T = np.eye(4)
        T[:2, :2] = R2
        T[:2, 3] = centre - R2 @ model.centre_xy_mm
        T[2, 3] = -model.z_min_mm
        out.append(T)
    return out


def _match(cluster_table: np.ndarray, models: dict[str, _Model], cfg):
    """Best (name, T_table_part, fitness, rmse_mm) among the size-compatible models, or None.

    Every initial pose of every model gets a coarse ICP on the voxel-thinned cluster; the two
    best coarse results are refined on the whole cluster.
    """
    import open3d as o3d

    d_final = cfg.icp_max_distance_mm
    coarse_src = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cluster_table))
                            .voxel_down_sample(_COARSE_VOXEL_MM).points)
    coarse = []
    for name, m in models.items():
        for T0 in _candidates(cluster_table, m, cfg):
            T = _icp_upright(coarse_src, m, T0, 2.5 * d_final, 10)
            T = _icp_upright(coarse_src, m, T, d_final, 10)
            fit, rmse = _fit(coarse_src, m, T, d_final)
            coarse.append((fit, -rmse, name, T))
    best = None
    for _, _, name, T in sorted(coarse, key=lambda c: (c[0], c[1]), reverse=True)[:_REFINED]:
        m = models[name]
        T = _icp_upright(cluster_table, m, T, d_final, _REFINE_ITERATIONS)
        fit, rmse = _fit(cluster_table, m, T, d_final)
        if best is None or (fit, -rmse) > (best[2], -best[3]):
            best = (name, T, fit, rmse)
    return best


def detect_parts(image: DepthImage, models: dict[str, object], cfg) -> list[Detection]:
    """Every part on the table in ``image``, matched to one of ``models`` (name -> mesh in mm).

    ``cfg`` is ``cell.camera`` (its ``detect`` section is used). Returns the detections with
    fitness >= ``detect.min_fitness``, largest cluster first. A cluster that matches no model by
    size is left out (it is not one of the job's parts).
    """
    import open3d as o3d

    if not isinstance(image, DepthImage):
        raise TacpatError(f"detect_parts needs a DepthImage, got {type(image).__name__}")
    if not models:
        raise TacpatError("detect_parts needs at least one model (name -> mesh)")
    dc = cfg.detect
    infos = {name: model_info(mesh, dc.model_points) for name, mesh in models.items()}
    pts_cam, pix = image.points_camera_mm(dc.stride_px)
    if len(pts_cam) < 3 * dc.min_cluster_points:
        return []
    T_bc = np.asarray(image.T_base_camera, dtype=float)
    pts = pts_cam @ T_bc[:3, :3].T + T_bc[:3, 3]

    sub = pts[::_PLANE_SUBSAMPLE]
    plane, sub_inliers = _ransac_plane(sub, dc.plane_distance_mm)
    if sub_inliers < 0.2 * len(sub):
        return []  # no table in view
    normal = np.asarray(plane[:3])
    on_plane = np.abs(pts @ normal + plane[3]) < dc.plane_distance_mm * np.linalg.norm(normal)
    T_base_table = _plane_frame(pts[on_plane], T_bc[:3, 3])
    T_table_base = np.linalg.inv(T_base_table)
    pts_t = pts @ T_table_base[:3, :3].T + T_table_base[:3, 3]
    # The frame's own depth noise, measured on the table (robust std of the heights near it): the
    # ICP's correspondence distance must not be tighter than the noise, or a noisier camera loses
    # its parts to a low fitness.
    near = np.abs(pts_t[:, 2]) < 3 * dc.plane_distance_mm
    table_std_mm = 1.4826 * float(np.median(np.abs(pts_t[near, 2]))) if near.any() else 0.0
    dc = dc.model_copy(update={"icp_max_distance_mm": max(dc.icp_max_distance_mm, 2.0 * table_std_mm)})

    max_h = max(m.height_mm for m in infos.values()) + 3 * dc.max_size_error_mm
    idx = np.nonzero((pts_t[:, 2] > dc.min_height_mm) & (pts_t[:, 2] < max_h))[0]
    if len(idx) < dc.min_cluster_points:
        return []
    # Cluster the footprints (points dropped onto the table): parts stand apart on the table, while
    # one part's own surfaces can be far apart in height (a stair's treads with the risers hidden).
    # Table noise reaching above min_height_mm is speckle: isolated pixels in the image, whereas a
    # part's top and walls are solid regions. A morphological opening of the part-pixel mask keeps
    # every pixel of a k x k block of part pixels and drops the rest (image-space filtering, as a
    # depth camera's own post-processing does; a 3D radius filter would strip the sparse walls).
    k = dc.speckle_open_px
    if k > 1:
        import cv2

        h, w = -(-image.depth_mm.shape[0] // dc.stride_px), -(-image.depth_mm.shape[1] // dc.stride_px)
        rows, cols = pix[idx, 0] // dc.stride_px, pix[idx, 1] // dc.stride_px
        mask = np.zeros((h, w), np.uint8)
        mask[rows, cols] = 1
        opened = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((k, k), np.uint8))
        idx = idx[opened[rows, cols] > 0]
        if len(idx) < dc.min_cluster_points:
            return []
    flat = pts_t[idx].copy()
    flat[:, 2] = 0.0
    part_pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(flat))
    labels = np.asarray(part_pcd.cluster_dbscan(eps=dc.cluster_eps_mm, min_points=dc.cluster_min_points))
    clusters = [np.nonzero(labels == k)[0] for k in range(labels.max() + 1)] if labels.size else []
    detections = []
    for members in sorted(clusters, key=len, reverse=True):
        if len(members) < dc.min_cluster_points:
            continue
        cl = pts_t[idx[members]]
        height = float(np.percentile(cl[:, 2], 90))  # top faces dominate; robust to noise
        _, _, ext = _footprint(cl[:, :2], robust=True)
        scored = []
        for name, m in infos.items():
            err = max(abs(height - m.height_mm), abs(ext[0] - m.footprint_mm[0]),
                      abs(ext[1] - m.footprint_mm[1]))
            if err <= dc.max_size_error_mm:
                scored.append((err, name))
        if not scored:
            continue
        best = _match(cl, {name: infos[name] for _, name in sorted(scored)[:3]}, dc)
        if best is None or best[2] < dc.min_fitness:
            continue
        name, T_table_part, fit, rmse = best
        truth_name = None
        if image.truth is not None:  # evaluation only: which simulated part these pixels saw
            v, u = pix[idx[members]].T
            lab = image.truth.labels[v, u]
            lab = lab[lab >= 0]
            if lab.size:
                truth_name = image.truth.names[int(np.bincount(lab).argmax())]
        detections.append(Detection(model=name, T_base_part=T_base_table @ T_table_part,
                                    fitness=fit, rmse_mm=rmse, n_points=len(members),
                                    truth_name=truth_name,
                                    yaw_symmetry_deg=infos[name].symmetry_deg))
    return detections
