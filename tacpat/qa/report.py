"""QA's questions as DuckDB queries over the ``outcomes`` table (see tacpat.qa.open_logs).

Rates count attempts: a part faulted once and inserted on a second attempt counts one fault and
one insertion. ``success_rate`` = inserted / attempts, ``reject_rate`` = rejected / attempts.
"""

from __future__ import annotations

import io
from pathlib import Path

import duckdb

from tacpat.atomic import atomic_write_bytes

GROUPINGS = {"job": "job", "day": "CAST(started_at AS DATE)", "part_type": "part_type"}
DISTRIBUTIONS = ("refine_x_mm", "refine_y_mm", "refine_theta_deg", "iou_loss", "margin")


def _dicts(cur) -> list[dict]:
    cols = [d[0] for d in cur.description]
    return [dict(zip(cols, r)) for r in cur.fetchall()]


def rates(con: duckdb.DuckDBPyConnection, by: str) -> list[dict]:
    """Attempts, inserted, rejected, faults and rates grouped by ``job``, ``day`` or ``part_type``."""
    key = GROUPINGS[by]
    return _dicts(con.execute(f"""
        SELECT CAST({key} AS VARCHAR) AS {by}, count(*) AS attempts,
               count(DISTINCT job || '/' || coalesce(part, '?')) AS parts,
               count(*) FILTER (WHERE inserted) AS inserted,
               count(*) FILTER (WHERE status = 'rejected') AS rejected,
               count(*) FILTER (WHERE status = 'fault') AS faults,
               count(*) FILTER (WHERE coalesce(regrasps, 0) > 0) AS regrasped,
               round(count(*) FILTER (WHERE inserted) / count(*), 4) AS success_rate,
               round(count(*) FILTER (WHERE status = 'rejected') / count(*), 4) AS reject_rate
        FROM outcomes GROUP BY ALL ORDER BY 1"""))


def failures(con: duckdb.DuckDBPyConnection, limit: int = 50) -> dict:
    """Failed attempts (not inserted) with reasons: counts by reason, and the latest ones."""
    by_reason = _dicts(con.execute("""
        SELECT status, coalesce(reason, insertion_reason, '(none)') AS reason, count(*) AS n
        FROM outcomes WHERE NOT inserted GROUP BY ALL ORDER BY n DESC, reason"""))
    latest = _dicts(con.execute(f"""
        SELECT CAST(started_at AS VARCHAR) AS started_at, run_id, job, part, part_type, status,
               reason, insertion_reason, box, destination
        FROM outcomes WHERE NOT inserted ORDER BY finished_at DESC LIMIT {int(limit)}"""))
    return {"by_reason": by_reason, "latest": latest}


def distributions(con: duckdb.DuckDBPyConnection) -> dict:
    """Quantiles (p5, p50, p95, max |x|) of the refinement and of the IoU loss and margin."""
    out = {}
    for col in DISTRIBUTIONS:
        n, p5, p50, p95, amax = con.execute(f"""
            SELECT count({col}), quantile_cont({col}, 0.05), quantile_cont({col}, 0.5),
                   quantile_cont({col}, 0.95), max(abs({col})) FROM outcomes""").fetchone()
        out[col] = {"n": n, "p5": p5, "p50": p50, "p95": p95, "max_abs": amax}
    return out


def qa_report(con: duckdb.DuckDBPyConnection) -> dict:
    """Everything ``tacpat qa`` prints."""
    total = con.execute("SELECT count(*), count(DISTINCT run_id) FROM outcomes").fetchone()
    return {"attempts": total[0], "runs": total[1],
            "by_job": rates(con, "job"), "by_day": rates(con, "day"),
            "by_part_type": rates(con, "part_type"), "failures": failures(con, 20),
            "distributions": distributions(con)}


def format_report(rep: dict) -> str:
    lines = [f"{rep['attempts']} attempts in {rep['runs']} runs"]
    for by in ("job", "day", "part_type"):
        lines.append(f"\nby {by}:")
        lines.append(f"  {by:<22}{'attempts':>9}{'inserted':>9}{'rejected':>9}{'faults':>7}"
                     f"{'success':>9}{'reject':>8}{'re-grasped':>11}")
        for r in rep[f"by_{by}"]:
            lines.append(f"  {r[by]!s:<22}{r['attempts']:>9}{r['inserted']:>9}{r['rejected']:>9}"
                         f"{r['faults']:>7}{r['success_rate']:>9.1%}{r['reject_rate']:>8.1%}"
                         f"{r['regrasped']:>11}")
    lines.append("\nfailures by reason:")
    for r in rep["failures"]["by_reason"] or [{"status": "-", "reason": "(none)", "n": 0}]:
        lines.append(f"  {r['n']:>5}  {r['status']:<9} {r['reason']}")
    lines.append("\ndistributions (p5 / p50 / p95, max |x|):")
    for col, d in rep["distributions"].items():
        if d["n"]:
            lines.append(f"  {col:<18} n={d['n']:<6} {d['p5']:.4f} / {d['p50']:.4f} / "
                         f"{d['p95']:.4f}, {d['max_abs']:.4f}")
        else:
            lines.append(f"  {col:<18} n=0")
    return "\n".join(lines)


def write_plots(con: duckdb.DuckDBPyConnection, out_dir: str | Path) -> list[Path]:
    """PNG plots into ``out_dir``: rates by job / day / part type, refinement and margin histograms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    written = []

    def save(fig, name):
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
        plt.close(fig)
        written.append(atomic_write_bytes(out_dir / name, buf.getvalue()))

    for by in GROUPINGS:
        rows = rates(con, by)
        fig, ax = plt.subplots(figsize=(max(4, 0.8 * len(rows) + 2), 3.5))
        labels = [str(r[by]) for r in rows]
        ins = [r["inserted"] for r in rows]
        rej = [r["rejected"] for r in rows]
        flt = [r["faults"] for r in rows]
        ax.bar(labels, ins, label="inserted", color="tab:green")
        ax.bar(labels, rej, bottom=ins, label="rejected", color="tab:orange")
        ax.bar(labels, flt, bottom=[a + b for a, b in zip(ins, rej)], label="fault", color="tab:red")
        ax.set_ylabel("attempts")
        ax.set_title(f"outcomes by {by}")
        ax.legend()
        ax.tick_params(axis="x", rotation=30)
        save(fig, f"rates_by_{by}.png")

    fig, axes = plt.subplots(1, len(DISTRIBUTIONS), figsize=(4 * len(DISTRIBUTIONS), 3))
    for ax, col in zip(axes, DISTRIBUTIONS):
        values = [v for (v,) in con.execute(
            f"SELECT {col} FROM outcomes WHERE {col} IS NOT NULL AND isfinite({col})").fetchall()]
        ax.hist(values, bins=30, color="tab:blue")
        ax.set_title(f"{col} (n={len(values)})")
    save(fig, "distributions.png")
    return written
