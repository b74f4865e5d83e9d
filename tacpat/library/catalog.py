"""The pattern catalog: one Parquet file, one row per pattern, readable by any Parquet tool.

Columns (see docs/library.md for the full description)
    pattern_id             int64    stable id, never reused or renumbered
    status                 string   available | retired (retired: never leased again). Which
                                    pattern is leased is recorded only in the lease store
                                    (augment.lease_db, tacpat.augment.leases), not here
    n_triangles            int32    N
    target_connectivity    int32    drawn from [N - 2, N]
    achieved_connectivity  int32    largest edge-connected group reached by annealing
    triangle_index         list<int32>   grid triangle numbers (see tacpat.library.grid)
    triangles_mm           list<double>  6 N numbers: x0 y0 x1 y1 x2 y2 per triangle, mm, in the
                                         pattern frame (origin at the pattern's area centroid)
    grid_kind, grid_rows, grid_cols, pattern_size_mm   the grid the pattern was drawn from
    depth_mm, area_mm2     double
    hu_1 .. hu_7           double   exact Hu moments
    hu_log_1 .. hu_log_7   double   -sign(h) log10(max(|h|, hu_clamp))
    seed                   int64    the candidate's own seed: anneal_candidates(grid, [seed], ...)
                                    reproduces the pattern
    created_at             timestamp[us, UTC]

File metadata key ``tacpat`` holds JSON: ``format`` ("tacpat.pattern_catalog"), ``format_version``,
``library_version``, the generation parameters and the build/expand history. A Parquet file
without it is refused as foreign. Writes are atomic (temp file in the same folder + os.replace).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from tacpat.atomic import atomic_output, exclusive_lock
from tacpat.errors import TacpatError
from tacpat.library.grid import GRID_KIND, TriangleGrid, staggered_grid
from tacpat.pattern import Pattern

CATALOG_FORMAT = "tacpat.pattern_catalog"
# Format 2 = format 1 + build rules an expansion must honour that a format-1 reader does not know
# (``readability``). A catalog is written in the oldest format that holds its rules, so the
# paper's library stays format 1 (and keeps its version string) and an old tacpat refuses a
# format-2 catalog instead of expanding it without its rules.
FORMAT_VERSION = 2
META_KEY = b"tacpat"
STATUSES = ("available", "retired")
HU_COLS = [f"hu_{m}" for m in range(1, 8)]
HU_LOG_COLS = [f"hu_log_{m}" for m in range(1, 8)]

# Per-pattern metadata copied into Pattern.meta (plus triangle_index, created_at, hu_log).
_META_COLS = ("status", "n_triangles", "target_connectivity", "achieved_connectivity", "grid_kind",
              "grid_rows", "grid_cols", "pattern_size_mm", "seed")

SCHEMA = pa.schema([
    ("pattern_id", pa.int64()),
    ("status", pa.string()),
    ("n_triangles", pa.int32()),
    ("target_connectivity", pa.int32()),
    ("achieved_connectivity", pa.int32()),
    ("triangle_index", pa.list_(pa.int32())),
    ("triangles_mm", pa.list_(pa.float64())),
    ("grid_kind", pa.string()),
    ("grid_rows", pa.int32()),
    ("grid_cols", pa.int32()),
    ("pattern_size_mm", pa.float64()),
    ("depth_mm", pa.float64()),
    ("area_mm2", pa.float64()),
    *[(c, pa.float64()) for c in HU_COLS],
    *[(c, pa.float64()) for c in HU_LOG_COLS],
    ("seed", pa.int64()),
    ("created_at", pa.timestamp("us", tz="UTC")),
])


#: Patterns looked up by id and kept (the oldest dropped first): the lines' jobs hold a few hundred.
_MADE_PATTERNS_KEPT = 4096


class PatternLibrary:
    """An immutable pattern library: the catalog rows plus its generation parameters.

    Parameters
    ----------
    table : pandas.DataFrame
        One row per pattern with the columns of :data:`SCHEMA`, ascending ``pattern_id``.
    spec : dict
        Generation parameters and history (the ``tacpat`` file metadata without the version).
    source : Path, optional
        The file it was loaded from.
    """

    def __init__(self, table: pd.DataFrame, spec: dict, source: Path | None = None):
        self.table = table.reset_index(drop=True)
        self.spec = spec
        self.source = source

    def __len__(self) -> int:
        return len(self.table)

    def __repr__(self) -> str:
        return f"PatternLibrary({len(self)} patterns, {self.version}, source={self.source})"

    @cached_property
    def ids(self) -> np.ndarray:
        """Pattern ids, ascending, int64."""
        return self.table["pattern_id"].to_numpy(dtype=np.int64)

    @cached_property
    def _row_of_id(self) -> dict[int, int]:
        return {int(i): r for r, i in enumerate(self.ids)}

    @cached_property
    def hu(self) -> np.ndarray:
        """(n, 7) exact Hu moments (read-only)."""
        out = self.table[HU_COLS].to_numpy(dtype=float).reshape(-1, 7)
        out.setflags(write=False)
        return out

    @cached_property
    def hu_log(self) -> np.ndarray:
        """(n, 7) log-transformed Hu moments (see tacpat.library.hu.log_hu), read-only."""
        out = self.table[HU_LOG_COLS].to_numpy(dtype=float).reshape(-1, 7)
        out.setflags(write=False)
        return out

    @cached_property
    def status(self) -> np.ndarray:
        return self.table["status"].to_numpy(dtype=object)

    @cached_property
    def grid(self) -> TriangleGrid:
        g = self.spec["grid"]
        return staggered_grid(g["grid_rows"], g["grid_cols"], g["pattern_size_mm"])

    @cached_property
    def format_version(self) -> int:
        """The catalog format this library needs (see :func:`catalog_format`)."""
        return catalog_format(self.spec)

    @cached_property
    def version(self) -> str:
        """``v<format>-<hash8>``: changes whenever ids, triangles or statuses change."""
        h = hashlib.sha256()
        h.update(self.ids.tobytes())
        for tri in self.table["triangles_mm"]:
            h.update(np.round(np.asarray(tri, dtype=float), 9).tobytes())
        h.update("\0".join(self.table["status"].astype(str)).encode())
        return f"v{self.format_version}-{h.hexdigest()[:8]}"

    @cached_property
    def patterns(self) -> list[Pattern]:
        """All patterns, ascending id (built column-wise: ~1 s for 100k patterns)."""
        t = self.table
        meta_cols = {k: t[k].tolist() for k in _META_COLS}
        tris = t["triangles_mm"].tolist()
        idx = t["triangle_index"].tolist()
        created = t["created_at"].tolist()
        hu_log = self.hu_log
        ids = self.ids.tolist()
        depth = t["depth_mm"].tolist()
        out = []
        for r in range(len(t)):
            tri = np.asarray(tris[r], dtype=float).reshape(-1, 3, 2)
            tri.setflags(write=False)
            meta = {k: meta_cols[k][r] for k in _META_COLS}
            meta["triangle_index"] = np.asarray(idx[r], dtype=np.int64)
            meta["created_at"] = created[r]
            meta["hu_log"] = hu_log[r]
            out.append(Pattern(ids[r], tri, depth[r], meta))
        return out

    def by_id(self, pattern_id: int) -> Pattern:
        """The pattern with this id; TacpatError if the library has no such id."""
        row = self._row_of_id.get(int(pattern_id))
        if row is None:
            lo, hi = (int(self.ids[0]), int(self.ids[-1])) if len(self) else (None, None)
            raise TacpatError(f"pattern id {pattern_id} is not in library {self.version} "
                              f"({len(self)} patterns, ids {lo}..{hi}); check the id or the catalog")
        if "patterns" in self.__dict__:
            return self.patterns[row]
        # a pandas row costs ~1.5 ms, as much as a third of an identification: made once
        made = self._made.get(row)
        if made is None:
            made = self._made[row] = self._pattern_at(row)
            if len(self._made) > _MADE_PATTERNS_KEPT:
                self._made.pop(next(iter(self._made)), None)
        return made

    @cached_property
    def _made(self) -> dict[int, Pattern]:
        return {}

    def _pattern_at(self, row: int) -> Pattern:
        r = self.table.iloc[row]
        tri = np.asarray(r["triangles_mm"], dtype=float).reshape(-1, 3, 2)
        tri.setflags(write=False)
        meta = {k: (r[k].item() if hasattr(r[k], "item") else r[k]) for k in _META_COLS}
        meta["triangle_index"] = np.asarray(r["triangle_index"], dtype=np.int64)
        meta["created_at"] = r["created_at"]
        meta["hu_log"] = self.hu_log[row]
        return Pattern(int(r["pattern_id"]), tri, float(r["depth_mm"]), meta)

    def with_status(self, pattern_ids, status: str) -> PatternLibrary:
        """A copy with the given patterns' status changed (available / retired)."""
        if status not in STATUSES:
            hint = (" (leases live only in the lease store, tacpat.augment.leases)"
                    if status == "leased" else "")
            raise TacpatError(f"status {status!r}: must be one of {', '.join(STATUSES)}{hint}")
        rows = [self._row_of_id.get(int(i)) for i in np.atleast_1d(pattern_ids)]
        missing = [int(i) for i, r in zip(np.atleast_1d(pattern_ids), rows) if r is None]
        if missing:
            raise TacpatError(f"pattern ids {missing[:10]} are not in library {self.version}")
        table = self.table.copy()
        table.loc[rows, "status"] = status
        return PatternLibrary(table, self.spec, self.source)


def catalog_format(spec: dict) -> int:
    """Oldest catalog format that holds a library's build rules: 2 with a readability rule, else 1."""
    rules = spec.get("readability") or {}
    active = (int(rules.get("min_piece_triangles", 1)) > 1
              or float(rules.get("min_feature_mm", 0.0)) > 0)
    return 2 if active else 1


def library_from_rows(rows: pd.DataFrame, spec: dict) -> PatternLibrary:
    """A library from catalog rows (validated), e.g. freshly generated ones."""
    _validate_table(rows, "<new rows>")
    return PatternLibrary(rows.sort_values("pattern_id"), spec)


def save_library(lib: PatternLibrary, path: str | Path) -> Path:
    """Write the catalog atomically: a crash leaves the previous file intact.

    Returns the path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(lib.spec)
    meta.update(format=CATALOG_FORMAT, format_version=lib.format_version, library_version=lib.version,
                n_patterns=len(lib))
    table = pa.Table.from_pandas(lib.table[[f.name for f in SCHEMA]], schema=SCHEMA,
                                 preserve_index=False)
    table = table.replace_schema_metadata({META_KEY: json.dumps(meta, default=str).encode()})
    with atomic_output(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return path


@contextmanager
def catalog_lock(path: str | Path) -> Iterator[None]:
    """Hold the exclusive write lock of a catalog (a sidecar ``.<name>.lock`` file, flock).

    Read-modify-write of a catalog (expansion, status changes) must hold it so that two writers
    cannot both start from the same file and the later one silently drop the other's patterns.
    Raises TacpatError at once if another process holds it.
    """
    path = Path(path)
    lock_path = path.parent / f".{path.name}.lock"

    def refuse():
        raise TacpatError(f"{path}: another process is writing this catalog (lock "
                          f"{lock_path}); wait for it to finish and retry") from None

    with exclusive_lock(lock_path, on_wait=refuse):
        yield


def load_library(path: str | Path | None = None) -> PatternLibrary:
    """Load a pattern catalog; by default the one named in line_config.yaml (library.catalog).

    Raises TacpatError when the file is missing, not Parquet, not a tacpat pattern catalog, of a
    newer format, or inconsistent.
    """
    if path is None:
        from tacpat.config import load_line_config
        cfg = load_line_config()
        path = cfg.resolve(cfg.library.catalog)
    path = Path(path)
    if not path.is_file():
        raise TacpatError(f"{path}: no such pattern catalog; build one with "
                          f"`tacpat library build --out {path}`")
    try:
        pf = pq.ParquetFile(path)
        file_meta = pf.schema_arrow.metadata or {}
    except (pa.ArrowException, OSError, ValueError) as exc:  # a damaged or non-Parquet file
        raise TacpatError(f"{path}: not a readable Parquet file ({exc}); restore it from git "
                          "or rebuild it with `tacpat library build`") from None
    if META_KEY not in file_meta:
        raise TacpatError(f"{path}: a Parquet file but not a tacpat pattern catalog (no 'tacpat' "
                          "metadata); pass the right catalog")
    try:
        meta = json.loads(file_meta[META_KEY])
    except ValueError:
        raise TacpatError(f"{path}: its 'tacpat' metadata is not valid JSON; the file is "
                          "corrupt, restore it from git or rebuild it") from None
    if meta.get("format") != CATALOG_FORMAT:
        raise TacpatError(f"{path}: a tacpat file of kind {meta.get('format')!r}, not a pattern "
                          "catalog; pass the right catalog")
    if int(meta.get("format_version", -1)) > FORMAT_VERSION or int(meta.get("format_version", -1)) < 1:
        raise TacpatError(f"{path}: catalog format version {meta.get('format_version')} is not "
                          f"supported by this tacpat (reads 1..{FORMAT_VERSION}); upgrade tacpat")
    try:
        table = pf.read().to_pandas()
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise TacpatError(f"{path}: the catalog data cannot be read ({exc}); the file is "
                          "corrupt, restore it from git or rebuild it") from None
    _validate_table(table, str(path))
    spec = {k: v for k, v in meta.items()
            if k not in ("format", "format_version", "library_version", "n_patterns")}
    return PatternLibrary(table, spec, source=path.resolve())


def _validate_table(table: pd.DataFrame, where: str) -> None:
    missing = [f.name for f in SCHEMA if f.name not in table.columns]
    if missing:
        raise TacpatError(f"{where}: catalog is missing columns {missing}; it is corrupt or foreign")
    ids = table["pattern_id"].to_numpy()
    if len(ids) and (np.any(np.diff(np.sort(ids)) == 0) or ids.min() < 0):
        raise TacpatError(f"{where}: pattern ids must be unique and >= 0; the catalog is corrupt")
    bad_status = set(table["status"]) - set(STATUSES)
    if bad_status:
        hint = (" ('leased' is not a catalog status: leases live only in the lease store, "
                "augment.lease_db; set those rows to available)" if "leased" in bad_status else "")
        raise TacpatError(f"{where}: unknown status values {sorted(bad_status)}; allowed: "
                          f"{', '.join(STATUSES)}{hint}")
    n_vals = table["triangles_mm"].map(len).to_numpy()
    if np.any(n_vals != 6 * table["n_triangles"].to_numpy()):
        raise TacpatError(f"{where}: triangles_mm must hold 6 numbers per triangle "
                          "(x0 y0 x1 y1 x2 y2); the catalog is corrupt")
    if len(table) and set(table["grid_kind"]) != {GRID_KIND}:
        raise TacpatError(f"{where}: unknown grid kind {sorted(set(table['grid_kind']))}")


def catalog_version(path: str | Path) -> str | None:
    """The library version recorded in a catalog's metadata (no data read); None if unreadable."""
    try:
        meta = json.loads((pq.ParquetFile(path).schema_arrow.metadata or {})[META_KEY])
    except (KeyError, ValueError, OSError, pa.ArrowException):
        return None
    if meta.get("format") != CATALOG_FORMAT:
        return None
    return meta.get("library_version")


def load_library_version(version: str, folder: str | Path | None = None) -> PatternLibrary:
    """The library with this version, from the catalogs in ``folder`` (``*.parquet``).

    A job augmented with one library must be identified against that library, not whatever is
    the default today: job catalogs, leases and outcome rows record ``library_version``, and
    this finds its catalog. ``folder`` defaults to the folder of ``library.catalog``.
    Raises TacpatError naming the version and the folder when no catalog has it.
    """
    if folder is None:
        from tacpat.config import load_line_config
        cfg = load_line_config()
        folder = cfg.resolve(cfg.library.catalog).parent
    folder = Path(folder)
    for path in sorted(folder.glob("*.parquet")):
        if catalog_version(path) == version:
            lib = load_library(path)
            if lib.version == version:
                return lib
    raise TacpatError(f"no pattern catalog with library version {version!r} in {folder}; "
                      "restore the catalog the job was augmented with (git) or pass its folder")
