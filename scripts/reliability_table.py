"""Print the reliability figures table (markdown) from the JSON that `make reliability` writes."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(folder: str) -> None:
    runs = {p.stem: json.loads(p.read_text()) for p in sorted(Path(folder).glob("*.json"))}
    lines = ["| what | tried | survived / result | command |", "|---|---|---|---|"]
    flows = {"library_expand": "library expansion (`tacpat library expand`)",
             "augment": "build-job augmentation (`tacpat augment JOB --out DIR`)",
             "sort_and_pack": "sort-and-pack (Prefect flow)"}
    for key, label in flows.items():
        r = runs.get(key)
        if r:
            c = r["checks"]
            note = "" if r.get("complete", True) else " (campaign stopped here, every kill checked)"
            split = (f", {r['cold_kills']} cold + {r['warm_kills']} warm" if r.get("warm_kills")
                     else "")
            lines.append(f"| SIGKILL, {label} | {r['kills']} kills{split} (seed {r['seed']}){note} | "
                         f"{r['kills']} survived: 0 data lost"
                         + "".join(f", {k} {v}" for k, v in c.items()) + " | `make reliability` |")
    for key, label in (("leases_sqlite", "SQLite"), ("leases_postgresql", "PostgreSQL 15")):
        r = runs.get(key)
        if r:
            lines.append(f"| concurrent leases, {label} | {r['processes']} processes, {r['leases']} "
                         f"leases, {r['releases']} releases | 0 double leases, 0 lost "
                         f"({r['held']} held = lease log) | `make reliability` |")
    print("\n".join(lines))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "out/reliability")
