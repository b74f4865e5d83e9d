"""Registration: the pattern's pose in the sensor frame from the imprint point cloud (paper §III-A).

Source: the identified pattern's point cloud from the library (pattern frame, mm). Target: the
frame's indentation point cloud cropped by the imprint mask (sensor frame, mm). The transform that
moves the source onto the target is ``T_sensor_pattern``; its in-plane part is the pose
(x_mm, y_mm, theta_deg) of the pattern in the sensor frame.

Both clouds are projected on the gel plane (z = 0) before registering: the gel inside the recess
does not reach the recess floor (that is why the pattern shows), so the depths of source and target
do not correspond, while their outlines do. The in-plane pose is what the cell needs. Both are
thinned on a ``voxel_mm`` grid so every method sees the same, evenly spread points.

Methods: ``filterreg`` (probreg's FilterReg, the paper's choice, point-to-point), ``icp_point``
(Open3D point-to-point ICP) and ``icp_generalized`` (Open3D generalized ICP). Open3D's point-to-plane
ICP is not offered: in the projected clouds every normal is +z, which constrains nothing in-plane.
Fitness and RMSE are computed the same way for every method (see :func:`fit_quality`).

``contour`` (ours, not in the paper) registers outlines instead of filled regions: the pattern's
outline (triangle edges not shared by two triangles, sampled every 0.04 mm, with outward normals)
against the imprint's sub-pixel outline (marching squares on the segmentation's boundary field),
by point-to-line 2D ICP that also fits how far the imprint's outline lies outside the pattern's
(:func:`register_contour`). Interior points carry no information about the pose; the outline does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.spatial import cKDTree

from tacpat.coordinates import T_from_pose_2d, px_from_mm, rotation_2d
from tacpat.errors import TacpatError

METHODS = ("filterreg", "icp_point", "icp_generalized", "contour")


@dataclass(frozen=True)
class Registration:
    """A registered pose of the pattern in the sensor frame.

    Attributes
    ----------
    T_sensor_pattern : (4, 4) float, mm
    x_mm, y_mm, theta_deg : the in-plane pose (pattern origin and rotation)
    fitness : share of (visible) source points with a target point within ``inlier_mm``
    rmse_mm : RMS distance of those inliers
    method : which method produced it
    outline_offset_mm : ``contour`` only: how far the imprint's outline lies outside the pattern's
        (fitted with the pose), mm
    """

    T_sensor_pattern: np.ndarray
    x_mm: float
    y_mm: float
    theta_deg: float
    fitness: float
    rmse_mm: float
    method: str
    outline_offset_mm: float = 0.0


def thin_planar(points_mm: np.ndarray, voxel_mm: float) -> np.ndarray:
    """(M, 3) points projected on z = 0 and thinned to one mean point per ``voxel_mm`` square cell."""
    xy = np.asarray(points_mm, float)[:, :2]
    if len(xy) == 0:
        return np.zeros((0, 3))
    cells = np.floor(xy / voxel_mm).astype(np.int64)
    _, inv, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    sums = np.zeros((counts.size, 2))
    np.add.at(sums, inv, xy)
    return np.column_stack([sums / counts[:, None], np.zeros(counts.size)])


def pose_from_T(T: np.ndarray) -> tuple[float, float, float]:
    """(x_mm, y_mm, theta_deg) of a 4x4 transform that is (close to) a rotation about z."""
    return float(T[0, 3]), float(T[1, 3]), float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))


def fit_quality(source_sensor_mm: np.ndarray, target_mm: np.ndarray, inlier_mm: float,
                grid: NearestGrid | None = None) -> tuple[float, float]:
    """(fitness, rmse_mm): share of source points within ``inlier_mm`` of the target, and their RMS.

    ``grid``: the target's :class:`NearestGrid` if the caller has one (any cell size answers the same).
    """
    if len(source_sensor_mm) == 0 or len(target_mm) == 0:
        return 0.0, float("nan")
    grid = grid if grid is not None else NearestGrid(target_mm, inlier_mm)
    d, _ = grid.query(source_sensor_mm[:, :2], inlier_mm)
    ok = np.isfinite(d)
    if not ok.any():
        return 0.0, float("nan")
    return float(ok.mean()), float(np.sqrt(np.mean(d[ok] ** 2)))


def register(source_pattern_mm: np.ndarray, target_sensor_mm: np.ndarray, init_pose: tuple[float, float, float],
             method: str = "filterreg", voxel_mm: float = 0.1, visible=None,
             max_iterations: int = 50) -> Registration:
    """Register the pattern's point cloud onto the imprint point cloud.

    Parameters
    ----------
    source_pattern_mm : (M, 3) pattern point cloud in the pattern frame, mm
    target_sensor_mm : (K, 3) imprint point cloud in the sensor frame, mm
    init_pose : (x_mm, y_mm, theta_deg) initial pose of the pattern in the sensor frame
    method : one of :data:`METHODS`
    voxel_mm : thinning grid (and scale of the FilterReg kernel / ICP search radius)
    visible : optional callable (N, 2) sensor mm -> (N,) bool; source points the sensor could not
        see (outside the image or the contact) are left out, so a pattern partly outside the view
        is not pulled towards the visible part
    max_iterations : iteration cap of every method
    """
    if method not in METHODS:
        raise TacpatError(f"unknown registration method {method!r}; choose from {list(METHODS)}")
    T_init = T_from_pose_2d(*init_pose)
    src = thin_planar(source_pattern_mm, voxel_mm)
    tgt = thin_planar(target_sensor_mm, voxel_mm)
    if len(tgt) < 3 or len(src) < 3:
        raise TacpatError("registration needs at least 3 points in the imprint and the pattern cloud")
    src_s = src @ T_init[:3, :3].T + T_init[:3, 3]
    if visible is not None:
        keep = visible(src_s[:, :2])
        if keep.sum() >= 3:
            src_s = src_s[keep]
    if method == "filterreg":
        T_delta = _filterreg(src_s, tgt, voxel_mm, max_iterations)
    else:
        T_delta = _icp(src_s, tgt, voxel_mm, method, max_iterations)
    # Keep the motion in the plane: projected clouds can only drift out of it numerically.
    x, y, theta = pose_from_T(T_delta @ T_init)
    T = T_from_pose_2d(x, y, theta)
    posed = src_s @ T_delta[:3, :3].T + T_delta[:3, 3]
    fitness, rmse = fit_quality(posed, tgt, 1.5 * voxel_mm)
    return Registration(T, x, y, theta, fitness, rmse, method)


def _filterreg(src: np.ndarray, tgt: np.ndarray, voxel_mm: float, max_iterations: int) -> np.ndarray:
    from probreg import filterreg

    # sigma^2 of the Gaussian filter: start at a few voxels (the IoU alignment is already close),
    # let EM shrink it, floor at half a voxel: below, differently sampled clouds lock onto their
    # sampling grids (measured on a known shift: 0.05 mm error at a quarter voxel, 0.01 at a half).
    res = filterreg.registration_filterreg(src, tgt, sigma2=(2.0 * voxel_mm) ** 2, update_sigma2=True,
                                           maxiter=max_iterations, tol=1e-6,
                                           min_sigma2=(0.5 * voxel_mm) ** 2)
    T = np.eye(4)
    T[:3, :3] = res.transformation.rot
    T[:3, 3] = res.transformation.t
    return T


def _icp(src: np.ndarray, tgt: np.ndarray, voxel_mm: float, method: str, max_iterations: int) -> np.ndarray:
    import open3d as o3d

    reg = o3d.pipelines.registration
    ps, pt = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    ps.points, pt.points = o3d.utility.Vector3dVector(src), o3d.utility.Vector3dVector(tgt)
    criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=max_iterations)
    if method == "icp_point":
        est = reg.TransformationEstimationPointToPoint()
    else:
        est = reg.TransformationEstimationForGeneralizedICP()
    res = (reg.registration_icp if method == "icp_point" else reg.registration_generalized_icp)(
        ps, pt, 3.0 * voxel_mm, np.eye(4), est, criteria)
    return np.asarray(res.transformation)


@dataclass(frozen=True)
class PatternOutline:
    """The outline of a pattern, sampled, in the pattern frame.

    Attributes
    ----------
    points_mm : (M, 2) float, points along the outline, mm
    normals : (M, 2) float, unit normals pointing out of the pattern
    corner_distance_mm : (M,) float, distance of each point from the nearest corner of the
        outline (a vertex where it turns, or where pieces touch), mm
    """

    points_mm: np.ndarray
    normals: np.ndarray
    corner_distance_mm: np.ndarray


def pattern_outline(triangles_mm: np.ndarray, step_mm: float = 0.04) -> PatternOutline:
    """The outline of a union of edge-to-edge triangles: points every ``step_mm``, normals, corners.

    An edge shared by two triangles is interior; the others form the outline (the library's
    triangles come from one triangulation, so shared edges coincide exactly). Each outline edge
    belongs to one triangle, whose third vertex tells the inside.
    """
    tris = np.asarray(triangles_mm, float)
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    third = np.concatenate([tris[:, 2], tris[:, 0], tris[:, 1]])
    a, b = np.round(edges[:, 0], 6), np.round(edges[:, 1], 6)
    swap = (a[:, 0] > b[:, 0]) | ((a[:, 0] == b[:, 0]) & (a[:, 1] > b[:, 1]))
    key = np.where(swap[:, None], np.hstack([b, a]), np.hstack([a, b]))  # endpoint order fixed
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    outer = counts[inv.ravel()] == 1
    # every outline edge at once (one triangle's edge each; ~2 ms a pattern as a Python loop)
    start, vec, third = edges[outer, 0], edges[outer, 1] - edges[outer, 0], third[outer]
    length = np.linalg.norm(vec, axis=1)
    d = vec / length[:, None]
    n = np.column_stack([d[:, 1], -d[:, 0]])
    n[np.einsum("ij,ij->i", n, third - start) > 0] *= -1  # the triangle lies on the other side
    per_edge = np.maximum(1, np.ceil(length / step_mm).astype(int))  # points a + j / per_edge (b - a), j < per_edge
    edge = np.repeat(np.arange(len(start)), per_edge)
    j = np.arange(edge.size) - np.repeat(np.cumsum(per_edge) - per_edge, per_edge)
    points = start[edge] + (j / per_edge[edge])[:, None] * vec[edge]
    # A vertex where the outline goes straight on (two collinear outline edges) is no corner.
    ends = np.concatenate([a[outer], b[outer]]) + 0.0  # the rounded endpoints; + 0.0: no -0.0 keys
    away = np.concatenate([d, -d])  # the outline's directions leaving each end
    verts, which, n_dirs = np.unique(ends, axis=0, return_inverse=True, return_counts=True)
    which = which.ravel()
    order = np.argsort(which, kind="stable")
    first = np.cumsum(n_dirs) - n_dirs
    pair = n_dirs == 2
    straight = np.zeros(len(verts), bool)
    straight[pair] = np.einsum("ij,ij->i", away[order[first[pair]]], away[order[first[pair] + 1]]) < -0.9999
    corners = verts[~straight]
    corner_d = cKDTree(corners).query(points)[0] if len(corners) else np.full(len(points), np.inf)
    return PatternOutline(points, n[edge], corner_d)


def pattern_outline_mm(triangles_mm: np.ndarray, step_mm: float = 0.04) -> np.ndarray:
    """(M, 2) points along the outline of a union of edge-to-edge triangles (:func:`pattern_outline`)."""
    return pattern_outline(triangles_mm, step_mm).points_mm


class NearestGrid:
    """Nearest of a fixed 2-D point set within a distance bound: :meth:`scipy.spatial.cKDTree.query`
    with ``distance_upper_bound``, for the contour ICP's many small queries.

    The points are binned on a square grid of ``cell_mm``; a query looks at the cells its bound
    reaches and compares squared distances with the squared bound, strictly, as cKDTree does, so
    distances and neighbours are cKDTree's (ties between distinct points at equal distance, which
    sub-pixel contours do not have, go to the lower index; tested). Compiled (Numba): a cKDTree
    query cost ~70 us a call plus ~0.6 us a point here, most of a registration step.
    """

    def __init__(self, points_mm: np.ndarray, cell_mm: float):
        pts = np.asarray(points_mm, float)[:, :2]
        if len(pts) == 0 or not cell_mm > 0:
            raise TacpatError("NearestGrid needs at least one point and a cell size > 0")
        self.n = len(pts)
        self.cell_mm = float(cell_mm)
        self.origin = tuple(float(c) for c in pts.min(axis=0))
        ij = np.floor((pts - self.origin) / self.cell_mm).astype(np.int64)
        self.shape = (int(ij[:, 1].max()) + 1, int(ij[:, 0].max()) + 1)  # (rows, columns)
        cell = ij[:, 1] * self.shape[1] + ij[:, 0]
        self.order = np.argsort(cell, kind="stable")
        self.sorted_x = np.ascontiguousarray(pts[self.order, 0])
        self.sorted_y = np.ascontiguousarray(pts[self.order, 1])
        self.cell_start = np.searchsorted(cell[self.order], np.arange(self.shape[0] * self.shape[1] + 1))

    def query(self, points_mm: np.ndarray, distance_upper_bound: float) -> tuple[np.ndarray, np.ndarray]:
        """(distances, indices) of the nearest point to each query point closer than the bound;
        ``inf`` and ``n`` where there is none (cKDTree's convention)."""
        q = np.asarray(points_mm, float)
        # |dx| < bound <= m cells: the cell columns differ by at most m
        rings = max(1, int(np.ceil(distance_upper_bound / self.cell_mm)))
        return _grid_nearest(np.ascontiguousarray(q[:, 0]), np.ascontiguousarray(q[:, 1]), self.sorted_x,
                             self.sorted_y, self.order, self.cell_start, self.origin[0], self.origin[1],
                             self.cell_mm, self.shape[0], self.shape[1], rings,
                             float(distance_upper_bound) ** 2)


@numba.njit(cache=True, nogil=True)
def _grid_nearest(qx, qy, tx, ty, order, cell_start, x0, y0, cell_mm, n_rows, n_cols, rings, bound_sq):
    n = qx.size
    dist = np.full(n, np.inf)
    index = np.full(n, order.size, np.int64)
    for p in range(n):
        ci = int(np.floor((qx[p] - x0) / cell_mm))
        cj = int(np.floor((qy[p] - y0) / cell_mm))
        best, best_j = bound_sq, -1
        for row in range(max(cj - rings, 0), min(cj + rings, n_rows - 1) + 1):
            for col in range(max(ci - rings, 0), min(ci + rings, n_cols - 1) + 1):
                c = row * n_cols + col
                for t in range(cell_start[c], cell_start[c + 1]):
                    dx = qx[p] - tx[t]
                    dy = qy[p] - ty[t]
                    d2 = dx * dx + dy * dy
                    if d2 < best or (d2 == best and best_j >= 0 and order[t] < best_j):
                        best, best_j = d2, order[t]
        if best_j >= 0:
            dist[p] = np.sqrt(best)
            index[p] = best_j
    return dist, index


@dataclass(frozen=True)
class SensingWindow:
    """Where the sensor sees: the (H, W) bool sensing window of a frame and its pixel pitch.

    Called on (N, 2) sensor-frame points (mm) it says which fall on a seen pixel (the nearest pixel
    centre, :mod:`tacpat.coordinates`' convention); :func:`register_contour` reads its fields in
    its compiled loop.
    """

    window: np.ndarray
    mm_per_px: float

    def __call__(self, xy_mm: np.ndarray) -> np.ndarray:
        h, w = self.window.shape
        uv = np.round(px_from_mm(xy_mm, (h, w), self.mm_per_px)).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        out = np.zeros(len(xy_mm), bool)
        out[inside] = self.window[uv[inside, 1], uv[inside, 0]]
        return out


def register_contour(outline: PatternOutline, contour_sensor_mm: np.ndarray, init_pose: tuple[float, float, float],
                     visible: SensingWindow | None = None, max_iterations: int = 40, max_distance_mm: float = 0.3,
                     final_distance_mm: float = 0.1, corner_trim_mm: float = 0.15,
                     fit_offset: bool = True) -> Registration:
    """2D ICP of the pattern outline onto the imprint's sub-pixel outline (see the module docstring).

    Each step minimises the distances, along the pattern outline's normals, from the posed outline
    grown by ``offset_mm`` to the nearest imprint outline points (Gauss-Newton in x, y, theta and
    the offset). Why the offset: the imprint's outline is a level of the relief between face and
    floor, and how far that level lies outside the pattern's wall depends on the wall's slope in
    the reconstruction (press depth, recess fill, blur, tilt): measured 0.03 mm on default frames,
    0.05 at a 1 mm press, 0.1 with a recess fill of 0.3 or 0.9. Fitting the outline itself to such
    a grown contour is biased wherever the contour is not seen all around (and correspondences are
    cut at ``final_distance_mm``, so with a 0.1 mm offset half of them went, unevenly: 0.13 mm /
    up to 4 deg off). The offset is the same all around, so it does not trade against the pose.
    Outline points within ``corner_trim_mm`` of a corner are left out: the gel rounds corners
    (measured: the imprint lies 0.02-0.03 mm inside the corner's two edges there, twice as
    scattered).

    The steps run compiled (:func:`_contour_icp`; a NumPy transcription in
    tests/test_perception_register.py gives the same poses): as NumPy calls they cost ~1.5 ms a
    frame, mostly per-call overhead on a few hundred points.

    Parameters
    ----------
    outline : the pattern's outline (:func:`pattern_outline`), pattern frame
    contour_sensor_mm : (K, 2) imprint outline points, sensor frame, mm
    init_pose : (x_mm, y_mm, theta_deg) initial pose
    visible : optional :class:`SensingWindow`; outline points the sensor cannot see are left out
    fit_offset : fit the outline's offset (False: the imprint outline is taken as the pattern's)
    """
    if not isinstance(outline, PatternOutline):
        raise TacpatError("register_contour needs the pattern's outline with normals; build it with "
                          "tacpat.perception.register.pattern_outline(triangles_mm)")
    if visible is not None and not isinstance(visible, SensingWindow):
        raise TacpatError("register_contour's visible must be a SensingWindow(window, mm_per_px), "
                          f"not {type(visible).__name__}")
    tgt = np.asarray(contour_sensor_mm, float)
    use = outline.corner_distance_mm > corner_trim_mm
    if use.sum() < 6:  # a pattern all corners: keep every point rather than none
        use = np.ones(len(outline.points_mm), bool)
    src, src_n = outline.points_mm[use], outline.normals[use]
    if len(src) < 6 or len(tgt) < 3:
        raise TacpatError("contour registration needs at least 6 outline and 3 imprint outline points")
    tree = NearestGrid(tgt, max_distance_mm)
    window = np.zeros((0, 0), np.bool_) if visible is None else np.ascontiguousarray(visible.window, np.bool_)
    mm_per_px = 1.0 if visible is None else float(visible.mm_per_px)
    x, y, theta, offset = _contour_icp(
        np.ascontiguousarray(src[:, 0]), np.ascontiguousarray(src[:, 1]), np.ascontiguousarray(src_n[:, 0]),
        np.ascontiguousarray(src_n[:, 1]), np.ascontiguousarray(tgt[:, 0]), np.ascontiguousarray(tgt[:, 1]),
        tree.sorted_x, tree.sorted_y, tree.order, tree.cell_start,
        tree.origin[0], tree.origin[1], tree.cell_mm, tree.shape[0], tree.shape[1],
        float(init_pose[0]), float(init_pose[1]), float(init_pose[2]), int(max_iterations),
        float(max_distance_mm), float(final_distance_mm), bool(fit_offset), window, mm_per_px)
    rot = rotation_2d(theta)
    posed, n = src @ rot.T + (x, y), src_n @ rot.T
    grown = posed + offset * n
    if visible is not None:
        grown = grown[visible(posed)]
    fitness, rmse = fit_quality(grown, tgt, 0.1, grid=tree)  # the steps' grid, not a second one
    return Registration(T_from_pose_2d(x, y, theta), x, y, theta, fitness, rmse, "contour", offset)


@numba.njit(cache=True, nogil=True)
def _contour_icp(sx, sy, snx, sny, qx, qy, tx, ty, order, cell_start, x0, y0, cell_mm, n_rows, n_cols,
                 x, y, theta, max_iterations, max_distance_mm, final_distance_mm, fit_offset, window,
                 mm_per_px):
    """The steps of :func:`register_contour`: (x, y, theta, offset) after them.

    ``qx, qy``: the imprint's outline points; ``tx ... n_cols``: their :class:`NearestGrid`, which
    gives the nearest of them to each grown outline point within the step's reach. ``window``
    (H, W) bool, or (0, 0) when every point is visible.
    """
    n = sx.size
    k = 4 if fit_offset else 3
    h, w = window.shape
    cu, cv = (w - 1) / 2.0, (h - 1) / 2.0
    offset = 0.0
    px, py = np.empty(n), np.empty(n)
    nx, ny = np.empty(n), np.empty(n)
    gx, gy = np.empty(n), np.empty(n)
    keep = np.ones(n, np.bool_)
    for it in range(max_iterations):
        t = np.radians(theta)
        c, s = np.cos(t), np.sin(t)
        for i in range(n):
            px[i] = sx[i] * c - sy[i] * s + x
            py[i] = sx[i] * s + sy[i] * c + y
            nx[i] = snx[i] * c - sny[i] * s
            ny[i] = snx[i] * s + sny[i] * c
            gx[i] = px[i] + offset * nx[i]
            gy[i] = py[i] + offset * ny[i]
            if h > 0:
                u = np.rint(px[i] / mm_per_px + cu)
                v = np.rint(py[i] / mm_per_px + cv)
                keep[i] = 0 <= u < w and 0 <= v < h and window[int(v), int(u)]
        # After the first steps only close correspondences: an outline piece the gel barely shows
        # (a small, shallow imprint) sits inside its true place and would pull the pose.
        reach = max_distance_mm if it < 5 else final_distance_mm
        rings = max(1, int(np.ceil(reach / cell_mm)))
        d, j = _grid_nearest(gx, gy, tx, ty, order, cell_start, x0, y0, cell_mm, n_rows, n_cols, rings,
                             reach * reach)
        ata = np.zeros((k, k))
        atb = np.zeros(k)
        a = np.ones(k)
        used = 0
        for i in range(n):
            if not keep[i] or not np.isfinite(d[i]):
                continue
            used += 1
            # residual n.(p + offset n - q); d/dtheta of p = J rel with J = [[0, -1], [1, 0]] (per radian)
            relx, rely = px[i] - x, py[i] - y
            a[0], a[1], a[2] = nx[i], ny[i], ny[i] * relx - nx[i] * rely
            b = -(nx[i] * (px[i] - qx[j[i]]) + ny[i] * (py[i] - qy[j[i]]) + offset)
            for r in range(k):
                atb[r] += a[r] * b
                for q in range(k):
                    ata[r, q] += a[r] * a[q]
        if used < 6:
            break
        for r in range(k):
            ata[r, r] += 1e-12
        sol = _solve_small(ata, atb)  # normal equations
        dx, dy, dth = sol[0], sol[1], sol[2]
        if fit_offset:
            offset += sol[3]
        x, y, theta = x + dx, y + dy, theta + np.degrees(dth)
        if it >= 5 and abs(dth) < 1e-5 and np.hypot(dx, dy) < 1e-4:  # 0.0006 deg, 0.1 um: converged
            break
    return x, y, theta, offset


@numba.njit(cache=True, nogil=True)
def _solve_small(a, b):
    """x with a x = b for a small square ``a`` (Gaussian elimination, partial pivoting; in place).

    Written out rather than ``np.linalg.solve``: Numba's LAPACK binding took ~6 s to compile on
    first use and 0.5 s to load from its cache, for a 4 x 4 system.
    """
    n = b.size
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(a[r, c]) > abs(a[p, c]):
                p = r
        if p != c:
            for q in range(n):
                a[c, q], a[p, q] = a[p, q], a[c, q]
            b[c], b[p] = b[p], b[c]
        for r in range(c + 1, n):
            f = a[r, c] / a[c, c]
            for q in range(c, n):
                a[r, q] -= f * a[c, q]
            b[r] -= f * b[c]
    x = np.empty(n)
    for r in range(n - 1, -1, -1):
        acc = b[r]
        for q in range(r + 1, n):
            acc -= a[r, q] * x[q]
        x[r] = acc / a[r, r]
    return x
