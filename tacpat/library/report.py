"""The library report: dispersion, separability for IoU identification, and pictures.

Figures
    * size, status counts, delta(S) = min over all ordered pairs of d(P_i, P_j) (the paper's
      definition), and the pair that attains it;
    * the distribution of each pattern's nearest-neighbour d, nn_d(i) = min_j d(P_i, P_j) with
      P_i as the divisor (exact for every pattern: brute force up to 5000 patterns, above that a
      k-d tree over G = sign(H) ln|H| with exact d on the hits, see tacpat.library.build);
    * IoU separability (paper eq. 1 identifies by IoU loss of masks): the IoU loss 1 - |A^B|/|AvB|
      of every pair of masks aligned on their area centroids (screened at ``screen_mm_per_px``),
      then, for the ``n_refine`` closest pairs, the IoU loss at the sensor's resolution and the
      best IoU loss over small rotations (+-``max_rot_deg``) and shifts (+-``max_shift_mm``,
      exhaustive over whole pixels by FFT correlation). The best-aligned loss is what an
      identifier that also registers the imprint would see; small values mean the pair is hard
      to tell apart. Above ``max_iou_patterns`` patterns the pair screen uses a seeded random
      subset (the JSON says how many).

Outputs: the dict (also written as JSON), a contact sheet PNG (each pattern with its id under it)
and a PNG of the closest pairs side by side with their overlay. All files are written atomically.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
from scipy.signal import fftconvolve
from scipy.spatial import cKDTree

from tacpat.atomic import atomic_write_bytes
from tacpat.library.build import _g_coords
from tacpat.library.catalog import STATUSES, PatternLibrary
from tacpat.library.features import library_features
from tacpat.library.hu import dispersion_matrix
from tacpat.pattern import rasterize_mask

FEATURES_MAX = 5000     # readability features of at most this many patterns (seeded subset)

BRUTE_MAX = 5000


# ----------------------------------------------------------------------------- dispersion

def nearest_dispersion(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact nearest-neighbour dispersion of every pattern.

    Parameters
    ----------
    H : (n, 7) float array
        Log-Hu moments.

    Returns
    -------
    nn_d : (n,) float array
        min over j != i of d(P_i, P_j) (P_i is the divisor); inf for a library of one.
    nn_j : (n,) int array
        The row j attaining it (-1 for a library of one).
    """
    H = np.asarray(H, dtype=float)
    n = len(H)
    nn_d = np.full(n, np.inf)
    nn_j = np.full(n, -1, dtype=np.int64)
    if n < 2:
        return nn_d, nn_j
    if n <= BRUTE_MAX:
        for lo in range(0, n, 512):
            D = dispersion_matrix(H[lo:lo + 512], H)
            D[np.arange(D.shape[0]), np.arange(lo, lo + D.shape[0])] = np.inf
            nn_j[lo:lo + 512] = D.argmin(axis=1)
            nn_d[lo:lo + 512] = D.min(axis=1)
        return nn_d, nn_j
    # Exact without n^2 work. d(P_i, P_j) <= U needs every |H_mj - H_mi| <= U |H_mi|, i.e.
    # |ln|H_mj| - ln|H_mi|| <= -ln(1 - U): a Chebyshev ball in G = sign(H) ln|H|. U_i = the best d
    # among i's 16 nearest neighbours in G (L1) bounds nn_d(i); the ball of radius rho(U_i) then
    # holds every pattern that could beat it, and d is evaluated exactly on those.
    G = _g_coords(H)
    tree = cKDTree(G)
    k = min(17, n)
    _, knn = tree.query(G, k=k, p=1)
    for lo in range(0, n, 4096):
        rows = np.arange(lo, min(n, lo + 4096))
        cand = knn[rows]
        d = (np.abs(H[cand] - H[rows, None, :]) / np.abs(H[rows, None, :])).sum(-1)
        d[cand == rows[:, None]] = np.inf
        a = d.argmin(axis=1)
        nn_d[rows], nn_j[rows] = d[np.arange(len(rows)), a], cand[np.arange(len(rows)), a]
    bounded = nn_d < 0.99
    todo = np.nonzero(bounded)[0]
    for lo in range(0, len(todo), 2048):
        rows = todo[lo:lo + 2048]
        radius = -np.log1p(-nn_d[rows]) * (1 + 1e-9) + 1e-12
        hits = tree.query_ball_point(G[rows], r=radius, p=np.inf)
        lengths = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(rows))
        flat = np.fromiter((j for h in hits for j in h), dtype=np.int64, count=int(lengths.sum()))
        owner = np.repeat(rows, lengths)
        d = (np.abs(H[flat] - H[owner]) / np.abs(H[owner])).sum(-1)
        d[flat == owner] = np.inf
        order = np.lexsort((d, owner))                 # per owner, smallest d first
        first = order[np.r_[0, np.cumsum(lengths)[:-1]]]
        better = d[first] < nn_d[rows]
        nn_d[rows[better]], nn_j[rows[better]] = d[first][better], flat[first][better]
    for i in np.nonzero(~bounded)[0]:               # nearest neighbour >= 0.99 away: scan all
        d = np.abs(H - H[i]) @ (1.0 / np.abs(H[i]))
        d[i] = np.inf
        nn_j[i] = int(d.argmin())
        nn_d[i] = d[nn_j[i]]
    return nn_d, nn_j


# ----------------------------------------------------------------------------- IoU separability

def _masks(lib: PatternLibrary, rows: np.ndarray, mm_per_px: float, half_mm: float,
           theta_deg: float = 0.0) -> np.ndarray:
    side = int(np.ceil(2 * half_mm / mm_per_px)) | 1          # odd: the centroid is a pixel centre
    out = np.zeros((len(rows), side, side), dtype=bool)
    for k, r in enumerate(rows):
        tri = lib.patterns[int(r)].triangles_mm
        out[k] = rasterize_mask(tri, mm_per_px, (side, side), theta_deg=theta_deg)
    return out


def _extent_mm(lib: PatternLibrary) -> float:
    return max(float(np.abs(p.triangles_mm).max()) for p in lib.patterns)


def _best_aligned_iou_loss(a_tri: np.ndarray, b_tri: np.ndarray, mm_per_px: float, half_mm: float,
                           max_rot_deg: float, rot_step_deg: float, max_shift_mm: float):
    """Min IoU loss of B against A over rotations of B about its centroid and pixel shifts."""
    side = int(np.ceil(2 * half_mm / mm_per_px)) | 1
    A = rasterize_mask(a_tri, mm_per_px, (side, side)).astype(np.float32)
    area_a = A.sum()
    s = round(max_shift_mm / mm_per_px)
    c = side - 1                                               # zero shift in 'full' output
    best = (np.inf, 0.0, 0.0, 0.0)
    for th in np.arange(-max_rot_deg, max_rot_deg + 1e-9, rot_step_deg):
        B = rasterize_mask(b_tri, mm_per_px, (side, side), theta_deg=float(th)).astype(np.float32)
        inter = fftconvolve(A, B[::-1, ::-1], mode="full")[c - s:c + s + 1, c - s:c + s + 1]
        inter = np.round(inter)
        loss = 1.0 - inter / (area_a + B.sum() - inter)
        k = np.unravel_index(np.argmin(loss), loss.shape)
        if loss[k] < best[0]:
            # correlation index (row, col) = shift of B (v, u) that overlays it on A
            best = (float(loss[k]), float(th), (k[1] - s) * mm_per_px, (k[0] - s) * mm_per_px)
    return best


def iou_separability(lib: PatternLibrary, mm_per_px: float = 0.0634,
                     screen_mm_per_px: float = 0.1, n_refine: int = 100, n_keep: int = 20,
                     max_rot_deg: float = 3.0, rot_step_deg: float = 1.0,
                     max_shift_mm: float = 0.3, max_iou_patterns: int = 3000,
                     seed: int = 0) -> dict:
    """Closest pairs of the library by IoU loss of their masks (see the module docstring)."""
    n = len(lib)
    if n < 2:
        return {"pairs_screened": 0, "closest_centroid_aligned": [], "closest_best_aligned": []}
    rows = np.arange(n)
    if n > max_iou_patterns:
        rows = np.sort(np.random.default_rng(seed).choice(n, max_iou_patterns, replace=False))
    half = _extent_mm(lib) + max_shift_mm + 2 * screen_mm_per_px
    M = _masks(lib, rows, screen_mm_per_px, half).reshape(len(rows), -1).astype(np.float32)
    area = M.sum(axis=1)
    cand: list[tuple[float, int, int]] = []
    for lo in range(0, len(rows), 256):
        inter = M[lo:lo + 256] @ M.T
        loss = 1.0 - inter / (area[lo:lo + 256, None] + area[None, :] - inter)
        b = loss.shape[0]
        loss[np.arange(len(rows))[None, :] <= np.arange(lo, lo + b)[:, None]] = np.inf  # j > i
        flat = loss.ravel()
        k = min(n_refine, flat.size - 1)
        part = np.argpartition(flat, k)[:k + 1] if flat.size > n_refine else np.arange(flat.size)
        part = part[np.isfinite(flat[part])]
        ii, jj = np.divmod(part, len(rows))
        cand.extend(zip(flat[part].tolist(), (ii + lo).tolist(), jj.tolist()))
    cand.sort()
    cand = cand[:n_refine]
    half_fine = _extent_mm(lib) + max_shift_mm + 2 * mm_per_px
    centroid, aligned = [], []
    ids = lib.ids
    for _, i, j in cand:
        a, b = lib.patterns[int(rows[i])], lib.patterns[int(rows[j])]
        side = int(np.ceil(2 * half_fine / mm_per_px)) | 1
        ma = rasterize_mask(a.triangles_mm, mm_per_px, (side, side))
        mb = rasterize_mask(b.triangles_mm, mm_per_px, (side, side))
        c_loss = 1.0 - (ma & mb).sum() / (ma | mb).sum()
        loss, th, dx, dy = _best_aligned_iou_loss(a.triangles_mm, b.triangles_mm, mm_per_px,
                                                  half_fine, max_rot_deg, rot_step_deg,
                                                  max_shift_mm)
        pa, pb = int(ids[rows[i]]), int(ids[rows[j]])
        centroid.append({"a": pa, "b": pb, "iou_loss": round(float(c_loss), 4)})
        aligned.append({"a": pa, "b": pb, "iou_loss": round(loss, 4), "theta_deg": th,
                        "dx_mm": round(dx, 4), "dy_mm": round(dy, 4),
                        "centroid_iou_loss": round(float(c_loss), 4)})
    centroid.sort(key=lambda p: p["iou_loss"])
    aligned.sort(key=lambda p: p["iou_loss"])
    return {
        "mm_per_px": mm_per_px, "screen_mm_per_px": screen_mm_per_px,
        "patterns_screened": len(rows), "pairs_screened": int(len(rows) * (len(rows) - 1) // 2),
        "pairs_refined": len(cand), "max_rot_deg": max_rot_deg, "rot_step_deg": rot_step_deg,
        "max_shift_mm": max_shift_mm,
        "closest_centroid_aligned": centroid[:n_keep],
        "closest_best_aligned": aligned[:n_keep],
    }


# ----------------------------------------------------------------------------- report

def _quantiles(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {}
    q = np.quantile(x, [0.0, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0])
    return dict(zip(["min", "p01", "p05", "p25", "median", "p75", "p95", "max"],
                    [round(float(v), 4) for v in q]))


def library_report(lib: PatternLibrary, mm_per_px: float = 0.0634, **iou_kwargs) -> dict:
    """All report figures as a JSON-ready dict (see the module docstring)."""
    H = lib.hu_log
    nn_d, nn_j = nearest_dispersion(H)
    rep: dict = {"catalog": str(lib.source) if lib.source else None, "version": lib.version,
                 "size": len(lib)}
    rep["status_counts"] = {s: int((lib.status == s).sum()) for s in STATUSES}
    rep["alpha"] = lib.spec.get("alpha")
    rep["symmetric_check"] = lib.spec.get("symmetric_check")
    rep["min_iou_loss"] = lib.spec.get("min_iou_loss", 0.0)
    rep["readability_rule"] = lib.spec.get("readability")
    sub = lib
    if len(lib) > FEATURES_MAX:      # ~3 ms per pattern: a seeded random subset of big libraries
        rows = np.sort(np.random.default_rng(0).choice(len(lib), FEATURES_MAX, replace=False))
        sub = PatternLibrary(lib.table.iloc[rows], lib.spec)
    feats = library_features(sub, thin_area=False)
    rep["features"] = {c: _quantiles(feats[c].to_numpy(dtype=float))
                       for c in ("min_piece_inradius_mm", "max_piece_inradius_mm")}
    rep["features"]["patterns"] = len(sub)
    rep["features"]["min_piece_triangles"] = {
        int(k): int(v) for k, v in zip(*np.unique(feats["min_piece_triangles"], return_counts=True))}
    if len(lib) >= 2:
        i = int(np.argmin(nn_d))
        rep["delta_S"] = round(float(nn_d[i]), 6)
        rep["delta_S_pair"] = {"new": int(lib.ids[i]), "existing": int(lib.ids[nn_j[i]])}
        rep["delta_S_exceeds_alpha"] = bool(nn_d[i] > (rep["alpha"] or 0))
        counts, edges = np.histogram(nn_d, bins=20)
        rep["nn_d"] = {**_quantiles(nn_d), "histogram": {"edges": np.round(edges, 4).tolist(),
                                                         "counts": counts.tolist()}}
    n_tri = lib.table["n_triangles"].to_numpy()
    gap = n_tri - lib.table["achieved_connectivity"].to_numpy()
    rep["n_triangles"] = {int(k): int(v) for k, v in zip(*np.unique(n_tri, return_counts=True))}
    rep["unconnected_triangles"] = {int(k): int(v) for k, v in zip(*np.unique(gap, return_counts=True))}
    rep["history"] = [{k: v for k, v in h.items() if k != "acceptance_curve"}
                      for h in lib.spec.get("history", [])]
    curve = [pt for h in lib.spec.get("history", []) for pt in h.get("acceptance_curve", [])]
    rep["acceptance_curve"] = curve
    rep["iou"] = iou_separability(lib, mm_per_px=mm_per_px, **iou_kwargs)
    return rep


def contact_sheet_png(lib: PatternLibrary, max_patterns: int = 1200, tile_px: int = 80) -> bytes:
    """PNG bytes: the first ``max_patterns`` patterns on a grid, each with its id under it."""
    pats = lib.patterns[:max_patterns]
    n = len(pats)
    cols = max(1, int(np.ceil(np.sqrt(n * 1.2))))
    rows = max(1, int(np.ceil(n / cols)))
    label_px = 14
    head_px = 28
    img = np.full((head_px + rows * (tile_px + label_px), cols * tile_px, 3), 255, np.uint8)
    half = _extent_mm(lib) if n else 1.0
    mm_per_px = 2 * half / (tile_px - 6)
    title = f"{lib.version}: {len(lib)} patterns" + (f" (first {n} shown)" if n < len(lib) else "")
    cv2.putText(img, title, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    for k, p in enumerate(pats):
        r, c = divmod(k, cols)
        y0, x0 = head_px + r * (tile_px + label_px), c * tile_px
        mask = rasterize_mask(p.triangles_mm, mm_per_px, (tile_px, tile_px))
        tile = img[y0:y0 + tile_px, x0:x0 + tile_px]
        tile[mask] = (40, 40, 40)
        colour = (0, 0, 200) if p.meta.get("status") == "retired" else (0, 0, 0)
        cv2.putText(img, str(p.pattern_id), (x0 + 4, y0 + tile_px + 10), cv2.FONT_HERSHEY_SIMPLEX,
                    0.38, colour, 1, cv2.LINE_AA)
        cv2.rectangle(img, (x0, y0), (x0 + tile_px - 1, y0 + tile_px + label_px - 1),
                      (220, 220, 220), 1)
    _ok, buf = cv2.imencode(".png", img[:, :, ::-1])
    return buf.tobytes()


def closest_pairs_png(lib: PatternLibrary, report: dict, n_pairs: int = 8) -> bytes:
    """PNG bytes: the closest pairs by best-aligned IoU loss, A | B | overlay, one pair a row."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    from tacpat.coordinates import pose_points_mm
    pairs = report["iou"]["closest_best_aligned"][:n_pairs]
    n = max(1, len(pairs))
    fig, axes = plt.subplots(n, 3, figsize=(7.5, 2.5 * n), squeeze=False)
    half = _extent_mm(lib) + 0.5
    H = lib.hu_log
    row_of = {int(i): r for r, i in enumerate(lib.ids)}
    for k, pr in enumerate(pairs):
        a, b = lib.by_id(pr["a"]), lib.by_id(pr["b"])
        b_moved = pose_points_mm(b.triangles_mm, pr["dx_mm"], pr["dy_mm"], pr["theta_deg"])
        d_ab = dispersion_matrix(H[[row_of[pr["a"]]]], H[[row_of[pr["b"]]]])[0, 0]
        panels = [([a.triangles_mm], ["#333333"], f"#{a.pattern_id}"),
                  ([b.triangles_mm], ["#333333"], f"#{b.pattern_id}"),
                  ([a.triangles_mm, b_moved], ["#d62728", "#1f77b4"],
                   f"IoU loss {pr['iou_loss']:.3f} (centroid {pr['centroid_iou_loss']:.3f})")]
        for ax, (tris, colours, title) in zip(axes[k], panels):
            for t, col in zip(tris, colours):
                # edges in the face colour hide the hairlines between adjacent triangles
                ax.add_collection(PolyCollection(t, facecolors=col, edgecolors=col, linewidths=0.4,
                                                 alpha=0.55 if len(tris) > 1 else 1.0))
            ax.set_xlim(-half, half)
            ax.set_ylim(half, -half)     # sensor convention: y (image v) downwards
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(title, fontsize=9)
        axes[k][0].set_ylabel(f"d={d_ab:.2f}", fontsize=8)
        axes[k][2].set_xlabel(f"B moved by {pr['dx_mm']:+.2f}, {pr['dy_mm']:+.2f} mm, "
                              f"{pr['theta_deg']:+.0f} deg", fontsize=7)
    if not pairs:
        axes[0][0].set_title("fewer than 2 patterns")
    fig.suptitle(f"{lib.version}: closest pairs by IoU loss (best-aligned)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.985))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def write_report(lib: PatternLibrary, out_dir: str | Path, mm_per_px: float = 0.0634,
                 sheet_max: int = 1200, **iou_kwargs) -> dict:
    """Compute the report and write report.json, contact_sheet.png, closest_pairs.png in out_dir."""
    out_dir = Path(out_dir)
    rep = library_report(lib, mm_per_px=mm_per_px, **iou_kwargs)
    files = {"json": out_dir / "report.json", "contact_sheet": out_dir / "contact_sheet.png",
             "closest_pairs": out_dir / "closest_pairs.png"}
    rep["files"] = {k: str(v) for k, v in files.items()}
    atomic_write_bytes(files["contact_sheet"], contact_sheet_png(lib, sheet_max))
    atomic_write_bytes(files["closest_pairs"], closest_pairs_png(lib, rep))
    atomic_write_bytes(files["json"], json.dumps(rep, indent=2, default=str).encode())
    return rep


def format_report(rep: dict) -> str:
    """Human-readable summary of a report dict."""
    lines = [(f"library {rep['version']}: {rep['size']} patterns "
             f"({', '.join(f'{k} {v}' for k, v in rep['status_counts'].items())})")]
    if "delta_S" in rep:
        lines.append(f"delta(S) = {rep['delta_S']:.4f} (alpha = {rep['alpha']}; pair new #"
                     f"{rep['delta_S_pair']['new']} vs #{rep['delta_S_pair']['existing']})")
        q = rep["nn_d"]
        lines.append("nearest-neighbour d: " + ", ".join(
            f"{k} {q[k]:.3f}" for k in ("min", "p05", "median", "p95", "max")))
    rule = rep.get("readability_rule")
    feats = rep.get("features", {}).get("min_piece_inradius_mm")
    if feats:
        lines.append(f"readability rule: {rule or 'none (the paper library)'}; smallest feature "
                     f"(inradius of the narrowest piece) min {feats['min']:.2f} mm, "
                     f"median {feats['median']:.2f} mm")
    iou = rep["iou"]
    if iou.get("closest_best_aligned"):
        lines.append(f"IoU separability ({iou['patterns_screened']} patterns, "
                     f"{iou['pairs_screened']} pairs, masks at {iou['mm_per_px']} mm/px):")
        lines.append("  closest pairs      centroid-aligned  best-aligned (rot, shift)")
        for p in iou["closest_best_aligned"][:10]:
            lines.append(f"  #{p['a']:>6} #{p['b']:>6}   {p['centroid_iou_loss']:>8.3f}"
                         f"          {p['iou_loss']:.3f} ({p['theta_deg']:+.0f} deg, "
                         f"{p['dx_mm']:+.2f}, {p['dy_mm']:+.2f} mm)")
    for h in rep.get("history", []):
        lines.append(f"{h['op']} seed {h['seed']}: {h['accepted']} accepted of {h['candidates']} "
                     f"candidates ({h['rejected_dispersion']} rejected by dispersion, "
                     f"{h.get('rejected_iou', 0)} by IoU, {h.get('rejected_readability', 0)} by "
                     f"readability, {h['failed_anneal']} failed annealing)")
    return "\n".join(lines)
