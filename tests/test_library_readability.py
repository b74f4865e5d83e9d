"""Readability by design: pattern features, the build rule, catalog formats and versions, the
simulated readability measurement."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from tacpat.config import load_line_config
from tacpat.errors import TacpatError
from tacpat.library import build_library, expand_library, load_library, save_library
from tacpat.library import catalog as catalog_mod
from tacpat.library.build import build_params
from tacpat.library.catalog import load_library_version
from tacpat.library.features import ReadabilityRule, library_features, pattern_features
from tacpat.library.grid import staggered_grid

TACPAT = [str(Path(sys.executable).parent / "tacpat")]
ROOT = Path(__file__).resolve().parent.parent
V1 = ROOT / "catalogs" / "patterns.parquet"
V2 = ROOT / "catalogs" / "patterns_v2.parquet"


def _features(grid, idx):
    return pattern_features(grid, idx, grid.triangles_mm[idx])


def test_pieces_join_by_edges_not_corners_and_a_lone_triangle_is_a_small_feature():
    grid = staggered_grid()
    e = grid.edge_pairs
    a, b = (int(v) for v in e[0])                       # two triangles sharing an edge
    pair = _features(grid, np.array(sorted((a, b))))
    assert pair.n_pieces == 1 and pair.min_piece_triangles == 2
    # Triangles that share a vertex but no edge: two pieces.
    tri = grid.triangles
    shares_edge = {tuple(sorted(p)) for p in e.tolist()}
    corner = next((i, j) for i in range(grid.n_triangles) for j in range(i + 1, grid.n_triangles)
                  if len(set(tri[i]) & set(tri[j])) == 1 and (i, j) not in shares_edge)
    f = _features(grid, np.array(corner))
    assert f.n_pieces == 2 and f.n_single_pieces == 2
    # A whole grid triangle (base 1.25 mm, height 1.25 mm) has inradius 0.39 mm; two joined ones
    # hold a larger disc.
    from tacpat.pattern import triangle_areas_mm2
    areas = triangle_areas_mm2(grid.triangles_mm)
    whole = int(np.argmax(np.isclose(areas, 1.25 * 1.25 / 2)))
    assert _features(grid, np.array([whole])).min_piece_inradius_mm == pytest.approx(0.386, abs=0.02)
    assert pair.min_piece_inradius_mm > 0.39


def test_build_rule_admits_only_patterns_whose_features_pass():
    lib = build_library(60, seed=5, min_feature_mm=0.6, min_iou_loss=0.0, first_id=0,
                        progress=False)
    op = lib.spec["history"][0]
    assert op["rejected_readability"] > 0 and len(lib) == 60
    feats = library_features(lib)
    assert (feats.min_piece_inradius_mm >= 0.6).all()
    assert (feats.min_piece_triangles >= 2).all()          # a lone triangle holds only 0.39 mm
    # The batch rule and the per-pattern features agree on every candidate of a plain build.
    plain = build_library(80, seed=5, min_feature_mm=0.0, min_piece_triangles=1,
                          min_iou_loss=0.0, first_id=0, progress=False)
    sel = np.zeros((len(plain), plain.grid.n_triangles), dtype=bool)
    for r, p in enumerate(plain.patterns):
        sel[r, p.meta["triangle_index"]] = True
    admitted = ReadabilityRule(1, 0.6).admits(plain.grid, sel)
    assert np.array_equal(admitted, library_features(plain).min_piece_inradius_mm.to_numpy() >= 0.6)
    two = ReadabilityRule(2, 0.0).admits(plain.grid, sel)
    assert np.array_equal(two, library_features(plain).min_piece_triangles.to_numpy() >= 2)


def test_rule_libraries_are_format_2_and_expansion_keeps_the_rule(tmp_path):
    lib = build_library(30, seed=3, min_feature_mm=0.6, min_iou_loss=0.2, first_id=5000,
                        progress=False)
    assert lib.version.startswith("v2-") and lib.ids.min() == 5000
    path = save_library(lib, tmp_path / "p.parquet")
    meta = json.loads(pq.read_schema(path).metadata[b"tacpat"])
    assert meta["format_version"] == 2 and meta["readability"]["min_feature_mm"] == 0.6
    back = load_library(path)
    assert back.version == lib.version
    big = expand_library(back, 20, seed=9, progress=False)
    assert big.ids.min() == 5000 and big.ids.max() == 5049
    assert (library_features(big).min_piece_inradius_mm >= 0.6).all()
    assert big.spec["history"][-1]["rejected_readability"] > 0
    # A reader that only knows format 1 refuses the catalog rather than expand it without its rule.
    old = catalog_mod.FORMAT_VERSION
    try:
        catalog_mod.FORMAT_VERSION = 1
        with pytest.raises(TacpatError, match="format version 2"):
            load_library(path)
    finally:
        catalog_mod.FORMAT_VERSION = old


def test_paper_rules_stay_format_1_and_v1_is_rebuilt_from_its_own_metadata():
    v1 = load_library(V1)
    assert v1.version == "v1-10c5a207" and v1.format_version == 1
    params = build_params(v1)
    assert params["min_feature_mm"] == 0 and params["min_iou_loss"] == 0 and params["first_id"] == 0
    assert build_library(**params, progress=False).version == v1.version


def test_cli_build_like_reproduces_v1(tmp_path):
    out = tmp_path / "v1.parquet"
    r = subprocess.run(TACPAT + ["library", "build", "--like", str(V1), "--out", str(out), "--json"],
                       check=False, capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["version"] == "v1-10c5a207" and summary["rejected_readability"] == 0
    assert 0 < summary["acceptance"] <= 1 and summary["build_s"] > 0


def test_bad_rule_values_are_clear_errors():
    with pytest.raises(TacpatError, match="min_feature_mm"):
        build_library(5, seed=1, min_feature_mm=-0.1, progress=False)
    with pytest.raises(TacpatError, match="min_piece_triangles"):
        build_library(5, seed=1, min_piece_triangles=0, progress=False)
    with pytest.raises(TacpatError, match="first_id"):
        build_library(5, seed=1, first_id=-3, progress=False)


def test_library_of_a_recorded_version_is_found_among_the_catalogs(tmp_path):
    a = build_library(12, seed=1, min_feature_mm=0.0, min_iou_loss=0.0, first_id=0, progress=False)
    b = build_library(12, seed=2, min_feature_mm=0.6, min_iou_loss=0.0, first_id=100,
                      progress=False)
    save_library(a, tmp_path / "a.parquet")
    save_library(b, tmp_path / "b.parquet")
    (tmp_path / "junk.parquet").write_bytes(b"not parquet")
    assert load_library_version(b.version, tmp_path).version == b.version
    assert load_library_version(a.version, tmp_path).source == (tmp_path / "a.parquet").resolve()
    with pytest.raises(TacpatError, match="no pattern catalog with library version"):
        load_library_version("v1-00000000", tmp_path)


def test_readability_is_measured_through_the_simulator_and_the_identifier(tmp_path):
    from tacpat.library.readability import measure_readability, write_readability

    cfg = load_line_config()
    cfg = cfg.model_copy(update={"perception": cfg.perception.model_copy(
        update={"cache_dir": tmp_path / "cache"})})
    lib = build_library(25, seed=4, min_feature_mm=0.6, min_iou_loss=0.3, first_id=0,
                        progress=False)
    ids = lib.ids[:3]
    grasps, per, summary = measure_readability(lib, cfg, grasps_per_pattern=2, seed=1,
                                               pattern_ids=ids, progress=False)
    assert len(grasps) == 6 and list(per.pattern_id) == list(ids)
    assert set(grasps.outcome) <= {"identified", "rejected", "wrong"}
    assert summary["wrong"] == 0 and summary["identified"] >= 5
    assert summary["library_version"] == lib.version
    assert (np.abs(grasps[["x_mm", "y_mm"]].to_numpy()) <= 3).all()
    files = write_readability(tmp_path / "r", grasps, per, summary)
    assert pq.read_table(files["patterns"]).num_rows == 3
    with pytest.raises(TacpatError, match="do not exist"):
        measure_readability(lib, cfg, 1, sim={"gel_softness": 2}, pattern_ids=ids[:1],
                            progress=False)


def test_v2_is_readable_by_design_separated_and_reproducible():
    from tacpat.library.iou import IoUIndex, packed_masks

    lib = load_library(V2)
    assert lib.version == "v2-37e48f35" and lib.format_version == 2 and len(lib) >= 1095
    assert lib.ids.min() == 1_000_000                                  # never v1's ids
    rule, min_iou = lib.spec["readability"], lib.spec["min_iou_loss"]
    assert rule["min_feature_mm"] == 0.6 and min_iou == 0.3
    feats = library_features(lib, thin_area=False)
    assert (feats.min_piece_inradius_mm >= rule["min_feature_mm"]).all()
    # Every pair of masks (centroid-aligned, 0.1 mm/px) is further apart than min_iou_loss.
    masks = packed_masks([p.triangles_mm for p in lib.patterns], lib.grid.size_mm)
    index = IoUIndex(masks[:1])
    for m in masks[1:]:
        assert index.min_loss(m) > min_iou
        index.add(m)
    # v1 is untouched, and the two libraries share no id; each is found by its version.
    v1 = load_library(V1)
    assert not set(v1.ids.tolist()) & set(lib.ids.tolist())
    assert load_library_version(v1.version, V1.parent).version == "v1-10c5a207"
    assert load_library_version(lib.version, V1.parent).source == V2.resolve()
    assert build_library(**build_params(lib), progress=False).version == lib.version
