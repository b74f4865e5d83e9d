"""Pattern catalog: Parquet round trip, plain-tool readability, atomic writes, refusals, the
committed default library, the report and the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tacpat.config import LibraryConfig, load_line_config
from tacpat.errors import TacpatError
from tacpat.library import build_library, dispersion_matrix, load_library, save_library
from tacpat.library import catalog as catalog_mod
from tacpat.library.report import _best_aligned_iou_loss, nearest_dispersion, write_report

TACPAT = [str(Path(sys.executable).parent / "tacpat")]   # the installed entry point
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def lib():
    return build_library(40, seed=11, progress=False, config=LibraryConfig())  # the paper's rules


@pytest.fixture()
def saved(lib, tmp_path):
    path = tmp_path / "patterns.parquet"
    save_library(lib, path)
    return path


def test_round_trip_keeps_everything(lib, saved):
    back = load_library(saved)
    assert back.version == lib.version and len(back) == len(lib)
    assert np.array_equal(back.ids, lib.ids)
    assert np.allclose(back.hu_log, lib.hu_log)
    p, q = back.by_id(7), lib.by_id(7)
    assert np.array_equal(p.triangles_mm, q.triangles_mm)
    assert p.meta["seed"] == q.meta["seed"] and p.meta["status"] == "available"
    assert back.spec["alpha"] == 0.1 and back.spec["grid"]["grid_rows"] == 4


def test_catalog_is_readable_without_tacpat(lib, saved):
    table = pq.read_table(saved)
    df = table.to_pandas()
    expected = {"pattern_id", "status", "n_triangles", "target_connectivity",
                "achieved_connectivity", "triangles_mm", "grid_rows", "grid_cols",
                "pattern_size_mm", "seed", "created_at", "hu_1", "hu_log_7"}
    assert expected <= set(df.columns)
    row = df.iloc[3]
    tri = np.asarray(row["triangles_mm"]).reshape(-1, 3, 2)   # x0 y0 x1 y1 x2 y2 per triangle
    assert tri.shape[0] == row["n_triangles"]
    assert np.array_equal(tri, lib.by_id(int(row["pattern_id"])).triangles_mm)
    meta = json.loads(table.schema.metadata[b"tacpat"])
    assert meta["format"] == "tacpat.pattern_catalog" and meta["library_version"] == lib.version
    assert str(df["created_at"].dt.tz) == "UTC"


def test_a_pattern_looked_up_by_id_is_the_librarys_own(saved):
    """by_id builds a pattern from its row once (perception asks for one per frame)."""
    lookup, whole = load_library(saved), load_library(saved)
    first = lookup.by_id(9)
    assert lookup.by_id(9) is first and "patterns" not in lookup.__dict__
    ref = whole.patterns[int(np.flatnonzero(whole.ids == 9)[0])]
    assert first.pattern_id == ref.pattern_id and np.array_equal(first.triangles_mm, ref.triangles_mm)
    assert first.meta.keys() == ref.meta.keys() and first.meta["status"] == ref.meta["status"]


def test_unknown_id_names_the_id(lib):
    with pytest.raises(TacpatError, match="pattern id 4000"):
        lib.by_id(4000)


def test_status_change_changes_version_and_survives_saving(lib, tmp_path):
    retired = lib.with_status([3, 4], "retired")
    assert retired.version != lib.version and lib.by_id(3).meta["status"] == "available"
    save_library(retired, tmp_path / "c.parquet")
    back = load_library(tmp_path / "c.parquet")
    assert back.by_id(4).meta["status"] == "retired" and back.version == retired.version
    with pytest.raises(TacpatError, match="status"):
        lib.with_status([3], "lost")
    with pytest.raises(TacpatError, match="lease store"):  # leases are not a catalog status
        lib.with_status([3], "leased")


def test_interrupted_write_leaves_previous_catalog_intact(lib, saved, monkeypatch):
    before = saved.read_bytes()

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("power cut")

    monkeypatch.setattr(catalog_mod.pq, "write_table", crash)
    with pytest.raises(KeyboardInterrupt):
        save_library(lib.with_status([1], "retired"), saved)
    assert saved.read_bytes() == before
    assert [p.name for p in saved.parent.iterdir()] == [saved.name]   # no temp file left


def test_foreign_corrupt_and_future_files_are_refused(saved, tmp_path):
    foreign = tmp_path / "foreign.parquet"
    pq.write_table(pa.table({"a": [1, 2]}), foreign)
    with pytest.raises(TacpatError, match="not a tacpat pattern catalog"):
        load_library(foreign)
    corrupt = tmp_path / "corrupt.parquet"
    corrupt.write_bytes(saved.read_bytes()[: saved.stat().st_size // 2])
    with pytest.raises(TacpatError, match="not a readable Parquet file"):
        load_library(corrupt)
    table = pq.read_table(saved)
    meta = json.loads(table.schema.metadata[b"tacpat"])
    meta["format_version"] = 99
    future = tmp_path / "future.parquet"
    pq.write_table(table.replace_schema_metadata({b"tacpat": json.dumps(meta)}), future)
    with pytest.raises(TacpatError, match="format version 99"):
        load_library(future)
    with pytest.raises(TacpatError, match="no such pattern catalog"):
        load_library(tmp_path / "missing.parquet")


def test_inconsistent_rows_are_refused(saved, tmp_path):
    table = pq.read_table(saved)
    df = table.to_pandas()
    df.loc[2, "pattern_id"] = df.loc[1, "pattern_id"]
    bad = tmp_path / "dup.parquet"
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False)
                   .replace_schema_metadata(table.schema.metadata), bad)
    with pytest.raises(TacpatError, match="unique"):
        load_library(bad)


# ----------------------------------------------------------------------------- default library

def test_committed_default_library_matches_the_paper_and_config():
    cfg = load_line_config().library
    lib = load_library()
    assert len(lib) == 1095 == cfg.size
    assert lib.spec["seed"] == cfg.seed and lib.spec["alpha"] == cfg.alpha
    assert lib.spec["grid"] == {"grid_kind": "staggered_delaunay", "grid_rows": 4,
                                "grid_cols": 4, "pattern_size_mm": 5.0}
    n = lib.table["n_triangles"]
    assert n.min() == 10 and n.max() == 20
    nn_d, _ = nearest_dispersion(lib.hu_log)
    assert nn_d.min() > cfg.alpha
    extent = np.array([np.ptp(p.triangles_mm.reshape(-1, 2), axis=0) for p in lib.patterns])
    assert extent.max() <= 5.0 + 1e-9          # each pattern fits the 5 mm grid square


def test_default_library_is_reproducible_from_its_recorded_seed():
    lib = load_library()
    again = build_library(len(lib), seed=lib.spec["seed"], progress=False)
    assert again.version == lib.version


# ----------------------------------------------------------------------------- report

def test_nearest_dispersion_tree_path_equals_brute_force(monkeypatch):
    lib = load_library()
    H = lib.hu_log[:600]
    brute_d, _ = nearest_dispersion(H)
    D = dispersion_matrix(H, H)
    np.fill_diagonal(D, np.inf)
    assert np.allclose(brute_d, D.min(1))
    monkeypatch.setattr("tacpat.library.report.BRUTE_MAX", 10)
    tree_d, _ = nearest_dispersion(H)
    assert np.allclose(tree_d, brute_d)


def test_best_alignment_finds_a_shifted_copy():
    tri = load_library().patterns[5].triangles_mm
    loss_centroid = _best_aligned_iou_loss(tri, tri + [0.19, -0.13], 0.0634, 5.0, 0, 1, 0.0)[0]
    loss, theta, dx, dy = _best_aligned_iou_loss(tri, tri + [0.19, -0.13], 0.0634, 5.0, 2, 1, 0.3)
    assert loss_centroid > 0.05
    assert loss < 0.03 and theta == 0        # what a sub-pixel shift's rasterisation leaves
    assert dx == pytest.approx(-0.19, abs=0.07) and dy == pytest.approx(0.13, abs=0.07)


def test_report_writes_json_and_pictures(lib, tmp_path):
    rep = write_report(lib, tmp_path / "rep", n_refine=15)
    assert rep["size"] == 40 and rep["delta_S"] > 0.1 and rep["delta_S_exceeds_alpha"]
    assert rep["nn_d"]["min"] == pytest.approx(rep["delta_S"], abs=1e-4)
    pairs = rep["iou"]["closest_best_aligned"]
    assert pairs and all(p["iou_loss"] <= p["centroid_iou_loss"] + 1e-9 for p in pairs)
    assert pairs == sorted(pairs, key=lambda p: p["iou_loss"])
    on_disk = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert on_disk["version"] == lib.version
    import cv2
    sheet = cv2.imread(str(tmp_path / "rep" / "contact_sheet.png"))
    pairs_png = cv2.imread(str(tmp_path / "rep" / "closest_pairs.png"))
    assert sheet is not None and sheet.shape[0] > 200 and (sheet < 128).any()
    assert pairs_png is not None and pairs_png.shape[0] > 500


# ----------------------------------------------------------------------------- CLI

def _run(*args, cwd=ROOT):
    return subprocess.run([*TACPAT, "library", *args], check=False, capture_output=True, text=True,
                          cwd=cwd,
                          timeout=300)


def test_cli_build_expand_report(tmp_path):
    out = tmp_path / "lib.parquet"
    r = _run("build", "--size", "30", "--seed", "5", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["size"] == 30 and Path(summary["catalog"]) == out
    r = _run("build", "--size", "30", "--seed", "5", "--out", str(out))
    assert r.returncode == 2 and "already exists" in r.stderr and "expand" in r.stderr
    r = _run("expand", "-k", "5", "--catalog", str(out), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["size"] == 35 and len(load_library(out)) == 35
    r = _run("report", "--catalog", str(out), "--out", str(tmp_path / "rep"), "--json",
             "--n-refine", "10")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["size"] == 35 and (tmp_path / "rep" / "contact_sheet.png").is_file()


def test_cli_bad_input_is_a_clear_error_and_writes_nothing(tmp_path, saved):
    out = tmp_path / "new.parquet"
    r = _run("build", "--size", "10", "--alpha", "0", "--out", str(out))
    assert r.returncode == 2 and "alpha" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()
    r = _run("build", "--size", "10", "--n-min", "15", "--n-max", "12", "--out", str(out))
    assert r.returncode == 2 and "n_triangles" in r.stderr and not out.exists()
    corrupt = tmp_path / "corrupt.parquet"
    data = saved.read_bytes()[:1000]
    corrupt.write_bytes(data)
    r = _run("expand", "-k", "3", "--catalog", str(corrupt))
    assert r.returncode == 2 and "not a readable Parquet file" in r.stderr
    assert corrupt.read_bytes() == data
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["corrupt.parquet", saved.name])


def test_concurrent_writer_is_refused_and_nothing_is_lost(saved):
    from tacpat.library import catalog_lock, expand_catalog
    before = saved.read_bytes()
    with catalog_lock(saved):                       # e.g. a nightly expansion still running
        r = _run("expand", "-k", "3", "--catalog", str(saved))
        assert r.returncode == 2 and "another process is writing" in r.stderr
    assert saved.read_bytes() == before
    grown = expand_catalog(saved, 3, seed=1, progress=False)     # free again
    assert len(load_library(saved)) == len(grown) == 43


def test_iou_screen_of_a_big_library_uses_a_seeded_subset(lib):
    from tacpat.library.report import iou_separability
    a = iou_separability(lib, max_iou_patterns=20, n_refine=5, n_keep=3, seed=1)
    b = iou_separability(lib, max_iou_patterns=20, n_refine=5, n_keep=3, seed=1)
    assert a["patterns_screened"] == 20 and a["pairs_screened"] == 190
    assert a == b and len(a["closest_best_aligned"]) == 3
