"""Build-job manifests: YAML or CSV, validated entry by entry.

YAML::

    job: JOB-2026-0142            # job id: letters, digits, . _ -
    parts:
      - id: cube                  # part id, unique in the job
        stl: parts/cube.stl       # relative to the manifest's folder
        quantity: 2               # copies to print, each with its own pattern (default 1)
        order: ORD-7781           # order / customer reference
        destination: BOX-A1       # the shadow box the part must reach
        face: -y                  # optional: +x -x +y -y +z -z (default: paper's rule)
        center_mm: [0, -15.1, 20] # optional: pattern centre in the part frame (mm)
        rotation_deg: 0           # optional: pattern turn about the face normal

CSV: one row per part with a header; columns ``job`` (the same in every row), ``id``, ``stl``,
``quantity``, ``order``, ``destination`` and optionally ``face``, ``center_x_mm``, ``center_y_mm``,
``center_z_mm``, ``rotation_deg``.

A problem with the file as a whole (unreadable, no job id, no parts) raises TacpatError. A problem
with one entry (missing field, bad value, duplicate id) makes only that entry's parts fail with the
reason; the rest of the job goes on. A part with quantity > 1 becomes instances ``<id>-1``,
``<id>-2``, ...; with quantity 1 the instance id is the part id.
"""

from __future__ import annotations

import csv
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from tacpat.augment.part import SIDES, FaceChoice
from tacpat.errors import TacpatError
from tacpat.limits import DEFAULT_LIMITS, InputLimits, check_file_size
from tacpat.security import resolve_inside

_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,79}$")
MAX_QUANTITY = 10_000


class PartEntry(BaseModel):
    """One manifest entry (validated)."""

    model_config = ConfigDict(extra="forbid", frozen=True, coerce_numbers_to_str=True)

    id: str
    stl: str
    quantity: int = Field(1, ge=1, le=MAX_QUANTITY)
    order: str
    destination: str
    face: str | None = None
    center_mm: tuple[float, float, float] | None = None
    rotation_deg: float = 0.0

    @field_validator("id")
    @classmethod
    def _id(cls, v: str) -> str:
        if not _ID.match(v):
            raise ValueError("must be 1-80 letters, digits, '.', '_' or '-', starting with a "
                             "letter or digit")
        return v

    @field_validator("stl", "order", "destination")
    @classmethod
    def _non_empty(cls, v: str) -> str:
        if not str(v).strip():
            raise ValueError("must not be empty")
        return str(v).strip()

    @field_validator("face")
    @classmethod
    def _face(cls, v: str | None) -> str | None:
        if v is not None and v not in SIDES:
            raise ValueError(f"must be one of {list(SIDES)}")
        return v


@dataclass(frozen=True)
class PartInstance:
    """One physical part to carve (an entry expanded by quantity)."""

    part: str                 # instance id, unique in the job
    line: str                 # manifest entry id
    stl_path: Path | None     # resolved; None when the entry was invalid
    order: str
    destination: str
    choice: FaceChoice
    error: str | None = None  # set: this part fails with this reason


@dataclass(frozen=True)
class JobManifest:
    job: str
    source: Path
    parts: list[PartInstance]


def load_manifest(path: str | Path, limits: InputLimits = DEFAULT_LIMITS,
                  input_dirs: Sequence[str | Path] = ()) -> JobManifest:
    """Read and validate a job manifest (``.yaml``/``.yml`` or ``.csv``).

    STL paths must resolve (``..`` and symlinks followed) into the manifest's folder or one of
    ``input_dirs`` (``limits.input_dirs``); an entry pointing elsewhere fails with the reason.
    The file size and the number of part instances are bounded by ``limits``.
    """
    path = Path(path)
    if not path.is_file():
        raise TacpatError(f"{path}: no such job manifest; pass the path of a .yaml or .csv file")
    check_file_size(path, limits.max_manifest_kb / 1000, "the job manifest", "max_manifest_kb")
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        job, raw_entries = _read_yaml(path)
    elif suffix == ".csv":
        job, raw_entries = _read_csv(path)
    else:
        raise TacpatError(f"{path}: unknown manifest type {suffix!r}; use .yaml, .yml or .csv")
    if not isinstance(job, str) or not _ID.match(job):
        raise TacpatError(f"{path}: 'job' must be a job id (letters, digits, . _ -), got {job!r}")
    if not raw_entries:
        raise TacpatError(f"{path}: the job has no parts; list them under 'parts'")
    instances: list[PartInstance] = []
    seen: dict[str, int] = {}
    roots = [path.parent, *input_dirs]
    for number, raw in enumerate(raw_entries, start=1):
        instances += _expand(path, number, raw, seen, roots)
        if len(instances) > limits.max_parts_per_job:
            raise TacpatError(f"{path}: more than {limits.max_parts_per_job} parts (limits."
                              f"max_parts_per_job, reached at entry {number}); split the job")
    return JobManifest(job=job, source=path.resolve(), parts=instances)


def _expand(path: Path, number: int, raw, seen: dict[str, int],
            roots: list) -> list[PartInstance]:
    label = raw.get("id") if isinstance(raw, dict) else None
    name = str(label) if label not in (None, "") else f"entry-{number}"
    where = f"{path.name} entry {number}"
    if not isinstance(raw, dict):
        return [_failed(name, f"{where}: must be a mapping of part fields, got {type(raw).__name__}")]
    try:
        entry = PartEntry.model_validate(raw)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'entry'}: "
            f"{'unknown field' if e['type'] == 'extra_forbidden' else e['msg']}" for e in exc.errors())
        return [_failed(name, f"{where}: {problems}")]
    if entry.id in seen:
        return [_failed(f"{entry.id}@{number}", f"{where}: duplicate part id {entry.id!r} (first "
                        f"used in entry {seen[entry.id]}); part ids must be unique in a job")]
    seen[entry.id] = number
    stl = Path(entry.stl)
    stl = stl if stl.is_absolute() else (path.parent / stl)
    try:
        stl = resolve_inside(stl, roots, f"{where}: stl", "put the STL in the manifest's folder "
                             "or add its folder to limits.input_dirs")
    except TacpatError as exc:
        return [_failed(entry.id, str(exc))]
    choice = FaceChoice(entry.face, entry.center_mm, entry.rotation_deg)
    ids = [entry.id] if entry.quantity == 1 else [f"{entry.id}-{k}" for k in range(1, entry.quantity + 1)]
    out = []
    for part in ids:
        if part in seen and part != entry.id:
            out.append(_failed(f"{part}@{number}", f"{where}: instance id {part!r} clashes with "
                               f"part id {part!r} (entry {seen[part]}); rename one of them"))
            continue
        seen.setdefault(part, number)
        out.append(PartInstance(part, entry.id, stl, entry.order, entry.destination, choice))
    return out


def _failed(name: str, reason: str) -> PartInstance:
    return PartInstance(name, name, None, "", "", FaceChoice(), error=reason)


def _read_yaml(path: Path):
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise TacpatError(f"{path}: cannot read the manifest: {exc}") from None
    except yaml.YAMLError as exc:
        raise TacpatError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(raw, dict):
        raise TacpatError(f"{path}: the manifest must be a mapping with 'job' and 'parts'")
    unknown = set(raw) - {"job", "parts"}
    if unknown:
        raise TacpatError(f"{path}: unknown top-level key(s) {sorted(unknown)}; only 'job' and 'parts'")
    parts = raw.get("parts")
    if parts is not None and not isinstance(parts, list):
        raise TacpatError(f"{path}: 'parts' must be a list of part entries")
    return raw.get("job"), parts or []


_CSV_REQUIRED = ("job", "id", "stl", "order", "destination")
_CSV_OPTIONAL = ("quantity", "face", "center_x_mm", "center_y_mm", "center_z_mm", "rotation_deg")


def _read_csv(path: Path):
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
            header = rows[0].keys() if rows else []
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise TacpatError(f"{path}: cannot read the CSV manifest: {exc}") from None
    missing = [c for c in _CSV_REQUIRED if c not in header]
    if rows and missing:
        raise TacpatError(f"{path}: missing column(s) {missing}; required: {list(_CSV_REQUIRED)}")
    unknown = [c for c in header if c not in _CSV_REQUIRED + _CSV_OPTIONAL]
    if unknown:
        raise TacpatError(f"{path}: unknown column(s) {unknown}")
    jobs = {r["job"] for r in rows}
    if len(jobs) > 1:
        raise TacpatError(f"{path}: one job per manifest, found job ids {sorted(jobs)}")
    entries = []
    for r in rows:
        e: dict = {k: r[k] for k in ("id", "stl", "order", "destination")}
        if r.get("quantity", "").strip():
            e["quantity"] = r["quantity"].strip()
        if r.get("face", "").strip():
            e["face"] = r["face"].strip()
        if r.get("rotation_deg", "").strip():
            e["rotation_deg"] = r["rotation_deg"].strip()
        centre = [r.get(f"center_{a}_mm", "").strip() for a in "xyz"]
        if any(centre):
            e["center_mm"] = centre
        entries.append(e)
    return (next(iter(jobs)) if jobs else None), entries
