"""One call from a tactile frame to "which pattern, where" or an honest "cannot tell".

:func:`identify_frame` runs segment -> identify by aligned IoU -> open-set decision -> register, and
returns an :class:`Identification`. The decision rule (thresholds in ``perception:`` of
line_config.yaml, derivation in docs/perception.md):

identified  iff  L1 <= min(max_loss, accept_fraction * nn_loss[best])
            and  L2 - L1 >= max(min_margin, relative_margin * L1)

with L1, L2 the best and second-best aligned IoU losses among the candidates and ``nn_loss[j]`` the
best-aligned loss between pattern j and its closest other library pattern (the library's own
separability). Jaccard distance (the IoU loss) is a metric, so an imprint within half of its
pattern's separation is closer to that pattern than to any other: a wrong identification needs a
segmentation error of at least half the separation of the patterns involved.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import ClassVar

import numpy as np

from tacpat.atomic import exclusive_lock
from tacpat.config import LineConfig, PerceptionConfig, load_line_config
from tacpat.errors import TacpatError
from tacpat.frame import TactileFrame
from tacpat.perception.classify import (
    IndexParams,
    LibraryIndex,
    RankParams,
    Scorer,
    build_index,
    cache_key,
    library_mask,
    load_index,
    rank_candidates,
    save_index,
)
from tacpat.perception.register import (
    Registration,
    SensingWindow,
    pattern_outline,
    register,
    register_contour,
)
from tacpat.perception.segment import (
    ClassicalSegmenter,
    Segmentation,
    Segmenter,
    imprint_contour_mm,
    make_segmenter,
)
from tacpat.progress import progress_bar

JSON_FIELDS = ("status", "reason", "pattern_id", "iou_loss", "margin", "x_mm", "y_mm", "theta_deg",
               "fitness", "rmse_mm", "y_ref_mm", "second_id", "incomplete", "full_search", "timings_ms")


@dataclass(frozen=True)
class Identification:
    """The answer for one frame.

    Attributes
    ----------
    status : "identified" or "rejected"
    reason : why rejected (None when identified): "no contact", "no pattern in the contact", "two imprints in view",
        "pattern incomplete", "ambiguous", "no match", "registration disagrees", "unusable frame"; details
        follow a colon
    pattern_id : the identified pattern (None when rejected; see ``best_id`` for the best guess)
    iou_loss : best aligned IoU loss L1
    margin : L2 - L1, second-best loss minus best loss
    x_mm, y_mm, theta_deg : pose of the pattern in the sensor frame (registered)
    fitness, rmse_mm : quality of the registration
    y_ref_mm : the paper's Y-refinement: the pattern's offset from the sensor centre along the
        finger axis (sensor y), mm; the cell moves the part by it (with its own mounting sign)
    best_id, second_id : best and second-best candidates, also when rejected
    incomplete : the imprint touches the edge of the view
    full_search : the descriptor shortlist was not trusted (poor best match or incomplete
        imprint) and every candidate was compared
    shortlist_rank : frames with ground truth only: rank of the true pattern in the descriptor
        shortlist (-1: not in it), to check that the shortlist never drops it
    timings_ms : per stage ("segment", "classify", "register", "total")
    """

    status: str
    reason: str | None
    pattern_id: int | None
    iou_loss: float | None
    margin: float | None
    x_mm: float | None = None
    y_mm: float | None = None
    theta_deg: float | None = None
    fitness: float | None = None
    rmse_mm: float | None = None
    y_ref_mm: float | None = None
    best_id: int | None = None
    second_id: int | None = None
    incomplete: bool = False
    full_search: bool = False
    shortlist_rank: int | None = None
    iou_pose: tuple | None = None
    timings_ms: dict = field(default_factory=dict)
    segmentation: Segmentation | None = field(default=None, compare=False, repr=False)

    @property
    def identified(self) -> bool:
        return self.status == "identified"

    def to_json_dict(self) -> dict:
        d = {k: getattr(self, k) for k in JSON_FIELDS}
        d["best_id"] = self.best_id
        return {k: _plain(v) for k, v in d.items()}


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (np.floating, float)):
        return None if not np.isfinite(v) else round(float(v), 6)
    if isinstance(v, np.integer):
        return int(v)
    return v


# ------------------------------------------------------------------------------ library index
_INDEX_MEMORY: dict[str, LibraryIndex] = {}


def index_params(cfg: PerceptionConfig) -> IndexParams:
    return IndexParams(dilate_mm=cfg.dilate_mm, edge_band_mm=cfg.edge_band_mm, min_feature_mm=cfg.min_feature_mm,
                       min_sure_piece_mm2=cfg.min_sure_piece_mm2)


def rank_params(cfg: PerceptionConfig) -> RankParams:
    return RankParams(shortlist=cfg.shortlist, max_theta_deg=cfg.max_theta_deg, margin=cfg.min_margin)


def get_index(library, mm_per_px: float, cfg: PerceptionConfig, cache_dir: Path | None = None,
              separability: bool = True, show_progress: bool = True, echo=None) -> LibraryIndex:
    """The library's index at ``mm_per_px``: from memory, the disk cache, or built (then cached).

    ``library`` is a :class:`tacpat.library.PatternLibrary` (``patterns``, ``version``). The cache
    file is ``<cache_dir>/perception-<key>.npz`` with the key hashing the library version, the pixel
    pitch and the index parameters, so a new library version or pitch never reuses stale data.
    ``echo(str)``: where to say that a build starts and how far it is (a flow's logger: a first
    run builds for minutes, which no progress bar shows in a log).
    """
    params = index_params(cfg)
    key = cache_key(str(library.version), mm_per_px, params)
    path = Path(cache_dir) / f"perception-{key}.npz" if cache_dir is not None else None
    say = echo or (lambda _msg: None)

    def ready():  # the index from memory or the cache, and whether it is all that is asked for
        idx = _INDEX_MEMORY.get(key)
        if idx is None and path is not None and path.is_file():  # written atomically: never half a file
            idx = load_index(path, str(library.version), mm_per_px, params)
        return idx, idx is not None and (idx.has_separability or not separability)

    idx, ok = ready()   # reading takes no lock: a read-only cache of a built index stays usable
    if not ok and path is None:
        idx = _build_index(library, mm_per_px, cfg, params, idx, None, separability, show_progress, say)
    elif not ok:
        # One build per cache: a second process (another flow, a test worker) waits for the first and
        # loads its file instead of spending the same minutes again.
        with exclusive_lock(path.with_name(f".{path.name}.lock"),
                            on_wait=lambda: say(f"waiting for another process building {path.name}")):
            idx, ok = ready()
            if not ok:
                idx = _build_index(library, mm_per_px, cfg, params, idx, path, separability, show_progress, say)
    _INDEX_MEMORY[key] = idx
    return idx


def _build_index(library, mm_per_px: float, cfg: PerceptionConfig, params, idx: LibraryIndex | None,
                 path: Path | None, separability: bool, show_progress: bool, say) -> LibraryIndex:
    """What :func:`get_index` does not find: the index built and its separability measured, then cached."""
    t0 = time.perf_counter()
    if idx is None:
        say(f"building the perception index of library {library.version} at {mm_per_px} mm/px "
            f"({len(library.patterns)} patterns; once, then cached in {path or 'memory'})")
        next_say = max(len(library.patterns) // 10, 1)

        def built(done, total):
            nonlocal next_say
            if done >= next_say or done == total:  # about every tenth, and the end
                say(f"index {done}/{total} patterns ({time.perf_counter() - t0:.0f} s)")
                next_say = done + max(total // 10, 1)

        idx = build_index(list(library.patterns), str(library.version), mm_per_px, params, progress=built)
        if path is not None and not separability:
            save_index(idx, path)
    if separability and not idx.has_separability:
        todo = np.nonzero(~np.isfinite(idx.nn_loss))[0]
        say(f"measuring the separability of {len(todo)} patterns (each against its nearest rivals)")
        tenth = max(1, len(todo) // 10)
        with progress_bar(f"library separability at {mm_per_px} mm/px", len(todo), show_progress) as advance:
            done = 0

            def step(n=1):
                nonlocal done
                advance(n)
                done += n
                if done % tenth == 0 or done == len(todo):
                    say(f"separability {done}/{len(todo)} ({time.perf_counter() - t0:.0f} s)")

            idx.separability(progress=step, rows=todo, rank=rank_params(cfg))
        if path is not None:
            save_index(idx, path)
        say(f"perception index ready in {time.perf_counter() - t0:.0f} s")
    return idx


# ---------------------------------------------------------------------------------- pipeline
class _PointClouds:
    """Pattern point clouds for registration (tacpat.geometry), cached per library version."""

    _memory: ClassVar[dict] = {}

    @classmethod
    def get(cls, pattern, version: str, cache_dir: Path | None) -> np.ndarray:
        from tacpat.geometry import GeometryCache, pattern_point_cloud_mm

        k = (version, int(pattern.pattern_id))
        if k not in cls._memory:
            cache = GeometryCache(Path(cache_dir) / "geometry", str(version)) if cache_dir else None
            cls._memory[k] = pattern_point_cloud_mm(pattern, edge_mm=0.1, voxel_mm=0.05, cache=cache)
        return cls._memory[k]


def _segmenter(cfg: PerceptionConfig) -> Segmenter:
    if cfg.segmenter == "classical":
        return ClassicalSegmenter(contact_sigmas=cfg.contact_sigmas, recess_sigmas=cfg.recess_sigmas,
                                  recess_min_mm=cfg.recess_min_mm, boundary_fraction=cfg.boundary_fraction,
                                  floor_radius_mm=cfg.floor_radius_mm)
    return make_segmenter(cfg.segmenter, cfg.fastsam_weights)


def identify_frame(frame: TactileFrame, library, candidates=None, config: LineConfig | None = None,
                   index: LibraryIndex | None = None, register_method: str | None = None) -> Identification:
    """Identify the pattern in one frame and register its pose.

    Parameters
    ----------
    frame : TactileFrame
        Any frame in the documented format (any resolution; the library index is built or loaded
        for its ``mm_per_px``).
    library : PatternLibrary
        The pattern library (``patterns``, ``by_id``, ``version``).
    candidates : iterable of int or None
        Pattern ids leased to the current job (faster, safer); None: the whole library.
    config : LineConfig
        The line configuration (default: line_config.yaml); its ``perception`` section is used.
    index : LibraryIndex or None
        A precomputed index (else :func:`get_index`).
    register_method : override of ``perception.registration``.
    """
    t_start = time.perf_counter()
    config = config or load_line_config()
    cfg = config.perception
    timings: dict[str, float] = {}
    if not frame.usable:
        return _rejected(f"unusable frame: {frame.unusable_reason}", timings, t_start)
    t0 = time.perf_counter()
    seg = _segmenter(cfg).segment(frame)
    timings["segment"] = 1000 * (time.perf_counter() - t0)
    if seg.reason is not None:
        return _rejected(seg.reason, timings, t_start, seg=seg)
    return identify_segmented(frame, seg, library, candidates, config, index, register_method, timings, t_start)


def identify_segmented(frame: TactileFrame, seg: Segmentation, library, candidates=None,
                       config: LineConfig | None = None, index: LibraryIndex | None = None,
                       register_method: str | None = None, timings: dict | None = None,
                       t_start: float | None = None) -> Identification:
    """Everything after the mask: identify by aligned IoU, decide, register (see :func:`identify_frame`)."""
    t_start = time.perf_counter() if t_start is None else t_start
    timings = {} if timings is None else timings
    config = config or load_line_config()
    cfg = config.perception
    if seg.incomplete and not cfg.identify_incomplete:
        return _rejected("pattern incomplete: the imprint touches the edge of the view", timings, t_start,
                         seg=seg, incomplete=True)
    t0 = time.perf_counter()
    if index is None:
        index = get_index(library, frame.mm_per_px, cfg, config.resolve(cfg.cache_dir))
    timings["index"] = 1000 * (time.perf_counter() - t0)
    rows = None if candidates is None else index.rows(list(candidates))
    n_cand = len(index) if rows is None else len(rows)
    if seg.incomplete and n_cand > cfg.full_search_max_candidates:
        return _rejected(f"pattern incomplete: the imprint touches the edge of the view and {n_cand} "
                         f"candidates exceed perception.full_search_max_candidates; pass the job's "
                         f"candidates", timings, t_start, seg=seg, incomplete=True)
    t0 = time.perf_counter()
    stats: dict = {}
    rp = rank_params(cfg)
    scorer = Scorer(index, seg.mask, seg.window, seg.incomplete)  # the imprint cropped once, for every score
    ranked = rank_candidates(index, seg.mask, seg.window, rows, rp, stats=stats, incomplete=seg.incomplete,
                             scorer=scorer)
    full_search = False
    if (ranked[0].loss > cfg.full_search_above_loss and not seg.incomplete
            and rp.shortlist < n_cand <= cfg.full_search_max_candidates):
        # A poor best match may mean the descriptor shortlist missed the pattern (an imprint that
        # lost faint pieces has a shifted centroid): compare with every candidate.
        ranked = rank_candidates(index, seg.mask, seg.window, rows, replace(rp, shortlist=n_cand), robust=True,
                                 scorer=scorer)
        full_search = True
    timings["classify"] = 1000 * (time.perf_counter() - t0)
    best = ranked[0]
    l1 = best.loss
    l2 = ranked[1].loss if len(ranked) > 1 else 1.0
    best_id = int(index.pattern_ids[best.row])
    second_id = int(index.pattern_ids[ranked[1].row]) if len(ranked) > 1 else None
    truth_rank = None
    if frame.truth is not None and frame.truth.pattern_id in index._row:
        short = list(stats.get("shortlist_rows", []))
        r = index._row[frame.truth.pattern_id]
        truth_rank = short.index(r) if r in short else -1
    nn = float(index.nn_loss[best.row])
    if seg.incomplete:
        # The imprint runs off the view: enough of the winner must be seen, and where the imprint
        # reaches the image's border the winner must run off it too: the face goes on beyond the
        # border, and a winner lying inside was slid inwards onto the visible part (10 % outside
        # the view, grasp 16: the right pattern, 0.39 mm off). Where the imprint meets only where
        # the part is absent (its edge, the end of a domed gel's contact), a winner lying inside
        # is what a pattern engraved on the face looks like (second GelSight, part's edge in
        # view: 11 of 600 grasps refused so, none wrong once read).
        ideal = library_mask(index.triangles_mm[best.row], index.mm_per_px, frame.shape_hw, best.x_mm,
                             best.y_mm, best.theta_deg, index.kernel)
        seen = float((ideal & seg.window).sum() / max(float(index.area_px[best.row]), 1.0))
        inside = seen > 0.97 and _reaches_image_border(seg.mask)
        if inside or seen < cfg.min_visible_fraction:
            why = (f"pattern {best_id} would lie inside the view, the imprint runs off it" if inside
                   else f"only {seen:.0%} of pattern {best_id} is in view")
            return _rejected(f"pattern incomplete: {why}", timings, t_start, iou_loss=l1, margin=l2 - l1,
                             best_id=best_id, second_id=second_id, incomplete=True, full_search=True,
                             shortlist_rank=truth_rank, iou_pose=(best.x_mm, best.y_mm, best.theta_deg), seg=seg)
        # Part of the pattern is out of view: what must be separable is the visible part.
        nn = min(nn, _visible_separation(index, frame, seg, best, ranked, rp))
    # An imprint cut by the edge of the view is searched without the shortlist and the search can
    # miss the true pattern's alignment; only a close match is trusted then.
    cap = cfg.max_loss_incomplete if seg.incomplete else cfg.max_loss
    accept = min(cap, cfg.accept_fraction * nn) if np.isfinite(nn) else cap
    common = {"iou_loss": l1, "margin": l2 - l1, "best_id": best_id, "second_id": second_id,
              "incomplete": seg.incomplete, "full_search": full_search or seg.incomplete,
                  "shortlist_rank": truth_rank, "iou_pose": (best.x_mm, best.y_mm, best.theta_deg), "seg": seg}
    if l1 > accept:
        why = "pattern incomplete" if seg.incomplete else "no match"
        return _rejected(f"{why}: best IoU loss {l1:.3f} (pattern {best_id}) above the acceptance "
                         f"{accept:.3f}", timings, t_start, **common)
    need = max(cfg.min_margin, cfg.relative_margin * l1)
    if l2 - l1 < need:
        return _rejected(f"ambiguous: pattern {best_id} (loss {l1:.3f}) and {second_id} (loss {l2:.3f}) "
                         f"differ by less than the margin {need:.3f}", timings, t_start, **common)
    t0 = time.perf_counter()
    reg = _register(frame, seg, library.by_id(best_id), library.version, (best.x_mm, best.y_mm, best.theta_deg),
                    register_method or cfg.registration, cfg.voxel_mm, config.resolve(cfg.cache_dir))
    timings["register"] = 1000 * (time.perf_counter() - t0)
    # The registration refines the aligned pose; if the imprint fits the registered pose clearly
    # worse, it locked onto something else (the part's edge next to the pattern, measured on the
    # carved cube: 2 deg off) and its pose cannot be trusted.
    reg_loss = scorer.loss(best.row, reg.x_mm, reg.y_mm, reg.theta_deg)
    if reg_loss > l1 + cfg.max_registration_loss_rise:
        return _rejected(f"registration disagrees: the imprint fits the registered pose of pattern {best_id} "
                         f"with loss {reg_loss:.3f}, the aligned one with {l1:.3f}", timings, t_start, **common)
    timings["total"] = 1000 * (time.perf_counter() - t_start)
    return Identification("identified", None, best_id, l1, l2 - l1, reg.x_mm, reg.y_mm, reg.theta_deg,
                          reg.fitness, reg.rmse_mm, y_ref_mm=reg.y_mm, best_id=best_id, second_id=second_id,
                          incomplete=seg.incomplete, full_search=full_search or seg.incomplete,
                          shortlist_rank=truth_rank,
                          iou_pose=(best.x_mm, best.y_mm, best.theta_deg),
                          timings_ms={k: round(v, 3) for k, v in timings.items()}, segmentation=seg)


def _reaches_image_border(mask: np.ndarray) -> bool:
    """The imprint reaches the image's border (its outermost pixels but one: the window never holds the outermost)."""
    return bool(mask[1].any() or mask[-2].any() or mask[:, 1].any() or mask[:, -2].any())


def _visible_separation(index: LibraryIndex, frame: TactileFrame, seg: Segmentation, best, ranked,
                        rp: RankParams, n_rivals: int = 12) -> float:
    """Best-aligned loss between the winner's ideal mask, cut to the sensing window, and its rivals.

    The rivals are the imprint's next best candidates: by the triangle inequality a pattern far from
    the imprint is also far from the winner's visible part.
    """
    rivals = np.array([c.row for c in ranked[1:1 + n_rivals]], np.int64)
    if rivals.size == 0:
        return 1.0
    ideal = library_mask(index.triangles_mm[best.row], index.mm_per_px, frame.shape_hw, best.x_mm, best.y_mm,
                         best.theta_deg, index.kernel) & seg.window
    if not ideal.any():
        return 0.0
    again = rank_candidates(index, ideal, seg.window, rivals, rp, incomplete=True)
    return float(again[0].loss) if again else 1.0


def _register(frame: TactileFrame, seg: Segmentation, pattern, version, init_pose, method: str, voxel_mm: float,
              cache_dir: Path | None) -> Registration:
    vis = SensingWindow(seg.window, frame.mm_per_px) if seg.incomplete else None
    if method == "contour":
        contour = imprint_contour_mm(frame, seg)
        return register_contour(_outline(pattern, str(version)), contour, init_pose, visible=vis)
    source = _PointClouds.get(pattern, str(version), cache_dir)
    target = frame.point_cloud_mm(seg.mask)
    return register(source, target, init_pose, method=method, voxel_mm=voxel_mm, visible=vis)


_OUTLINES: dict[tuple[str, int], object] = {}


def _outline(pattern, version: str):
    """The pattern's outline for the registration, made once per (library version, pattern id):
    ~2 ms a frame otherwise."""
    key = (version, int(pattern.pattern_id))
    if key not in _OUTLINES:
        if len(_OUTLINES) > 20_000:
            _OUTLINES.clear()
        _OUTLINES[key] = pattern_outline(pattern.triangles_mm)
    return _OUTLINES[key]


def _rejected(reason: str, timings: dict, t_start: float, seg: Segmentation | None = None,
              iou_loss=None, margin=None, best_id=None, second_id=None, incomplete=False,
              full_search=False, shortlist_rank=None, iou_pose=None) -> Identification:
    timings["total"] = 1000 * (time.perf_counter() - t_start)
    return Identification("rejected", reason, None, iou_loss, margin, best_id=best_id, second_id=second_id,
                          incomplete=incomplete, full_search=full_search, shortlist_rank=shortlist_rank,
                          iou_pose=iou_pose,
                          timings_ms={k: round(v, 3) for k, v in timings.items()}, segmentation=seg)


def library_path(path: str | Path | None, config: LineConfig) -> Path:
    """The pattern library's path (the configured catalog by default); a TacpatError if it is missing."""
    if path is not None:
        path = Path(path)
        if not path.exists():
            raise TacpatError(f"{path}: no pattern library there; build it (tacpat library build) or pass --library")
        return path
    path = config.resolve(config.library.catalog)
    if not path.exists():
        where = ""
        if not Path(config.library.catalog).is_absolute() and config.source is not None:
            where = (f" (library.catalog '{config.library.catalog}' is relative to the config's folder "
                     f"{config.source.parent}: a copied config needs absolute paths)")
        raise TacpatError(f"{path}: no pattern library there{where}; build it (tacpat library build) "
                          f"or pass --library")
    return path


def require_library(path: str | Path | None, config: LineConfig):
    """Load the pattern library (the configured catalog by default) with a clear error."""
    from tacpat.library import load_library

    return load_library(library_path(path, config))
