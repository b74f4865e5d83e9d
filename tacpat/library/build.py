"""Building and expanding a pattern library with the incremental dispersion check (paper §III-B).

Candidates are annealed in batches (tacpat.library.anneal) and then checked one by one, in
candidate order, against every pattern already accepted: a candidate P_i is accepted only if
d(P_i, P_j) > alpha for every P_j in the library (the paper's check; d divides by the new
pattern's moments). Since d is asymmetric, tacpat also requires d(P_j, P_i) > alpha
(``symmetric_check``, on by default), so that delta(S) = min over *all ordered* pairs > alpha
holds for the whole library, as the issue states, not only in the direction of insertion.

The check is exact and fast: a conflict (d <= alpha in either direction) needs every log-Hu
coordinate within a factor (1 -+ beta), beta = alpha / (1 - alpha), of the new pattern's, i.e.
within rho = -ln(1 - beta) in G = sign(H) ln|H|. A k-d tree over G (Chebyshev radius rho) returns
a superset of the conflicting patterns, and d is evaluated exactly on those only. Patterns
accepted since the last tree rebuild are scanned directly. For alpha >= 0.5 the bound does not
hold and every pattern is scanned.

Candidate seeds: candidate c of a run with seed s and stream t (t = first new id) has seed
SeedSequence([s, t, c]).generate_state(1, uint64) >> 1, so each pattern is reproducible from the
seed recorded in its row, and a build is reproducible from (seed, size) alone.
"""

from __future__ import annotations

import datetime as _dt
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from tacpat.errors import TacpatError
from tacpat.library import anneal as _anneal
from tacpat.library.catalog import (
    HU_COLS,
    HU_LOG_COLS,
    SCHEMA,
    PatternLibrary,
    catalog_lock,
    library_from_rows,
    load_library,
    save_library,
)
from tacpat.library.features import ReadabilityRule
from tacpat.library.grid import GRID_KIND, TriangleGrid, staggered_grid
from tacpat.library.hu import HU_CLAMP, MOMENT_PQ, hu_from_raw, log_hu, triangle_raw_moments
from tacpat.library.iou import MASK_MM_PER_PX, IoUIndex, packed_masks
from tacpat.progress import progress_bar

BATCH = 1024            # candidates annealed together
_REBUILD_MIN = 1024     # rebuild the k-d tree when this many (or n/8) patterns are unindexed
_G_FLOOR = 1e-9         # |H| floor for G = sign(H) ln|H| (|H| >= 0.3 in practice)


def candidate_seeds(seed: int, stream: int, start: int, count: int) -> np.ndarray:
    """Seeds of candidates start .. start+count-1 of (seed, stream), non-negative int64."""
    out = np.empty(count, dtype=np.int64)
    for k in range(count):
        ss = np.random.SeedSequence([int(seed), int(stream), int(start + k)])
        out[k] = int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))
    return out


def _g_coords(H: np.ndarray) -> np.ndarray:
    H = np.asarray(H, dtype=float)
    return np.sign(H) * np.log(np.maximum(np.abs(H), _G_FLOOR))


class DispersionIndex:
    """The log-Hu moments of a growing library, with the exact incremental conflict test.

    Parameters
    ----------
    H : (n, 7) float array
        Log-Hu moments of the existing patterns.
    alpha : float
        Dispersion threshold (> 0).
    symmetric : bool
        Also require d(P_j, P_new) > alpha (see module docstring).
    """

    def __init__(self, H: np.ndarray, alpha: float, symmetric: bool = True):
        self.alpha = float(alpha)
        self.symmetric = bool(symmetric)
        beta = self.alpha / (1 - self.alpha) if symmetric else self.alpha
        self.use_tree = beta < 1.0
        # Slightly enlarged radius so rounding can never drop a true conflict.
        self.rho = -np.log1p(-beta) * (1 + 1e-9) + 1e-12 if self.use_tree else np.inf
        H = np.asarray(H, dtype=float).reshape(-1, 7)
        self._H = np.empty((max(1024, 2 * len(H)), 7))
        self._H[:len(H)] = H
        self.n = len(H)
        self._tree = None
        self._n_tree = 0
        self._rebuild()

    @property
    def H(self) -> np.ndarray:
        return self._H[:self.n]

    def _rebuild(self) -> None:
        if self.use_tree and self.n:
            self._tree = cKDTree(_g_coords(self.H))
            self._n_tree = self.n
        else:
            self._tree, self._n_tree = None, 0

    def add(self, h: np.ndarray) -> None:
        """Append one accepted pattern's log-Hu moments (7,)."""
        if self.n == len(self._H):
            grown = np.empty((2 * len(self._H), 7))
            grown[:self.n] = self.H
            self._H = grown
        self._H[self.n] = h
        self.n += 1
        if self.use_tree and self.n - self._n_tree >= max(_REBUILD_MIN, self._n_tree // 8):
            self._rebuild()

    def tree_hits(self, H_new: np.ndarray) -> tuple[list[np.ndarray], int]:
        """Candidate conflicts among the tree-indexed patterns, for each row of ``H_new``.

        Returns (hits, n_indexed): hits[i] is a superset of the indexed patterns (rows
        < n_indexed) that may conflict with candidate i; rows >= n_indexed are not covered.
        """
        H_new = np.asarray(H_new, dtype=float).reshape(-1, 7)
        if self._tree is None:
            return [np.arange(self._n_tree)] * len(H_new), self._n_tree
        hits = self._tree.query_ball_point(_g_coords(H_new), r=self.rho, p=np.inf)
        return [np.asarray(h, dtype=np.int64) for h in hits], self._n_tree

    def min_d(self, h: np.ndarray, rows: np.ndarray) -> float:
        """Exact min over the given rows of d(new, j) (and d(j, new) if symmetric); inf if none."""
        if len(rows) == 0:
            return np.inf
        Hj = self._H[rows]
        diff = np.abs(Hj - h)
        d = diff @ (1.0 / np.abs(h))
        if self.symmetric:
            d = np.minimum(d, (diff / np.abs(Hj)).sum(axis=1))
        return float(d.min())

    def accepts(self, h: np.ndarray, hits: np.ndarray | None = None,
                n_indexed: int | None = None) -> bool:
        """True if the pattern with log-Hu ``h`` keeps delta(S) > alpha against the whole index.

        ``hits, n_indexed`` may come from an earlier :meth:`tree_hits` call (patterns added
        since are scanned directly, so the answer stays exact).
        """
        if hits is None:
            (hits,), n_indexed = self.tree_hits(h)
        recent = np.arange(n_indexed, self.n)
        return self.min_d(h, hits) > self.alpha and self.min_d(h, recent) > self.alpha

    def min_d_brute(self, h: np.ndarray) -> float:
        """Exact min d against every pattern by a full vectorised numpy scan (reference)."""
        if self.n == 0:
            return np.inf
        diff = self.H - h                       # one (n, 7) temporary, reused in place
        np.abs(diff, out=diff)
        d = diff @ (1.0 / np.abs(h))
        if self.symmetric:
            diff /= np.abs(self.H)
            d = np.minimum(d, diff.sum(axis=1))
        return float(d.min())


@dataclass
class GrowStats:
    """What a build or expansion did."""

    requested: int
    accepted: int = 0
    candidates: int = 0
    rejected_dispersion: int = 0
    rejected_iou: int = 0
    rejected_readability: int = 0
    failed_anneal: int = 0
    acceptance_curve: list = field(default_factory=list)  # (library size, acceptance rate in window)

    def as_dict(self) -> dict:
        return {"requested": self.requested, "accepted": self.accepted,
                "candidates": self.candidates, "rejected_dispersion": self.rejected_dispersion,
                "rejected_iou": self.rejected_iou, "rejected_readability": self.rejected_readability, "failed_anneal": self.failed_anneal,
                "acceptance_curve": self.acceptance_curve}


def check_params(rows: int, cols: int, size_mm: float, n_min: int, n_max: int, alpha: float,
                 depth_mm: float = 1.0) -> TriangleGrid:
    """Validate generation parameters; returns the grid. TacpatError names the bad parameter."""
    grid = staggered_grid(rows, cols, size_mm)
    if int(n_min) != n_min or int(n_max) != n_max or n_min < 1 or n_min > n_max:
        raise TacpatError(f"triangle count range [{n_min}, {n_max}]: need whole numbers "
                          "1 <= n_triangles_min <= n_triangles_max (library.n_triangles_min/max)")
    if n_max >= grid.n_triangles:
        raise TacpatError(f"n_triangles_max = {n_max}: the {rows}x{cols} grid has only "
                          f"{grid.n_triangles} triangles and annealing needs a free one; use at most "
                          f"{grid.n_triangles - 1} or a larger grid")
    if not np.isfinite(alpha) or alpha <= 0:
        raise TacpatError(f"alpha = {alpha}: the dispersion threshold must be > 0 (library.alpha)")
    if not np.isfinite(depth_mm) or depth_mm <= 0:
        raise TacpatError(f"depth_mm = {depth_mm}: must be > 0 (library.depth_mm)")
    return grid


def _grow(grid: TriangleGrid, index: DispersionIndex, k: int, seed: int, stream: int,
          first_id: int, n_min: int, n_max: int, depth_mm: float, max_candidates: int | None,
          progress: bool, label: str, iou_index: IoUIndex | None = None,
          min_iou_loss: float = 0.0, rule: ReadabilityRule | None = None
          ) -> tuple[pd.DataFrame, GrowStats]:
    """Accept k new patterns (or stop after max_candidates); returns their rows and the stats.

    A candidate is checked, cheapest first: annealing converged; the readability ``rule`` (its
    own geometry only); dispersion against the library; with ``iou_index`` (and
    ``min_iou_loss`` > 0) its centroid-aligned mask IoU loss to every pattern > min_iou_loss.
    """
    stats = GrowStats(requested=k)
    tri_mm = grid.triangles_mm
    tri_moments = triangle_raw_moments(tri_mm)                  # (T, 10), additive over triangles
    accepted_sel, accepted_seed, accepted_n, accepted_target, accepted_conn = [], [], [], [], []
    accepted_raw, accepted_H, accepted_h = [], [], []
    window_acc, window_tot = 0, 0
    window = max(100, min(5000, k // 20))
    with progress_bar(label, total=k, enabled=progress) as advance:
        while stats.accepted < k and (max_candidates is None or stats.candidates < max_candidates):
            count = BATCH if max_candidates is None else min(BATCH, max_candidates - stats.candidates)
            seeds = candidate_seeds(seed, stream, stats.candidates, count)
            res = _anneal.anneal_candidates(grid, seeds, n_min, n_max)
            raw = res.selected.astype(float) @ tri_moments           # (B, 10)
            h = hu_from_raw(raw)
            H = log_hu(h)
            hits, n_indexed = index.tree_hits(H)
            readable = (rule.admits(grid, res.selected) if rule is not None and rule.active
                        else np.ones(count, dtype=bool))
            for i in range(count):
                stats.candidates += 1
                window_tot += 1
                if not res.converged[i]:
                    stats.failed_anneal += 1
                elif not readable[i]:
                    stats.rejected_readability += 1
                elif not index.accepts(H[i], hits[i], n_indexed):
                    stats.rejected_dispersion += 1
                elif iou_index is not None and not _iou_ok(iou_index, grid, res.selected[i],
                                                           raw[i], min_iou_loss):
                    stats.rejected_iou += 1
                else:
                    index.add(H[i])
                    accepted_sel.append(res.selected[i])
                    accepted_seed.append(seeds[i])
                    accepted_n.append(res.n_triangles[i])
                    accepted_target.append(res.target[i])
                    accepted_conn.append(res.achieved[i])
                    accepted_raw.append(raw[i])
                    accepted_h.append(h[i])
                    accepted_H.append(H[i])
                    stats.accepted += 1
                    window_acc += 1
                    advance()
                if window_tot == window:
                    stats.acceptance_curve.append([index.n, round(window_acc / window_tot, 4)])
                    window_acc = window_tot = 0
                if stats.accepted == k:
                    break
    if window_tot:
        stats.acceptance_curve.append([index.n, round(window_acc / window_tot, 4)])
    now = pd.Timestamp(_dt.datetime.now(_dt.UTC)).floor("us")
    rows = []
    for j in range(stats.accepted):
        idx = np.nonzero(accepted_sel[j])[0]
        raw = accepted_raw[j]
        centroid = raw[1:3] / raw[0]
        tris = tri_mm[idx] - centroid                              # pattern frame: area centroid
        rows.append({
            "pattern_id": first_id + j, "status": "available",
            "n_triangles": int(accepted_n[j]), "target_connectivity": int(accepted_target[j]),
            "achieved_connectivity": int(accepted_conn[j]),
            "triangle_index": idx.astype(np.int32), "triangles_mm": tris.reshape(-1),
            "grid_kind": GRID_KIND, "grid_rows": grid.rows, "grid_cols": grid.cols,
            "pattern_size_mm": grid.size_mm, "depth_mm": float(depth_mm),
            "area_mm2": float(raw[0]),
            **{c: float(v) for c, v in zip(HU_COLS, accepted_h[j])},
            **{c: float(v) for c, v in zip(HU_LOG_COLS, accepted_H[j])},
            "seed": int(accepted_seed[j]), "created_at": now,
        })
    return pd.DataFrame(rows, columns=[f.name for f in SCHEMA]), stats


def _iou_ok(iou_index: IoUIndex, grid: TriangleGrid, selected: np.ndarray, raw: np.ndarray,
            min_iou_loss: float) -> bool:
    """IoU check of one candidate; adds its mask to the index when it passes."""
    tris = grid.triangles_mm[np.nonzero(selected)[0]] - raw[1:3] / raw[0]
    mask = packed_masks([tris], grid.size_mm)[0]
    if iou_index.min_loss(mask) <= min_iou_loss:
        return False
    iou_index.add(mask)
    return True


def _spec(grid: TriangleGrid, n_min: int, n_max: int, alpha: float, depth_mm: float,
          symmetric: bool, min_iou_loss: float = 0.0, rule: ReadabilityRule | None = None,
          first_id: int = 0) -> dict:
    spec = {"grid": grid.spec(), "n_triangles_min": int(n_min), "n_triangles_max": int(n_max),
            "alpha": float(alpha), "symmetric_check": bool(symmetric),
            "min_iou_loss": float(min_iou_loss), "iou_mask_mm_per_px": MASK_MM_PER_PX,
            "depth_mm": float(depth_mm),
            "hu_clamp": HU_CLAMP, "moments": "exact polygon moments " + ",".join(
                f"m{p}{q}" for p, q in MOMENT_PQ),
            "anneal": {"t0": _anneal.T0, "cooling_a": _anneal.COOLING_A,
                       "max_steps": _anneal.MAX_STEPS}, "history": []}
    # Only libraries that use them record the new rules, so the paper's library keeps its
    # format-1 metadata (tacpat.library.catalog.catalog_format).
    if rule is not None and rule.active:
        spec["readability"] = rule.spec()
    if first_id:
        spec["first_id"] = int(first_id)
    return spec


def rule_of(spec: dict) -> ReadabilityRule:
    """The readability rule a library was built with (none for format-1 catalogs)."""
    r = spec.get("readability") or {}
    return ReadabilityRule(int(r.get("min_piece_triangles", 1)), float(r.get("min_feature_mm", 0.0)))


def build_params(lib: PatternLibrary) -> dict:
    """Keyword arguments of :func:`build_library` that rebuild ``lib`` from its recorded
    parameters (its first build: seed, size requested, rules). Expansions are not replayed."""
    s = lib.spec
    first = next((h for h in s.get("history", []) if h.get("op") == "build"), None)
    if first is None or "seed" not in s:
        raise TacpatError(f"library {lib.version} records no build (seed and size); it cannot "
                          "be rebuilt from its metadata")
    rule = rule_of(s)
    g = s["grid"]
    return {"size": int(first["requested"]), "seed": int(s["seed"]),
            "grid_rows": g["grid_rows"], "grid_cols": g["grid_cols"],
            "pattern_size_mm": g["pattern_size_mm"], "depth_mm": s["depth_mm"],
            "n_triangles_min": s["n_triangles_min"], "n_triangles_max": s["n_triangles_max"],
            "alpha": s["alpha"], "symmetric_check": s.get("symmetric_check", True),
            "min_iou_loss": float(s.get("min_iou_loss", 0.0)),
            "min_piece_triangles": rule.min_piece_triangles, "min_feature_mm": rule.min_feature_mm,
            "first_id": int(s.get("first_id", 0))}


def build_library(size: int | None = None, seed: int | None = None, *,
                  grid_rows: int | None = None, grid_cols: int | None = None,
                  pattern_size_mm: float | None = None, depth_mm: float | None = None,
                  n_triangles_min: int | None = None, n_triangles_max: int | None = None,
                  alpha: float | None = None, symmetric_check: bool | None = None,
                  min_iou_loss: float | None = None, min_piece_triangles: int | None = None,
                  min_feature_mm: float | None = None, first_id: int | None = None,
                  max_candidates: int | None = None, progress: bool = True,
                  config=None) -> PatternLibrary:
    """Build a new library of ``size`` patterns; unset parameters come from line_config.yaml.

    Parameters
    ----------
    size : int
        Patterns to accept (the paper's 1095 by default).
    seed : int
        Build seed; the same (seed, size, parameters) gives the same patterns.
    grid_rows, grid_cols, pattern_size_mm : grid (4 x 4 cells, 5 mm square by default).
    depth_mm : engraving depth, mm.
    n_triangles_min, n_triangles_max : range of N, inclusive.
    alpha : dispersion threshold, > 0.
    symmetric_check : also require d(P_j, P_new) > alpha (config default True; False is exactly
        the paper's check).
    min_iou_loss : also refuse candidates whose centroid-aligned mask IoU loss to a library
        pattern is <= this (config default 0: off, the paper's library; see tacpat.library.iou).
    min_piece_triangles, min_feature_mm : the readability rule (tacpat.library.features.
        ReadabilityRule; 1 and 0 = off, the paper's library).
    first_id : id of the first pattern (ids of different libraries should not overlap, so that a
        pattern id alone never names two patterns on the line).
    max_candidates : stop after this many candidates even if fewer than ``size`` were accepted
        (then the library is smaller; its history says so). Default: no limit.
    progress : show a progress bar on stderr.
    config : tacpat.config.LibraryConfig, optional
        Where unset parameters come from (default: the project's line_config.yaml).
    """
    if config is None:
        from tacpat.config import load_line_config
        config = load_line_config().library
    cfg = config
    size = _pick(size, cfg.size)
    seed = _pick(seed, cfg.seed)
    p = {"rows": _pick(grid_rows, cfg.grid_rows), "cols": _pick(grid_cols, cfg.grid_cols),
         "size_mm": _pick(pattern_size_mm, cfg.pattern_size_mm),
         "n_min": _pick(n_triangles_min, cfg.n_triangles_min),
         "n_max": _pick(n_triangles_max, cfg.n_triangles_max),
         "alpha": _pick(alpha, cfg.alpha), "depth_mm": _pick(depth_mm, cfg.depth_mm)}
    symmetric_check = _pick(symmetric_check, cfg.symmetric_check)
    min_iou_loss = float(_pick(min_iou_loss, cfg.min_iou_loss))
    rule = _check_rule(_pick(min_piece_triangles, cfg.min_piece_triangles),
                       _pick(min_feature_mm, cfg.min_feature_mm))
    first_id = _pick(first_id, cfg.first_id)
    if int(size) != size or size < 1:
        raise TacpatError(f"size = {size}: a library needs a whole number >= 1 of patterns")
    if int(first_id) != first_id or first_id < 0:
        raise TacpatError(f"first_id = {first_id}: must be a whole number >= 0 (library.first_id)")
    first_id = int(first_id)
    grid = check_params(**p)
    _check_iou(min_iou_loss)
    index = DispersionIndex(np.zeros((0, 7)), p["alpha"], symmetric_check)
    iou_index = IoUIndex(packed_masks([], grid.size_mm)) if min_iou_loss > 0 else None
    rows, stats = _grow(grid, index, int(size), int(seed), 0, first_id, p["n_min"], p["n_max"],
                        p["depth_mm"], max_candidates, progress, f"build {size} patterns",
                        iou_index, min_iou_loss, rule)
    spec = _spec(grid, p["n_min"], p["n_max"], p["alpha"], p["depth_mm"], symmetric_check,
                 min_iou_loss, rule, first_id)
    spec["seed"] = int(seed)
    spec["history"] = [_history("build", seed, 0, stats)]
    return library_from_rows(rows, spec)


def expand_library(lib: PatternLibrary, k: int, seed: int, *, max_candidates: int | None = None,
                   progress: bool = True) -> PatternLibrary:
    """A new library with ``k`` more patterns; existing patterns are untouched and ids continue.

    Each candidate is checked against every pattern already in ``lib`` and every one accepted
    before it (incremental delta(S)), with the library's own grid, N range and alpha.
    """
    if int(k) != k or k < 1:
        raise TacpatError(f"k = {k}: expansion needs a whole number >= 1 of new patterns")
    s = lib.spec
    g = s["grid"]
    grid = check_params(g["grid_rows"], g["grid_cols"], g["pattern_size_mm"],
                        s["n_triangles_min"], s["n_triangles_max"], s["alpha"], s["depth_mm"])
    index = DispersionIndex(lib.hu_log, s["alpha"], s.get("symmetric_check", True))
    min_iou_loss = float(s.get("min_iou_loss", 0.0))
    iou_index = None
    if min_iou_loss > 0:
        iou_index = IoUIndex(packed_masks([p.triangles_mm for p in lib.patterns], grid.size_mm))
    first_id = int(lib.ids.max()) + 1 if len(lib) else 0
    rows, stats = _grow(grid, index, int(k), int(seed), first_id, first_id,
                        s["n_triangles_min"], s["n_triangles_max"], s["depth_mm"],
                        max_candidates, progress, f"expand by {k} patterns", iou_index,
                        min_iou_loss, rule_of(s))
    spec = dict(s)
    spec["history"] = list(s.get("history", [])) + [_history("expand", seed, first_id, stats)]
    table = pd.concat([lib.table, rows], ignore_index=True) if len(rows) else lib.table.copy()
    return PatternLibrary(table, spec)


def expand_catalog(path, k: int, seed: int, out=None, *, max_candidates: int | None = None,
                   progress: bool = True) -> PatternLibrary:
    """Expand the catalog file at ``path`` by ``k`` patterns and save it (to ``out`` or in place).

    Holds the catalog's write lock from load to save (see catalog_lock); the write is atomic.
    A bad catalog raises TacpatError before anything is written.
    """
    path = Path(path)
    out = path if out is None else Path(out)
    load_library(path)                    # refuse a missing/foreign/corrupt file before locking
    with catalog_lock(path), (catalog_lock(out) if out != path else nullcontext()):
        lib = load_library(path)
        new = expand_library(lib, k, seed, max_candidates=max_candidates, progress=progress)
        save_library(new, out)
    new.source = out.resolve()
    return new


def _check_iou(min_iou_loss: float) -> None:
    if not np.isfinite(min_iou_loss) or not 0 <= min_iou_loss < 1:
        raise TacpatError(f"min_iou_loss = {min_iou_loss}: must be in [0, 1) (0 turns the IoU "
                          "check off; library.min_iou_loss)")


def _check_rule(min_piece_triangles, min_feature_mm) -> ReadabilityRule:
    if int(min_piece_triangles) != min_piece_triangles or min_piece_triangles < 1:
        raise TacpatError(f"min_piece_triangles = {min_piece_triangles}: must be a whole number "
                          ">= 1 (1 turns the rule off; library.min_piece_triangles)")
    if not np.isfinite(min_feature_mm) or not 0 <= min_feature_mm < 2.5:
        raise TacpatError(f"min_feature_mm = {min_feature_mm}: must be in [0, 2.5) mm (0 turns "
                          "the rule off; library.min_feature_mm)")
    return ReadabilityRule(int(min_piece_triangles), float(min_feature_mm))


def _pick(value, default):
    """The explicit value, or the configured default when it was not given (None)."""
    return default if value is None else value


def _history(op: str, seed: int, stream: int, stats: GrowStats) -> dict:
    import tacpat
    return {"op": op, "seed": int(seed), "stream": int(stream),
            "at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "tacpat_version": getattr(tacpat, "__version__", "unknown"), **stats.as_dict()}
