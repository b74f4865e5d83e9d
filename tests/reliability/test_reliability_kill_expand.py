"""Library expansion killed with SIGKILL at random moments (`tacpat library expand`, real process).

After every kill, as a user would check: the catalog loads; every ordered pair of patterns has
d > alpha (delta(S) > alpha); ids are unique and every pattern that was in the catalog before is
still there, byte-for-byte the same row; a catalog that grew only grew past the old maximum id
(no id reused); the catalog lock does not stay held (the next expansion runs). A final undisturbed
run then completes the last expansion.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from faults import TACPAT, Campaign, run, run_and_kill, timed_run

from tacpat.library import load_library
from tacpat.library.hu import dispersion_matrix

K_PER_RUN = 4


def _rows(lib) -> dict[int, tuple]:
    t = lib.table.drop(columns=["status"])
    return {int(r["pattern_id"]): tuple(_freeze(v) for v in r.values)
            for _, r in t.iterrows()}


def _freeze(v):
    if isinstance(v, (list, np.ndarray)):
        return tuple(np.asarray(v).ravel().tolist())
    if isinstance(v, pd.Timestamp):
        return v.isoformat()
    return v


def _check(path, before: dict[int, tuple], alpha: float) -> dict[int, tuple]:
    lib = load_library(path)                                  # readable, valid catalog
    now = _rows(lib)
    assert len(now) == len(lib), "ids unique"
    for pid, row in before.items():                           # nothing already in it changed
        assert now.get(pid) == row, f"pattern {pid} changed or vanished"
    new_ids = sorted(set(now) - set(before))
    if new_ids and before:                                    # grew past the old max: no reuse
        assert min(new_ids) > max(before), f"new ids {new_ids} reuse the old id range"
    d = dispersion_matrix(lib.hu_log, lib.hu_log)
    np.fill_diagonal(d, np.inf)
    assert d.min() > alpha, f"delta(S) = {d.min():.4f} <= alpha {alpha}"
    return now


def test_library_expansion_survives_sigkill(tmp_path, kills, campaign_seed):
    cat = tmp_path / "lib.parquet"
    r = run([TACPAT, "library", "build", "--size", "30", "--seed", "7", "--out", str(cat)], tmp_path)
    assert r.returncode == 0, r.stderr
    alpha = float(load_library(cat).spec["alpha"])
    before = _check(cat, {}, alpha)
    expand = [TACPAT, "library", "expand", "--k", str(K_PER_RUN), "--catalog", str(cat)]
    r, ref_s = timed_run(expand, tmp_path)                    # the reference duration
    assert r.returncode == 0, r.stderr
    before = _check(cat, before, alpha)
    camp = Campaign("library_expand", campaign_seed, ref_s)
    grew = unchanged = 0
    i = 0
    while camp.kills < kills:
        n_before = len(before)
        out = run_and_kill(expand, tmp_path, camp.kill_moment(i))
        camp.observe(out)
        i += 1
        assert out.killed or out.returncode == 0, f"unkilled run failed (rc {out.returncode})"
        before = _check(cat, before, alpha)
        camp.save(complete=False)
        if out.killed:
            grew += len(before) > n_before
            unchanged += len(before) == n_before
    r = run(expand, tmp_path)                                 # lock not left held, run completes
    assert r.returncode == 0, r.stderr
    final = _check(cat, before, alpha)
    assert len(final) == len(before) + K_PER_RUN
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    camp.checks = {"patterns_final": len(final), "killed_after_save": grew,
                   "killed_before_save": unchanged, "hidden_temp_files_left": len(leftovers),
                   "data_lost": 0, "ids_reused": 0, "delta_violations": 0}
    camp.save()
    print(f"library expand: seed {campaign_seed}, {camp.kills} kills ({unchanged} before the "
          f"save, {grew} after), reference {ref_s:.1f} s, {len(final)} patterns")
