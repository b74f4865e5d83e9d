"""Tasks of the library expansion: expand the catalog under its lock, report on it."""

from __future__ import annotations

from pathlib import Path

from prefect import task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NONE

from tacpat.errors import TacpatError

_BUSY = "another process is writing this catalog"


def _catalog_busy(task, task_run, state) -> bool:
    """Retry only while another expansion holds the catalog's lock (tacpat.library.catalog_lock)."""
    try:
        state.result()
    except TacpatError as exc:
        return _BUSY in str(exc)
    except Exception:  # noqa: BLE001 - any other failure is final
        return False
    return False


@task(name="expand-catalog", cache_policy=NONE, retries=300, retry_delay_seconds=2,
      retry_condition_fn=_catalog_busy)
def expand_catalog(catalog: str, k: int, seed: int, max_candidates: int | None = None) -> dict:
    """Add ``k`` patterns with the incremental delta(S) check; waits while another run holds the lock.

    The whole read-expand-write holds the catalog's lock (``expand_catalog`` in tacpat.library),
    so a second expansion started meanwhile waits (task retries) and then expands the catalog the
    first one wrote: neither run's patterns are lost, none is added twice.
    """
    from tacpat.library import expand_catalog as expand

    lib = expand(catalog, k, seed, max_candidates=max_candidates, progress=False)
    op = lib.spec["history"][-1]
    return {"catalog": str(catalog), "version": lib.version, "size": len(lib), "requested": k,
            "seed": seed, "accepted": op["accepted"], "candidates": op["candidates"],
            "acceptance": round(op["accepted"] / max(op["candidates"], 1), 4),
            "rejected_dispersion": op["rejected_dispersion"], "rejected_iou": op.get("rejected_iou", 0),
            "failed_anneal": op["failed_anneal"], "first_new_id": op["stream"],
            "id_range": [int(lib.ids.min()), int(lib.ids.max())]}


@task(name="library-report", cache_policy=NONE)
def library_report(catalog: str, out_dir: str, mm_per_px: float) -> dict:
    """report.json, contact_sheet.png, closest_pairs.png in ``out_dir`` (tacpat.library.report)."""
    from tacpat.library import load_library
    from tacpat.library.report import write_report

    rep = write_report(load_library(catalog), out_dir, mm_per_px=mm_per_px)
    aligned = rep["iou"]["closest_best_aligned"]
    return {"size": rep["size"], "version": rep["version"], "delta_S": rep.get("delta_S"),
            "delta_S_exceeds_alpha": rep.get("delta_S_exceeds_alpha"), "alpha": rep["alpha"],
            "closest_iou_loss": aligned[0]["iou_loss"] if aligned else None,
            "closest_pair": [aligned[0]["a"], aligned[0]["b"]] if aligned else None,
            "files": rep["files"]}


@task(name="expansion-artifact", cache_policy=NONE)
def expansion_artifact(expansion: dict, report: dict | None) -> str:
    """The run's report as a markdown artifact (key ``library-expansion``)."""
    e = expansion
    lines = ["# Library expansion", "",
             "| | |", "|---|---|",
             f"| catalog | `{e['catalog']}` |", f"| version | `{e['version']}` |",
             f"| size | {e['size']} (ids {e['id_range'][0]}..{e['id_range'][1]}) |",
             f"| requested K / added | {e['requested']} / {e['accepted']} |",
             (f"| acceptance | {e['accepted']} of {e['candidates']} candidates = {e['acceptance']:.1%} "
             f"(rejected by dispersion {e['rejected_dispersion']}, by IoU {e['rejected_iou']}, "
             f"annealing failed {e['failed_anneal']}) |")]
    if report:
        lines += [(f"| δ(S) | {report['delta_S']:.4f} (α = {report['alpha']}: "
                  f"{'above' if report['delta_S_exceeds_alpha'] else 'NOT above'} α) |"),
                  (f"| separability | closest pair by best-aligned IoU loss: {report['closest_iou_loss']} "
                  f"(patterns {report['closest_pair']}) |"),
                  f"| contact sheet | `{report['files']['contact_sheet']}` |",
                  f"| closest pairs | `{report['files']['closest_pairs']}` |",
                  f"| report | `{report['files']['json']}` |"]
    md = "\n".join(lines)
    create_markdown_artifact(md, key="library-expansion", description="library expansion report")
    return md


def report_dir(reports_dir: Path, version: str) -> Path:
    return Path(reports_dir) / f"library-{version}"
